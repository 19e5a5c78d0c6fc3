"""The stages of a run other than tracking, each a function of explicit inputs: the run dir,
seeding, the queries, the dense grid, scoring, the overlay and the closing table."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.types import Clip, Queries, Tracks

log = logging.getLogger(__name__)

#: The metrics printed in the closing table (all are in metrics.json).
TABLE_METRICS = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy")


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


def choose_queries(clip: Clip, data: Any) -> Queries:
    """The clip's own queries (a query file), else the annotation's, else a regular grid."""
    if clip.queries is not None:
        return clip.queries
    if clip.truth is not None:
        return clip.truth.queries
    from tapkit.data.queries import grid_queries

    step = int(getattr(data, "grid_step", 16) or 16)
    return grid_queries(clip, step=step)


def dense_grid_queries(clip: Clip, step: int) -> Queries:
    """A regular grid at frame 0 (working pixels), every ``step`` pixels."""
    from tapkit.data.queries import grid_queries

    return grid_queries((clip.width, clip.height), step=step, t=0)


def concat_queries(first: Queries, second: Queries) -> Queries:
    return Queries(
        t=np.concatenate([first.t, second.t]),
        xy=np.concatenate([first.xy, second.xy]),
        group=np.concatenate([first.group, second.group]),
    )


def split_tracks(tracks: Tracks, count: int) -> tuple[Tracks, Tracks]:
    head = Tracks(tracks.xy[:count], tracks.occluded[:count], tracks.occlusion_score[:count])
    tail = Tracks(tracks.xy[count:], tracks.occluded[count:], tracks.occlusion_score[count:])
    return head, tail


def clip_query_mode(data: Any) -> str:
    """The TAP-Vid rule the clip's annotated queries were sampled with: ``'strided'`` for a
    TAP-Vid pkl read with ``data.query_mode=strided``, else ``'first'`` (every other reader
    queries each track once, at its first visible frame)."""
    if str(getattr(data, "kind", "")) == "tapvid":
        return str(getattr(data, "query_mode", "first") or "first")
    return "first"


def scoring_protocol(eval_config: Any, data: Any) -> str:
    """The protocol a run scores with: ``eval.protocol``, except that queries sampled with the
    'strided' rule are scored with it (``tapvid_strided``), as the official evaluation does;
    the 'first' rule would skip every frame before each query."""
    from tapkit.eval import ScoreProtocol, protocol_for_query_mode

    protocol = str(eval_config.protocol)
    query_mode = clip_query_mode(data)
    if query_mode != "first" and protocol == ScoreProtocol.TAPVID_FIRST.value:
        protocol = protocol_for_query_mode(query_mode).value
        log.info("queries sampled %s: scoring with %s instead of %s",
                 query_mode, protocol, eval_config.protocol)
    return protocol


def score(clip: Clip, tracks: Tracks, eval_config: Any, data: Any) -> dict[str, Any]:
    """Score ``tracks`` (input-frame pixels) against the clip's ground truth: metrics.json's
    per-group scores and the protocol."""
    from tapkit.eval import score_tracks

    truth = clip.truth
    assert truth is not None
    from tapkit.data.truth import scorable

    protocol = scoring_protocol(eval_config, data)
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
        oob_rule=str(eval_config.oob_rule) if protocol == "surgmotion_paper" else None,
        include_temporal_coherence=bool(eval_config.temporal_coherence),
    )
    if protocol != str(eval_config.protocol):
        scores["protocol"]["requested"] = str(eval_config.protocol)
    why = unscored_reason(scores["counts"], clip, data)
    if why is not None:
        log.warning("%s", why)
        scores["unscored"] = why
    return scores


def unscored_reason(counts: dict[str, Any], clip: Clip, data: Any) -> str | None:
    """Why a run with ground truth scored nothing (its metrics are NaN), or None.

    Sparse labels (e.g. BADJA's on 10 irregular frames of 50) can all be dropped by a frame
    selection; the metrics then have no entry to count, and a NaN without a reason reads as a
    bug. The message names the clip, the frames kept and the knobs that chose them.
    """
    total = counts.get("all") or {}
    if int(total.get("points", 0)) == 0 or int(total.get("evaluated", 0)) > 0:
        return None
    stride, max_frames = getattr(data, "stride", 1), getattr(data, "max_frames", None)
    knobs = ([f"data.stride={stride}"] if stride not in (None, 1) else []) + (
        [f"data.max_frames={max_frames}"] if max_frames is not None else [])
    cause = (f"the frame selection ({', '.join(knobs)}) kept no labelled frame after the "
             "query frames: lower it" if knobs else
             "the ground truth has no labelled entry after the query frames")
    return (f"{clip.name}: nothing to score in the {clip.num_frames} frames kept ({cause}); "
            "the metrics are NaN")


def write_overlay(
    run_dir: Path, clip: Clip, tracks: Tracks, queries: Queries, trail: int,
    progress: bool = False,
) -> dict[str, Any]:
    """``<run dir>/overlay.mp4`` (drawn and encoded a frame at a time, with an ETA when
    ``progress``); its metrics.json entry."""
    from tapkit.viz import write_overlay as draw

    info = draw(
        run_dir / "overlay.mp4", clip.frames, tracks, queries.group, fps=clip.fps,
        trail=int(trail), progress=progress,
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
        if metrics.get("unscored"):
            lines.append(f"  {metrics['unscored']}")
    else:
        lines.append("  no ground truth: tracks written, not scored")
    timing = metrics.get("timing", {})
    lines.append("  time: " + ", ".join(f"{k} {v:.1f}s" for k, v in timing.items()))
    return "\n".join(lines)


def _short(metric: str) -> str:
    return {"average_jaccard": "AJ", "average_pts_within_thresh": "delta_avg",
            "occlusion_accuracy": "OA"}.get(metric, metric)
