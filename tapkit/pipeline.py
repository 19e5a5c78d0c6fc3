"""The run contract: what ``python -m tapkit`` does with a composed config.

1. read the clip (``data``) and choose the queries (a file, the annotation, or a grid);
2. resize to the working resolution if one is set;
3. track with the method's tracker (:mod:`tapkit.run`);
4. map the tracks back to input-frame pixels and write ``tracks.npz`` and ``tracks.csv``;
5. score against the ground truth, if any, into ``metrics.json`` (per group, the protocol,
   the components that actually ran, wall time per stage) and print a short table;
6. draw ``overlay.mp4``.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from tapkit.components.device import resolve_device
from tapkit.engine.finite import check_finite_tracks
from tapkit.plugins import PluginHost
from tapkit.run import RunContext, track
from tapkit.types import Clip, Queries, Tracks

log = logging.getLogger(__name__)

#: The metrics printed in the closing table (all are in metrics.json).
TABLE_METRICS = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy")


def run_dir_of(cfg: DictConfig) -> Path:
    """Hydra's output dir for this job (the current dir outside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except (ValueError, ImportError):
        return Path.cwd()


def make_run_dir(run_dir: Path) -> None:
    """Create the run dir, or say clearly why it cannot be (a file in the way, no permission).

    Raises:
        ConfigError: naming the dir and the reason.
    """
    from tapkit.errors import ConfigError

    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(
            f"cannot create the run dir {run_dir}: {error.strerror or error}",
            hint="choose another run dir (hydra.run.dir=...); a file may be in the way",
        ) from None
    if not run_dir.is_dir():
        raise ConfigError(f"cannot create the run dir {run_dir}: a file is in the way",
                          hint="choose another run dir (hydra.run.dir=...)")


def seed_everything(seed: int) -> None:
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seeds third-party code using the global RNG
    torch.manual_seed(seed)


def choose_queries(clip: Clip, data_cfg: DictConfig) -> Queries:
    """The clip's own queries (a query file), else the annotation's, else a regular grid."""
    if clip.queries is not None:
        return clip.queries
    if clip.truth is not None:
        return clip.truth.queries
    from tapkit.data.queries import grid_queries

    step = int(data_cfg.get("grid_step", 16) or 16)
    return grid_queries(clip, step=step)


