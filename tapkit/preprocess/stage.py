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
again with the same inputs continues where it stopped.
"""

from __future__ import annotations

import io
import logging
import sys
import time
from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.components.flow import FlowSupervisor
from tapkit.components.mask import MaskProvider
from tapkit.components.matcher import Matcher
from tapkit.errors import DataError
from tapkit.preprocess import cache as c
from tapkit.preprocess.chain import DirectFlow, chain_sweep
from tapkit.preprocess.config import PreprocessConfig
from tapkit.preprocess.counts import PairCounts
from tapkit.preprocess.cycle import cycle_check
from tapkit.preprocess.integrity import reading, usable
from tapkit.preprocess.matches import flow_consistent, match_schedule
from tapkit.preprocess.pairs import FlowSchedule, flow_schedule
from tapkit.preprocess.supervision import Supervision
from tapkit.progress import format_duration
from tapkit.types import Clip

log = logging.getLogger(__name__)

Pair = tuple[int, int]


#: Without a terminal, a progress line is logged each time this share of a stage is done ...
PROGRESS_LOG_FRACTION = 0.1
#: ... or when this many seconds have passed since the last line, whichever comes first.
PROGRESS_LOG_SECONDS = 30.0
_clock = time.monotonic  # the progress lines' clock (a module attribute so tests can move it)


class _Progress:
    """A tqdm bar on stderr when it is a terminal; otherwise (a batch or SLURM job, stderr in
    a file) an INFO line with done/total, rate and ETA every 10 % or 30 s, so that such jobs
    still see how far a stage is. Nothing at all when ``enabled`` is False.
    """

    def __init__(self, total: int, initial: int, desc: str, enabled: bool) -> None:
        from tqdm.auto import tqdm

        terminal = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
        self.bar = tqdm(
            total=total,
            initial=initial,
            desc=desc,
            unit="pair",
            file=sys.stderr,
            disable=not (enabled and terminal),
            dynamic_ncols=True,
            leave=False,
        )
        self.logging = enabled and not terminal
        self.desc, self.total, self.initial, self.done = desc, total, initial, initial
        self.started = self.last_time = _clock()
        self.step = max(1, int(total * PROGRESS_LOG_FRACTION))
        self.next_done = initial + self.step

    def update(self, count: int) -> None:
        from tapkit.progress import notify

        self.bar.update(count)
        self.done += count
        elapsed = _clock() - self.started
        rate = (self.done - self.initial) / elapsed if elapsed > 0 else 0.0
        # The Python API's progress callback (tapkit.progress.listening), terminal or not.
        notify(self.desc, self.done, self.total, (self.total - self.done) / rate if rate else None)
        if not self.logging:
            return
        now = _clock()
        if self.done < self.total and (
            self.done < self.next_done and now - self.last_time < PROGRESS_LOG_SECONDS
        ):
            return
        self.next_done = self.done + self.step
        self.last_time = now
        elapsed = now - self.started
        rate = (self.done - self.initial) / elapsed if elapsed > 0 else float("inf")
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        log.info(
            "%s: %d/%d pairs (%.0f %%), %.1f pairs/s, elapsed %s, ETA %s",
            self.desc,
            self.done,
            self.total,
            100.0 * self.done / max(1, self.total),
            rate,
            format_duration(elapsed),
            format_duration(left),
        )

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


def _describe(component: Any) -> dict[str, Any]:
    return component.describe() if component is not None else {"name": "none"}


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

    frames_hash = c.array_hash(frames)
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
    tool_masks = _masks_stage(clip, masks, clip_dir, frames.shape[:3])
    timings["masks"] = time.perf_counter() - mark

    mark = time.perf_counter()
    computed["flow_pairs"], timings["flow_supervisor"] = _direct_stage(
        frames, flow, schedule, store, config, progress
    )
    timings["flow"] = time.perf_counter() - mark

    mark = time.perf_counter()
    computed["chain_pairs"] = 0
    if config.chain and num_frames > 1:
        computed["chain_pairs"] = _chain_stage(frames, schedule, store, config, progress)
    timings["chain"] = time.perf_counter() - mark

    mark = time.perf_counter()
    _counts_stage(schedule, store, config)
    timings["counts"] = time.perf_counter() - mark

    mark = time.perf_counter()
    match_dir = None
    computed["match_pairs"] = 0
    if matcher is not None:
        match_dir, computed["match_pairs"] = _match_stage(
            frames, matcher, store, schedule, config, progress
        )
    timings["matches"] = time.perf_counter() - mark

    _write_manifest(store, flow_document, clip, frames.shape, schedule, config, complete=True)
    components = {"flow": _describe(flow), "matcher": _describe(matcher), "mask": _describe(masks)}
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
            "chain": bool(config.chain),
            "direct_pairs": [list(p) for p in schedule.direct],
            "chained_only_pairs": [list(p) for p in schedule.chained_only],
            "complete": complete,
        },
    )


# Stages -------------------------------------------------------------------------------------


def _masks_stage(
    clip: Clip, provider: MaskProvider | None, clip_dir: Path, shape: tuple[int, ...]
) -> np.ndarray | None:
    if provider is None:
        return None
    document = c.mask_key_document(provider, c.array_hash(clip.masks))
    path = clip_dir / f"masks-{c.key_of(document)}.npz"
    if usable(path):
        with reading(path), np.load(path) as data:
            return c.unpack(data["masks"], shape)
    started = time.perf_counter()
    tool = np.asarray(provider(clip))
    if tool.shape != tuple(shape):
        raise DataError(
            f"mask provider {_describe(provider).get('name')!r} returned masks of shape "
            f"{tool.shape} for frames {tuple(shape)}",
            hint="a mask provider must return bool [T, H, W] at the frame size",
        )
    tool = tool.astype(bool, copy=False)
    c.save_npz(path, masks=c.pack(tool))
    log.info("masks: %d frames in %.1f s", len(tool), time.perf_counter() - started)
    return tool


def _direct_stage(
    frames: np.ndarray,
    flow: FlowSupervisor,
    schedule: FlowSchedule,
    store: c.FlowCache,
    config: PreprocessConfig,
    progress: bool,
) -> tuple[int, float]:
    """Compute the missing direct flows; returns (pair files written, seconds in the
    supervisor)."""
    import torch

    units = schedule.unordered_direct()
    todo = [
        (i, j)
        for i, j in units
        if not (_done(store.direct_path(i, j)) and _done(store.direct_path(j, i)))
    ]
    total = 2 * len(units)
    if not todo:
        return 0, 0.0
    # A run killed between the two files of a pair left one direction: both are computed
    # again (the cycle check needs both) but the finished file is kept, not rewritten.
    missing = sum(not _done(store.direct_path(a, b)) for i, j in todo for a, b in ((i, j), (j, i)))
    per_batch = max(1, int(config.batch_pairs) // 2)
    started = time.perf_counter()
    in_supervisor = 0.0
    with _Progress(total, total - missing, "flow", progress) as bar:
        for start in range(0, len(todo), per_batch):
            batch = todo[start : start + per_batch]
            sources = [i for i, _ in batch] + [j for _, j in batch]
            targets = [j for _, j in batch] + [i for i, _ in batch]
            images_i = torch.from_numpy(frames[sources]).to(flow.device)
            images_j = torch.from_numpy(frames[targets]).to(flow.device)
            mark = time.perf_counter()
            with torch.no_grad():
                out = flow(images_i, images_j)
            flows = _flow_to_numpy(out, len(sources), frames.shape[1:3])
            in_supervisor += time.perf_counter() - mark
            for k, (i, j) in enumerate(batch):
                forward, backward = flows[k], flows[k + len(batch)]
                interval = abs(i - j)
                for a, b, f_ab, f_ba in ((i, j, forward, backward), (j, i, backward, forward)):
                    if _done(store.direct_path(a, b)):
                        continue
                    valid, occluded = cycle_check(
                        f_ab, f_ba, interval, config, frames[a], frames[b]
                    )
                    store.write_direct(a, b, DirectFlow(f_ab, valid, occluded))
                    bar.update(1)
    elapsed = time.perf_counter() - started
    log.info(
        "direct flow: %d pairs in %.1f s (%.1f ms per pair)",
        missing,
        elapsed,
        1e3 * elapsed / max(1, missing),
    )
    return missing, in_supervisor


def _flow_to_numpy(out: Any, count: int, size: tuple[int, int]) -> np.ndarray:
    array = out.detach().to("cpu").float().numpy() if hasattr(out, "detach") else np.asarray(out)
    expected = (count, size[0], size[1], 2)
    if array.shape != expected:
        raise DataError(
            f"the flow supervisor returned shape {array.shape}, expected {expected}",
            hint="a flow supervisor must return float32 [B, H, W, 2] for uint8 [B, H, W, 3] input",
        )
    finite = np.isfinite(array).all(axis=-1)
    if not finite.all():
        # Non-finite flow can only fail the cycle check; store 0 there rather than NaN.
        log.warning("flow supervisor returned %d non-finite vectors", int((~finite).sum()))
        array = np.where(finite[..., None], array, 0.0)
    return array.astype(np.float32, copy=False)


def _done(path: Path) -> bool:
    # Files are written atomically (temp + rename), so an existing file is a complete one,
    # unless a power cut or a bad copy damaged it: then it is deleted and computed again.
    return usable(path)


class _DirectReader:
    """Direct flows read from the cache with a small LRU (adjacent flows are reused by the
    next sweep's first steps)."""

    def __init__(self, store: c.FlowCache, direct: Iterable[Pair], size: int) -> None:
        self.store = store
        self.direct = set(direct)
        self.size = size
        self._lru: OrderedDict[Pair, DirectFlow] = OrderedDict()

    def __call__(self, i: int, j: int) -> DirectFlow | None:
        pair = (i, j)
        if pair not in self.direct:
            return None
        if pair in self._lru:
            self._lru.move_to_end(pair)
            return self._lru[pair]
        value = self.store.read_direct(i, j)
        if abs(i - j) == 1:  # only adjacent flows are read by more than one sweep
            self._lru[pair] = value
            if len(self._lru) > self.size:
                self._lru.popitem(last=False)
        return value


def _chain_stage(
    frames: np.ndarray,
    schedule: FlowSchedule,
    store: c.FlowCache,
    config: PreprocessConfig,
    progress: bool,
) -> int:
    """Run the chaining sweeps that have missing pairs; returns the pairs written."""
    num_frames = schedule.num_frames
    longest = schedule.max_interval
    sweeps = []
    for i in range(num_frames):
        for step in (1, -1):
            stop = min(num_frames - 1, i + longest) if step > 0 else max(0, i - longest)
            if stop == i:
                continue
            targets = range(i + step, stop + step, step)
            missing = [j for j in targets if not _done(store.chain_path(i, j))]
            sweeps.append((i, step, stop, len(targets), missing))
    total = sum(s[3] for s in sweeps)
    remaining = sum(len(s[4]) for s in sweeps)
    if remaining == 0:
        return 0
    reader = _DirectReader(store, schedule.direct, size=2 * min(longest, 64) + 4)
    started = time.perf_counter()
    with _Progress(total, total - remaining, "chain", progress) as bar:
        for i, step, stop, _, missing in sweeps:
            if not missing:
                continue
            wanted = set(missing)
            for j, chained in chain_sweep(i, step, stop, frames, reader, config):
                if j in wanted:
                    store.write_chain(i, j, chained)
                    bar.update(1)
    log.info("chaining: %d pairs in %.1f s", remaining, time.perf_counter() - started)
    return remaining


def _counts_stage(schedule: FlowSchedule, store: c.FlowCache, config: PreprocessConfig) -> None:
    if usable(store.count_maps_path) and usable(store.counts_path):
        return
    height, width = store.shape
    counts = PairCounts(schedule.num_frames, height, width)
    direct = set(schedule.direct)
    for i, j in sorted(direct | set(schedule.chained_only)):
        occluded = np.zeros((height, width), bool)
        if (i, j) in direct:
            stored = store.read_direct(i, j, flow=False)
            occluded, cycle = stored.occluded_reliable, stored.cycle_valid
        if config.chain:
            cycle = store.read_chain(i, j, values=False).valid
        counts.add(i, j, cycle | occluded)
    # count_maps.npy first: counts.npz is the completion marker of this stage.
    c.save_bytes(store.count_maps_path, _npy_bytes(counts.count_maps))
    c.save_npz(store.counts_path, pair_stats=counts.pair_stats)


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _match_stage(
    frames: np.ndarray,
    matcher: Matcher,
    store: c.FlowCache,
    schedule: FlowSchedule,
    config: PreprocessConfig,
    progress: bool,
) -> tuple[Path, int]:
    """Match the missing pairs; returns the match folder and the pairs matched."""
    document = c.match_key_document(matcher, config)
    match_dir = store.root / f"matches-{c.key_of(document)}"
    pairs = match_schedule(schedule.num_frames, config)
    c.save_json(
        match_dir / "manifest.json",
        {
            "key": document,
            "pairs": [list(p) for p in pairs],
            "flow_check": bool(config.match_flow_check),
        },
    )
    todo = [p for p in pairs if not _done(match_dir / c.pair_name(*p))]
    if not todo:
        return match_dir, 0
    # The flow check reads the pair's final flow through the same code the trainer uses.
    flows = Supervision(store.root, None, None, {})
    started = time.perf_counter()
    dropped = kept = 0
    with _Progress(len(pairs), len(pairs) - len(todo), "match", progress) as bar:
        for i, j in todo:
            matches = matcher(frames[i], frames[j])
            consistent = np.ones(len(matches), bool)
            if config.match_flow_check and flows.has_flow(i, j) and len(matches):
                pair = flows.flow(i, j)
                consistent = flow_consistent(
                    matches, pair.flow, pair.valid, float(config.match_flow_check_px)
                )
            dropped += int((~consistent).sum())
            kept += int(consistent.sum())
            c.write_matches(match_dir / c.pair_name(i, j), matches, consistent)
            bar.update(1)
    log.info(
        "matches: %d pairs in %.1f s, %d matches kept, %d dropped by the flow check",
        len(todo),
        time.perf_counter() - started,
        kept,
        dropped,
    )
    return match_dir, len(todo)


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
    written, _ = _direct_stage(
        np.ascontiguousarray(frames), flow, schedule, store, config, progress
    )
    return written
