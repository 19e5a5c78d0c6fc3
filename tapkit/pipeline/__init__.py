"""A run, in one direction: what ``python -m tapkit`` (and :func:`tapkit.track`) does with a
composed config.

::

    compose (Hydra) -> settings -> read -> preprocess -> track -> write -> evaluate -> visualise
       cfg          RunSettings  Clip,    supervision  Tracks   tracks.npz metrics.json overlay.mp4
                                 Queries  (if asked)            tracks.csv

1. :class:`~tapkit.pipeline.settings.RunSettings`: the config validated and typed, once;
   nothing below reads the DictConfig.
2. read the clip (``data``), choose the queries (a file, the annotation, or a grid) and
   resize to the working resolution if one is set;
3. build the tracker, and the components it :attr:`~tapkit.components.tracker.Tracker.uses`
   (:class:`~tapkit.pipeline.components.ComponentBuilder`, the one place components are
   instantiated, fallbacks recorded); preprocess the clip if the tracker needs supervision;
4. ``tracker.track(inputs, queries)``: the tracker gets everything as explicit inputs
   (:class:`~tapkit.components.tracker.TrackInputs`) and returns tracks; nothing calls back;
5. map the tracks back to input-frame pixels and write ``tracks.npz`` and ``tracks.csv``;
6. score against the ground truth, if any, into ``metrics.json`` (per group, the protocol,
   the components that actually ran, wall time per stage) and print a short table;
7. draw ``overlay.mp4``.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

from tapkit.pipeline.settings import RunSettings, run_dir_of
from tapkit.pipeline.stages import format_summary, make_run_dir
from tapkit.types import Clip

log = logging.getLogger(__name__)

__all__ = ["RunSettings", "format_summary", "make_run_dir", "prepare_inputs", "run_dir_of",
           "run_pipeline"]


def prepare_inputs(tracker: Any, clip: Clip, settings: RunSettings, builder: Any,
                   timer: Any) -> Any:
    """Build what ``tracker`` asks for and return its :class:`TrackInputs`: the components
    of :attr:`~tapkit.components.tracker.Tracker.uses`, and the clip's preprocessing when
    it :attr:`~tapkit.components.tracker.Tracker.needs_supervision`.

    Args:
        tracker: the built tracker.
        clip: the clip at working resolution.
        settings: the run's settings.
        builder: the run's :class:`~tapkit.pipeline.components.ComponentBuilder`.
        timer: the run's :class:`~tapkit.pipeline.components.StageTimer`.
    """
    from tapkit.components.tracker import TrackInputs
    from tapkit.pipeline.stages import seed_everything
    from tapkit.registry import RUNTIME_ARGS, SUPERVISORS

    supervision = None
    if tracker.needs_supervision:
        from tapkit.preprocess import preprocess

        flow, matcher, masks = (builder.build(kind) for kind in SUPERVISORS)
        with timer.stage("preprocess"):
            supervision = preprocess(clip, flow, matcher, masks, settings.preprocess,
                                     settings.preprocess_cache, progress=settings.progress)
    components: dict[str, Any] = {}
    for kind in tracker.uses:
        runtime: dict[str, Any] = {}
        if "num_frames" in RUNTIME_ARGS.get(kind, ()):  # a model of the clip (deformation)
            # Seeded again so that the initialisation does not depend on what reading and
            # preprocessing drew (a cached and a computed supervision init alike).
            seed_everything(settings.seed)
            runtime["num_frames"] = clip.num_frames
        components[kind] = builder.build(kind, **runtime)
    return TrackInputs(clip=clip, components=components, settings=settings,
                       run_dir=settings.run_dir, supervision=supervision, stage=timer.stage)


def run_pipeline(cfg: Any, host: Any, run_dir: Path | None = None,
                 clip: Clip | None = None) -> float | None:
    """Run one job. Returns the tools AJ (or all-points AJ) when ground truth exists, so
    Hydra sweepers can optimise it; else None.

    ``clip``: a clip already in memory (the Python API's arrays), used instead of reading
    ``cfg.data``; its ``queries`` win over a grid as they do for a query file."""
    from tapkit.components.device import check_trainer
    from tapkit.data import WorkingResolution, load_clip, write_json, write_tracks
    from tapkit.data.atomic import atomic_write_text
    from tapkit.data.export import write_tracks_csv
    from tapkit.data.stream import is_lazy
    from tapkit.engine.finite import check_finite_tracks
    from tapkit.pipeline import stages
    from tapkit.pipeline.components import ComponentBuilder, StageTimer

    started = time.perf_counter()
    settings = RunSettings.from_config(cfg, host.registry, run_dir)  # before any data is read
    check_trainer(settings.trainer)  # GPUs this machine lacks: before the clip is read
    make_run_dir(settings.run_dir)
    stages.seed_everything(settings.seed)
    timer = StageTimer()

    # Read.
    with timer.stage("load"):
        clip = load_clip(settings.data, settings.cache_dir) if clip is None else clip
        queries = stages.choose_queries(clip, settings.data)
    log.info("clip %s: %d frames of %dx%d, %d queries (%s)", clip.name, clip.num_frames,
             clip.width, clip.height, len(queries), clip.source)
    resolution = WorkingResolution.from_config(getattr(settings.data, "resolution", None), clip)
    work_clip = resolution.clip_to_work(clip)
    work_queries = resolution.queries_to_work(queries)

    # Build and preprocess.
    builder = ComponentBuilder(host.registry, settings.components, settings.loss_terms,
                               settings.device, clip_has_masks=work_clip.masks is not None)
    tracker = builder.build("tracker")
    inputs = prepare_inputs(tracker, work_clip, settings, builder, timer)

    # Track: the user's queries and the dense grid in one pass (a TTO method trains once).
    dense_step = int(settings.output.dense_grid or 0)
    dense_queries = stages.dense_grid_queries(work_clip, dense_step) if dense_step > 0 else None
    asked = work_queries if dense_queries is None else stages.concat_queries(work_queries,
                                                                            dense_queries)
    with timer.stage("track"):
        both = tracker.track(inputs, asked)
    # Whatever the tracker, a non-finite position is never written as a result.
    check_finite_tracks(both.xy, both.occlusion_score, tracker=settings.method)
    work_tracks, dense_tracks = stages.split_tracks(both, len(work_queries))
    tracks = resolution.tracks_to_input(work_tracks)

    # Write.
    out = settings.run_dir
    write_tracks(out / "tracks.npz", tracks, queries)
    write_tracks_csv(out / "tracks.csv", tracks, queries)
    outputs: dict[str, Any] = {"tracks": "tracks.npz", "tracks_csv": "tracks.csv"}
    if dense_queries is not None:
        write_tracks(out / "dense_tracks.npz", resolution.tracks_to_input(dense_tracks),
                     resolution.queries_to_input(dense_queries))
        outputs["dense_tracks"] = "dense_tracks.npz"

    # Visualise.
    if settings.output.overlay:
        with timer.stage("overlay"):
            outputs["overlay"] = stages.write_overlay(out, clip, tracks, queries,
                                                      settings.output.trail, settings.progress)
    if settings.output.contact_sheet:
        from tapkit.viz import contact_sheet

        contact_sheet(out / "sheet.png", clip.frames, tracks, queries.group,
                      trail=int(settings.output.trail),
                      title=f"{settings.method} on {clip.name}")
        outputs["contact_sheet"] = "sheet.png"

    # Evaluate.
    metrics: dict[str, Any] = {
        "sequence": clip.name, "source": clip.source, "method": settings.method,
        "frames": clip.num_frames, "frame_size": [clip.width, clip.height],
        "working_size": [work_clip.width, work_clip.height],
        "frames_streamed": is_lazy(clip.frames), "queries": len(queries),
        "device": settings.device, "components": builder.record.ran,
        "substitutions": builder.record.substitutions(), "runtime": dict(inputs.runtime),
        "outputs": outputs,
    }
    result = None
    if clip.truth is not None:
        with timer.stage("eval"):
            scores = stages.score(clip, tracks, settings.eval, settings.data)
        metrics.update(scores)
        tools = scores.get("tools") or {}
        everything = scores.get("all") or {}
        result = tools.get("average_jaccard", everything.get("average_jaccard"))
    timer.seconds["total"] = time.perf_counter() - started
    metrics["timing"] = {k: round(v, 3) for k, v in timer.seconds.items()}
    write_json(out / "metrics.json", metrics)
    from omegaconf import OmegaConf

    atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(settings.config, resolve=False))

    print(format_summary(metrics, out))
    for line in builder.record.substitutions():
        log.warning("substituted: %s", line)
    return None if result is None or not math.isfinite(result) else float(result)