def run_pipeline(
    cfg: DictConfig, host: PluginHost, run_dir: Path | None = None, clip: Clip | None = None
) -> float | None:
    """Run one job. Returns the tools AJ (or all-points AJ) when ground truth exists, so
    Hydra sweepers can optimise it; else None.

    ``clip``: a clip already in memory (the Python API's arrays), used instead of reading
    ``cfg.data``; its ``queries`` win over a grid as they do for a query file."""
    from tapkit.data import WorkingResolution, load_clip, write_json, write_tracks
    from tapkit.data.atomic import atomic_write_text
    from tapkit.data.export import write_tracks_csv
    from tapkit.validate import validate_run

    started = time.perf_counter()
    validate_run(cfg, host.registry)  # every setting, before any data is read
    run_dir = Path(run_dir) if run_dir is not None else run_dir_of(cfg)
    make_run_dir(run_dir)
    cache_dir = Path(str(cfg.cache_dir)).expanduser()
    seed_everything(int(cfg.seed))
    device = resolve_device(str(cfg.device))

    timer_stages: dict[str, float] = {}
    t0 = time.perf_counter()
    clip = load_clip(cfg.data, cache_dir) if clip is None else clip
    queries = choose_queries(clip, cfg.data)
    timer_stages["load"] = time.perf_counter() - t0
    log.info(
        "clip %s: %d frames of %dx%d, %d queries (%s)",
        clip.name, clip.num_frames, clip.width, clip.height, len(queries), clip.source,
    )

    resolution = WorkingResolution.from_config(cfg.data.get("resolution"), clip)
    work_clip = resolution.resize_clip(clip)
    work_queries = resolution.queries_to_work(queries)

    context = RunContext(
        cfg=cfg, clip=work_clip, registry=host.registry, run_dir=run_dir,
        cache_dir=cache_dir / "preprocess", device=device,
    )
    context.timer.seconds.update(timer_stages)
    dense_step = int(cfg.output.get("dense_grid", 0) or 0)
    dense_queries = _dense_grid_queries(work_clip, dense_step) if dense_step > 0 else None
    if dense_queries is not None:
        # One tracking pass for the user's queries and the grid (a TTO method trains once).
        both = _concat_queries(work_queries, dense_queries)
        both_tracks = track(context, both)
        work_tracks, dense_tracks = _split_tracks(both_tracks, len(work_queries))
    else:
        work_tracks = track(context, work_queries)
    # Whatever the tracker, a non-finite position is never written as a result.
    check_finite_tracks(work_tracks.xy, work_tracks.occlusion_score, tracker=_method_name(cfg))
    if dense_queries is not None:
        check_finite_tracks(dense_tracks.xy, dense_tracks.occlusion_score,
                            tracker=_method_name(cfg))
    tracks = resolution.tracks_to_input(work_tracks)

    write_tracks(run_dir / "tracks.npz", tracks, queries)
    write_tracks_csv(run_dir / "tracks.csv", tracks, queries)
    outputs: dict[str, Any] = {"tracks": "tracks.npz", "tracks_csv": "tracks.csv"}
    if dense_queries is not None:
        write_tracks(run_dir / "dense_tracks.npz", resolution.tracks_to_input(dense_tracks),
                     resolution.queries_to_input(dense_queries))
        outputs["dense_tracks"] = "dense_tracks.npz"

    if cfg.output.overlay:
        with context.timer.stage("overlay"):
            outputs["overlay"] = _write_overlay(run_dir, clip, tracks, queries, cfg)

    if cfg.output.get("contact_sheet", False):
        from tapkit.viz import contact_sheet

        contact_sheet(run_dir / "sheet.png", clip.frames, tracks, queries.group,
                      trail=int(cfg.output.trail), title=f"{_method_name(cfg)} on {clip.name}")
        outputs["contact_sheet"] = "sheet.png"

    metrics: dict[str, Any] = {
        "sequence": clip.name,
        "source": clip.source,
        "method": _method_name(cfg),
        "frames": clip.num_frames,
        "frame_size": [clip.width, clip.height],
        "working_size": [work_clip.width, work_clip.height],
        "queries": len(queries),
        "device": device,
        "components": context.components.ran,
        "substitutions": context.components.substitutions(),
        "runtime": dict(context.runtime),
        "outputs": outputs,
    }
    result = None
    if clip.truth is not None:
        with context.timer.stage("eval"):
            scores = _score(clip, tracks, cfg)
        metrics.update(scores)
        tools = scores.get("tools") or {}
        everything = scores.get("all") or {}
        result = tools.get("average_jaccard", everything.get("average_jaccard"))
    context.timer.seconds["total"] = time.perf_counter() - started
    metrics["timing"] = {k: round(v, 3) for k, v in context.timer.seconds.items()}
    write_json(run_dir / "metrics.json", metrics)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=False))

    print(format_summary(metrics, run_dir))
    for line in context.components.substitutions():
        log.warning("substituted: %s", line)
    return None if result is None or not math.isfinite(result) else float(result)


def _dense_grid_queries(clip: Clip, step: int) -> Queries:
    """A regular grid at frame 0 (working pixels), every ``step`` pixels."""
    from tapkit.data.queries import grid_queries

    return grid_queries((clip.width, clip.height), step=step, t=0)


def _concat_queries(first: Queries, second: Queries) -> Queries:
    return Queries(
        t=np.concatenate([first.t, second.t]),
        xy=np.concatenate([first.xy, second.xy]),
        group=np.concatenate([first.group, second.group]),
    )


def _split_tracks(tracks: Tracks, count: int) -> tuple[Tracks, Tracks]:
    head = Tracks(tracks.xy[:count], tracks.occluded[:count], tracks.occlusion_score[:count])
    tail = Tracks(tracks.xy[count:], tracks.occluded[count:], tracks.occlusion_score[count:])
    return head, tail


def _method_name(cfg: DictConfig) -> str:
    try:
        from hydra.core.hydra_config import HydraConfig

        choice = HydraConfig.get().runtime.choices.get("method")
        if choice:
            return str(choice)
    except (ValueError, ImportError):
        pass
    return str(cfg.tracker.name)


