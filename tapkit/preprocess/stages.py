"""The cached stages of preprocessing: masks, direct flow, chaining, counts and matches.

Each stage computes only what the cache lacks and writes it one atomic pair file at a time
(:mod:`tapkit.preprocess.cache`), so an interrupted stage resumes where it stopped;
:func:`tapkit.preprocess.stage.preprocess` runs them in order.
"""

from __future__ import annotations

import io
import logging
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.components.flow import FlowSupervisor
from tapkit.components.mask import MaskProvider
from tapkit.components.matcher import Matcher
from tapkit.errors import DataError
from tapkit.hashing import array_hash
from tapkit.preprocess import cache as c
from tapkit.preprocess.chain import DirectFlow, chain_sweep
from tapkit.preprocess.config import PreprocessConfig
from tapkit.preprocess.counts import PairCounts
from tapkit.preprocess.cycle import cycle_check
from tapkit.preprocess.integrity import reading, usable
from tapkit.preprocess.matches import flow_consistent, match_schedule
from tapkit.preprocess.pairs import FlowSchedule
from tapkit.preprocess.progress import PairProgress
from tapkit.preprocess.supervision import Supervision
from tapkit.types import Clip

__all__ = ["chain_stage", "counts_stage", "describe", "direct_stage", "masks_stage", "match_stage"]

# Every preprocessing line goes to the logger docs/preprocessing.md names.
log = logging.getLogger("tapkit.preprocess.stage")

Pair = tuple[int, int]


def describe(component: Any) -> dict[str, Any]:
    """A component's ``describe()``, or ``{"name": "none"}`` for a stage that has none."""
    return component.describe() if component is not None else {"name": "none"}


def masks_stage(
    clip: Clip, provider: MaskProvider | None, clip_dir: Path, shape: tuple[int, ...]
) -> np.ndarray | None:
    if provider is None:
        return None
    document = c.mask_key_document(provider, array_hash(clip.masks))
    path = clip_dir / f"masks-{c.key_of(document)}.npz"
    if usable(path):
        with reading(path), np.load(path) as data:
            return c.unpack(data["masks"], shape)
    started = time.perf_counter()
    tool = np.asarray(provider(clip))
    if tool.shape != tuple(shape):
        raise DataError(
            f"mask provider {describe(provider).get('name')!r} returned masks of shape "
            f"{tool.shape} for frames {tuple(shape)}",
            hint="a mask provider must return bool [T, H, W] at the frame size",
        )
    tool = tool.astype(bool, copy=False)
    c.save_npz(path, masks=c.pack(tool))
    log.info("masks: %d frames in %.1f s", len(tool), time.perf_counter() - started)
    return tool


def direct_stage(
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
    with PairProgress(total, total - missing, "flow", progress) as bar:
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
    next sweep's first steps); safe to share between the chaining threads."""

    def __init__(self, store: c.FlowCache, direct: Iterable[Pair], size: int) -> None:
        self.store = store
        self.direct = set(direct)
        self.size = size
        self._lru: OrderedDict[Pair, DirectFlow] = OrderedDict()
        self._lock = threading.Lock()

    def __call__(self, i: int, j: int) -> DirectFlow | None:
        pair = (i, j)
        if pair not in self.direct:
            return None
        with self._lock:
            if pair in self._lru:
                self._lru.move_to_end(pair)
                return self._lru[pair]
        value = self.store.read_direct(i, j)  # outside the lock: reads overlap
        if abs(i - j) == 1:  # only adjacent flows are read by more than one sweep
            with self._lock:
                self._lru[pair] = value
                if len(self._lru) > self.size:
                    self._lru.popitem(last=False)
        return value


def chain_threads(config: PreprocessConfig) -> int:
    """How many chaining sweeps run at once: ``config.chain_threads``, else the CPUs this
    process may use (its affinity, not the machine's count), at most 8."""
    if config.chain_threads is not None:
        return int(config.chain_threads)
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(8, cpus))


def chain_stage(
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
    todo = [sweep for sweep in sweeps if sweep[4]]

    def run(sweep: tuple[int, int, int, int, list[int]]) -> int:
        i, step, stop, _, missing = sweep
        wanted = set(missing)
        for j, chained in chain_sweep(i, step, stop, frames, reader, config):
            if j in wanted:
                store.write_chain(i, j, chained)
        return len(missing)

    started = time.perf_counter()
    with PairProgress(total, total - remaining, "chain", progress) as bar:
        # Sweeps are independent (each writes its own files): run them side by side. Why
        # threads: the sweep's work is numpy and OpenCV on whole frames, which release the
        # GIL (the 200-frame clip's 11,744 pairs: 89.1 s on one thread, 52.3 s on two).
        threads = min(len(todo), chain_threads(config))
        if threads <= 1:
            for sweep in todo:
                bar.update(run(sweep))
        else:
            pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="chain")
            try:
                for written in pool.map(run, todo):
                    bar.update(written)
            finally:
                # On an error or Ctrl-C, drop the queued sweeps instead of running them all
                # (what is written is whole: each pair file is renamed into place).
                pool.shutdown(wait=True, cancel_futures=True)
    log.info("chaining: %d pairs in %.1f s", remaining, time.perf_counter() - started)
    return remaining


def counts_stage(schedule: FlowSchedule, store: c.FlowCache, config: PreprocessConfig) -> None:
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
        if config.chain and abs(i - j) <= schedule.max_interval:  # anchors are not chained
            cycle = store.read_chain(i, j, values=False).valid
        counts.add(i, j, cycle | occluded)
    # count_maps.npy first: counts.npz is the completion marker of this stage.
    c.save_bytes(store.count_maps_path, _npy_bytes(counts.count_maps))
    c.save_npz(store.counts_path, pair_stats=counts.pair_stats)


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def match_stage(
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
    with PairProgress(len(pairs), len(pairs) - len(todo), "match", progress) as bar:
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
