"""``preprocess``: run (or resume) the cached preprocessing of one clip.

Stages, each skipped for the pairs already on disk:

1. **masks**: the mask provider on the whole clip (own key: swapping masks keeps the flows);
2. **direct flow**: the flow supervisor on the scheduled pairs (:mod:`.pairs`), in batches of
   ``batch_pairs`` ordered pairs, each unordered pair computed in both directions in the same
   batch so that the cycle check (:mod:`.cycle`) can run at once;
3. **chaining** (``chain``): one sweep per frame and direction (:mod:`.chain`);
4. **counts**: pair statistics and count maps (:mod:`.counts`), from the stored masks;
5. **matches**: the matcher on the match pairs (:mod:`.matches`), checked against the flow.

Interrupting it (Ctrl-C, a crash, a killed job) loses at most the batch in flight; calling it
again with the same inputs continues where it stopped. The stages are in
:mod:`tapkit.preprocess.stages`, their progress display in :mod:`tapkit.preprocess.progress`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.components.flow import FlowSupervisor
from tapkit.components.mask import MaskProvider
from tapkit.components.matcher import Matcher
from tapkit.errors import DataError
from tapkit.hashing import array_hash
from tapkit.preprocess import cache as c
from tapkit.preprocess.config import PreprocessConfig, resolve_for_clip
from tapkit.preprocess.pairs import FlowSchedule, flow_schedule
from tapkit.preprocess.stages import (
    chain_stage,
    counts_stage,
    describe,
    direct_stage,
    masks_stage,
    match_stage,
)
from tapkit.preprocess.supervision import Supervision
from tapkit.types import Clip

__all__ = ["direct_flows", "preprocess"]

log = logging.getLogger(__name__)

Pair = tuple[int, int]


def _check_frames(clip: Clip) -> np.ndarray:
    frames = np.asarray(clip.frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise DataError(
            f"clip {clip.name!r}: frames must be uint8 [T, H, W, 3], got {frames.dtype} "
            f"{frames.shape}",
            hint="read the video with tapkit.data, which delivers RGB uint8 frames",
        )
    return np.ascontiguousarray(frames)


def preprocess(
    clip: Clip,
    flow: FlowSupervisor,
    matcher: Matcher | None,
    masks: MaskProvider | None,
    config: PreprocessConfig,
    cache_root: Path,
    progress: bool = True,
) -> Supervision:
    """Compute, or load from the cache, the flows, matches and masks of a clip.

    Args:
        clip: the clip (frames uint8 [T, H, W, 3]; ``clip.masks`` for ``mask=files``).
        flow: the flow supervisor, called with batches of torch uint8 [B, H, W, 3] on its
            device.
        matcher: the long-range matcher, or None for no matches.
        masks: the mask provider, or None for no masks.
        config: the preprocessing options.
        cache_root: the cache folder (one sub-folder per clip content,
            :mod:`tapkit.preprocess.cache`).
        progress: report progress: a tqdm bar per stage when stderr is a terminal, else an
            INFO log line every 10 % or 30 s (done/total, rate, ETA); False for neither.

    Returns:
        The :class:`~tapkit.preprocess.supervision.Supervision`.

    Raises:
        DataError: frames of the wrong type, or masks of the wrong shape.
    """
    frames = _check_frames(clip)
    num_frames, height, width = frames.shape[:3]
    started = time.perf_counter()
    requested = config
    # schedule=auto and the per-frame match budget become explicit values for this clip
    # before anything is hashed, so the key is that of the equivalent explicit config.
    config = resolve_for_clip(config, num_frames)
    if config != requested:
        log.info("preprocess: schedule %s -> %s (max interval %s, anchors %s), match budget "
                 "%d for %d frames", requested.schedule, config.schedule, config.max_interval,
                 config.anchor_intervals if isinstance(config.anchor_intervals, list) else "none",
                 config.match_budget, num_frames)

    frames_hash = array_hash(frames)
    assert frames_hash is not None
    clip_dir = Path(cache_root) / c.clip_folder_name(clip.name, frames_hash)
    flow_document = c.flow_key_document(frames_hash, flow, config)
    flow_dir = clip_dir / f"flow-{c.key_of(flow_document)}"
    schedule = flow_schedule(num_frames, config)
    store = c.FlowCache(flow_dir, height, width)
    _write_manifest(store, flow_document, clip, frames.shape, schedule, config, complete=False)
    log.info(
        "preprocess %s: %d frames %dx%d, %d direct + %d chained flow pairs, cache %s",
        clip.name,
        num_frames,
        width,
        height,
        schedule.flow_calls,
        len(schedule.chained_only),
        flow_dir,
    )

    timings: dict[str, float] = {}
    computed: dict[str, int] = {}

    mark = time.perf_counter()
    tool_masks = masks_stage(clip, masks, clip_dir, frames.shape[:3])
    timings["masks"] = time.perf_counter() - mark

    mark = time.perf_counter()
    computed["flow_pairs"], timings["flow_supervisor"] = direct_stage(
        frames, flow, schedule, store, config, progress
    )
    timings["flow"] = time.perf_counter() - mark

    mark = time.perf_counter()
    computed["chain_pairs"] = 0
    if config.chain and num_frames > 1:
        computed["chain_pairs"] = chain_stage(frames, schedule, store, config, progress)
    timings["chain"] = time.perf_counter() - mark

    mark = time.perf_counter()
    counts_stage(schedule, store, config)
    timings["counts"] = time.perf_counter() - mark

    mark = time.perf_counter()
    match_dir = None
    computed["match_pairs"] = 0
    if matcher is not None:
        match_dir, computed["match_pairs"] = match_stage(
            frames, matcher, store, schedule, config, progress
        )
    timings["matches"] = time.perf_counter() - mark

    _write_manifest(store, flow_document, clip, frames.shape, schedule, config, complete=True)
    components = {"flow": describe(flow), "matcher": describe(matcher), "mask": describe(masks)}
    timings["total"] = time.perf_counter() - started
    log.info("preprocess %s: done in %.1f s", clip.name, timings["total"])
    supervision = Supervision(flow_dir, match_dir, tool_masks, components)
    supervision.timings = timings
    supervision.computed = computed
    return supervision


def _write_manifest(
    store: c.FlowCache,
    document: dict[str, Any],
    clip: Clip,
    shape: tuple[int, ...],
    schedule: FlowSchedule,
    config: PreprocessConfig,
    complete: bool,
) -> None:
    existing = c.load_json(store.manifest_path)
    if existing is not None and existing.get("complete") and not complete:
        return  # a finished cache stays marked finished while it is re-read
    c.save_json(
        store.manifest_path,
        {
            "format_version": c.FORMAT_VERSION,
            "key": document,
            "clip": clip.name,
            "source": clip.source,
            "num_frames": int(shape[0]),
            "height": int(shape[1]),
            "width": int(shape[2]),
            "schedule": config.schedule,
            "max_interval": schedule.max_interval,
            "anchor_intervals": list(schedule.anchors),
            "chain": bool(config.chain),
            "direct_pairs": [list(p) for p in schedule.direct],
            "chained_only_pairs": [list(p) for p in schedule.chained_only],
            "complete": complete,
        },
    )


def direct_flows(
    frames: np.ndarray,
    flow: FlowSupervisor,
    pairs: Iterable[Pair],
    store: c.FlowCache,
    config: PreprocessConfig,
    progress: bool = True,
) -> int:
    """Compute into ``store`` the direct flows of arbitrary ordered pairs, skipping stored ones.

    For a tracker that needs pairs outside a schedule (MFT's query-frame pairs): the same
    batching, cycle check and atomic per-pair files as the direct stage of :func:`preprocess`.
    Each pair is computed in both directions (the cycle check needs both).

    Args:
        frames: uint8 [T, H, W, 3].
        flow: the flow supervisor.
        pairs: ordered (i, j) frame pairs; pairs with i == j are ignored.
        store: the folder the pair files go to.
        config: ``batch_pairs`` and the cycle-check thresholds.
        progress: as for :func:`preprocess`.

    Returns:
        The number of pair files written (0 when all were stored).
    """
    wanted = {(int(i), int(j)) for i, j in pairs if int(i) != int(j)}
    wanted |= {(j, i) for i, j in wanted}
    longest = max((abs(i - j) for i, j in wanted), default=0)
    schedule = FlowSchedule(len(frames), longest, tuple(sorted(wanted)), ())
    written, _ = direct_stage(np.ascontiguousarray(frames), flow, schedule, store, config, progress)
    return written