def clip_query_mode(data_cfg: DictConfig) -> str:
    """The TAP-Vid rule the clip's annotated queries were sampled with: ``'strided'`` for a
    TAP-Vid pkl read with ``data.query_mode=strided``, else ``'first'`` (every other reader
    queries each track once, at its first visible frame)."""
    if str(data_cfg.get("kind", "")) == "tapvid":
        return str(data_cfg.get("query_mode", "first") or "first")
    return "first"


def scoring_protocol(cfg: DictConfig) -> str:
    """The protocol a run scores with: ``eval.protocol``, except that queries sampled with the
    'strided' rule are scored with it (``tapvid_strided``), as the official evaluation does;
    the 'first' rule would skip every frame before each query."""
    from tapkit.eval import ScoreProtocol, protocol_for_query_mode

    protocol = str(cfg.eval.protocol)
    query_mode = clip_query_mode(cfg.data)
    if query_mode != "first" and protocol == ScoreProtocol.TAPVID_FIRST.value:
        protocol = protocol_for_query_mode(query_mode).value
        log.info("queries sampled %s: scoring with %s instead of %s",
                 query_mode, protocol, cfg.eval.protocol)
    return protocol


def _score(clip: Clip, tracks: Tracks, cfg: DictConfig) -> dict[str, Any]:
    from tapkit.eval import score_tracks

    truth = clip.truth
    assert truth is not None
    from tapkit.data.truth import scorable

    protocol = scoring_protocol(cfg)
    labelled = scorable(truth, clip.name)  # never a silent zero for inconsistent entries
    if protocol == "surgmotion_paper":
        # The paper's script drops ground truth written as (-1, -1) (out of view); readers
        # turn those into NaN positions, so drop the entries without a position here.
        labelled = labelled & np.isfinite(truth.tracks.xy).all(axis=-1)
    scores = score_tracks(
        tracks.xy,
        tracks.occluded,
        truth.tracks.xy,
        truth.tracks.occluded,
        truth.queries.to_tyx(),
        (clip.width, clip.height),
        group=truth.queries.group,
        protocol=protocol,
        labelled=labelled,
        oob_rule=str(cfg.eval.oob_rule) if protocol == "surgmotion_paper" else None,
        include_temporal_coherence=bool(cfg.eval.temporal_coherence),
    )
    if protocol != str(cfg.eval.protocol):
        scores["protocol"]["requested"] = str(cfg.eval.protocol)
    return scores


def _write_overlay(
    run_dir: Path, clip: Clip, tracks: Tracks, queries: Queries, cfg: DictConfig
) -> dict[str, Any]:
    from tapkit.viz import write_overlay

    info = write_overlay(
        run_dir / "overlay.mp4", clip.frames, tracks, queries.group, fps=clip.fps,
        trail=int(cfg.output.trail),
    )
    return {"path": "overlay.mp4", "codec": getattr(info, "codec", None)}


def format_summary(metrics: dict[str, Any], run_dir: Path) -> str:
    """The short table printed at the end of a run."""
    lines = [f"tapkit: {metrics['method']} on {metrics['sequence']} -> {run_dir}"]
    ran = ", ".join(f"{k}={v.get('name')}" for k, v in metrics["components"].items())
    lines.append(f"  components: {ran}")
    for line in metrics.get("substitutions", []):
        lines.append(f"  SUBSTITUTED: {line}")
    precision = (metrics.get("runtime") or {}).get("precision")
    if precision:
        lines.append(f"  precision: {precision['ran']} ({precision['reason']})")
    groups = [g for g in ("tools", "tissue", "all") if metrics.get(g)]
    if groups:
        header = f"  {'group':<8}" + "".join(f"{_short(m):>10}" for m in TABLE_METRICS)
        lines.append(header)
        for group in groups:
            row = metrics[group]
            cells = "".join(f"{100 * row[m]:>10.1f}" for m in TABLE_METRICS)
            lines.append(f"  {group:<8}{cells}")
        lines.append(f"  (percent; protocol {metrics['protocol'].get('name', '?')})")
    else:
        lines.append("  no ground truth: tracks written, not scored")
    timing = metrics.get("timing", {})
    lines.append("  time: " + ", ".join(f"{k} {v:.1f}s" for k, v in timing.items()))
    return "\n".join(lines)


def _short(metric: str) -> str:
    return {"average_jaccard": "AJ", "average_pts_within_thresh": "delta_avg",
            "occlusion_accuracy": "OA"}.get(metric, metric)
