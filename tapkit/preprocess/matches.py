"""Which frame pairs the long-range matcher runs on, and the flow check of its matches.

Pairs (``preprocess.matcher_pairs``), for T frames and ``min_match_interval`` = m:

- ``"all"``: every ordered pair with ``|i - j| >= m``, like the reference's exhaustive LoFTR
  (which also matched adjacent frames). ``(T - m)(T - m + 1)`` matcher calls: 3,422 for T = 60
  and m = 2, each 110-150 ms with SIFT at 640x512 on a CPU core, 4.5 s with LoFTR.
- ``"budget"``: at most ``match_budget`` ordered pairs, spread evenly over the intervals
  m .. T - 1 (or m .. ``match_max_interval`` when set, and then the preprocessing's anchor
  intervals beyond it; each interval gets an equal share, or all its pairs if it has fewer,
  the rest going to the others) and, within an interval, evenly over the clip in both
  directions.

Flow check (``match_flow_check``): where the pair has flow and the flow is valid at the match
(cycle-consistent, after chaining, or occluded-but-reliable, at the nearest pixel), a match that
lands more than ``match_flow_check_px`` from where the flow goes is dropped: the two sources
disagree, and cycle-valid flow is the more reliable of the two at intervals it reaches. Matches
where there is no valid flow are kept: they are exactly what the matcher is for. The reference
has no check beyond LoFTR's confidence (docs/reference.md §7.6).
"""

from __future__ import annotations

import numpy as np

from tapkit.preprocess.config import PreprocessConfig, explicit_anchors, resolve_for_clip
from tapkit.preprocess.warp import sample_points
from tapkit.types import Matches

Pair = tuple[int, int]


def match_schedule(num_frames: int, config: PreprocessConfig) -> list[Pair]:
    """The ordered pairs to match.

    Args:
        num_frames: T.
        config: ``matcher_pairs``, ``min_match_interval``, ``match_budget``,
            ``match_max_interval`` (resolved: :func:`~tapkit.preprocess.config.resolve_for_clip`).

    Returns:
        Sorted ordered pairs (i, j).

    Example:
        >>> len(match_schedule(60, PreprocessConfig()))
        3422
        >>> long = match_schedule(200, PreprocessConfig(matcher_pairs="budget",
        ...                                             match_budget_per_frame=7.5))
        >>> len(long), max(abs(i - j) for i, j in long)   # schedule auto: the window, anchors
        (1500, 192)
        >>> pairs = match_schedule(60, PreprocessConfig(matcher_pairs="budget", match_budget=100))
        >>> len(pairs), min(abs(i - j) for i, j in pairs), max(abs(i - j) for i, j in pairs)
        (100, 2, 59)
    """
    config = resolve_for_clip(config, num_frames)
    first = max(1, int(config.min_match_interval))
    last = num_frames - 1
    if config.match_max_interval is not None:
        last = min(last, int(config.match_max_interval))
    intervals = list(range(first, last + 1))
    # The anchors beyond the window have flow, so their matches can be drawn in training.
    intervals += [d for d in explicit_anchors(config) if last < d <= num_frames - 1]
    by_interval = {d: _interleaved(num_frames, d) for d in intervals}
    if config.matcher_pairs == "all":
        return sorted(p for d in intervals for p in by_interval[d])
    share = _allocate(int(config.match_budget), [len(by_interval[d]) for d in intervals])
    chosen: list[Pair] = []
    for d, count in zip(intervals, share):
        candidates = by_interval[d]
        if count <= 0:
            continue
        # Centred, evenly spaced picks: count = 1 takes the middle of the clip, not its start.
        picks = ((np.arange(count) + 0.5) * len(candidates) / count).astype(np.int64)
        chosen.extend(candidates[k] for k in picks)
    return sorted(chosen)


def _interleaved(num_frames: int, interval: int) -> list[Pair]:
    """Pairs at one interval, ordered along the clip, forward and backward alternating."""
    pairs: list[Pair] = []
    for i in range(num_frames - interval):
        pairs.extend([(i, i + interval), (i + interval, i)])
    return pairs


def _allocate(budget: int, capacity: list[int]) -> list[int]:
    """Split ``budget`` into equal shares capped by ``capacity`` (water filling)."""
    share = [0] * len(capacity)
    open_bins = [k for k, c in enumerate(capacity) if c > 0]
    left = max(0, budget)
    while left > 0 and open_bins:
        each, extra = divmod(left, len(open_bins))
        given = 0
        still_open = []
        for rank, k in enumerate(open_bins):
            want = each + (1 if rank < extra else 0)
            take = min(want, capacity[k] - share[k])
            share[k] += take
            given += take
            if share[k] < capacity[k]:
                still_open.append(k)
        left -= given
        open_bins = still_open
        if given == 0:
            break
    return share


def flow_consistent(
    matches: Matches,
    flow: np.ndarray | None,
    valid: np.ndarray | None,
    max_px: float,
) -> np.ndarray:
    """Which matches agree with the pair's flow, where the flow is valid.

    Args:
        matches: the matcher's output for pair (i, j).
        flow: float32 [H, W, 2] flow i -> j, or None if the pair has none.
        valid: bool [H, W], where that flow may be trusted (cycle-valid or occluded-reliable).
        max_px: largest allowed distance between a match's ``xy_j`` and ``xy_i + flow(xy_i)``.

    Returns:
        bool [M]: True for matches kept (consistent, or no valid flow to judge by).
    """
    keep = np.ones(len(matches), bool)
    if flow is None or valid is None or len(matches) == 0:
        return keep
    height, width = valid.shape
    predicted = matches.xy_i + sample_points(flow, matches.xy_i)
    col = np.clip(np.rint(matches.xy_i[:, 0]).astype(np.int64), 0, width - 1)
    row = np.clip(np.rint(matches.xy_i[:, 1]).astype(np.int64), 0, height - 1)
    judged = valid[row, col]
    distance = np.linalg.norm(predicted - matches.xy_j, axis=1)
    keep[judged] = distance[judged] <= max_px
    return keep
