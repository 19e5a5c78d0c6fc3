"""Which ordered frame pairs get optical flow, and what each schedule costs.

Two schedules (``preprocess.schedule``), for a clip of T frames, ``max_interval`` = M
(default T - 1), and ``"auto"`` (the default), which is ``"all"`` for clips of up to
``all_pairs_max_frames`` (60) frames and ``"window"`` with M = max(window_intervals) = 32
beyond (:func:`~tapkit.preprocess.config.resolve_for_clip`): direct calls and stored pairs
then grow linearly in T (about 20 T and 64 T), where ``"all"`` grows as T^2:

``"all"`` (the reference, docs/reference.md §5.1)
    Direct flow for every ordered pair with 1 <= |i - j| <= M. Flow-supervisor calls:
    ``sum_{d=1..M} 2 (T - d)``, which is T (T - 1) for M = T - 1: 3,540 for T = 60 and 62,250
    for T = 250. With chaining on, chained flow improves the direct flow where the latter is
    not cycle-consistent; no extra pair is added.

``"window"``
    Direct flow only for the intervals in ``window_intervals`` (default 1, 2, 3, 4, 6, 8, 12, 16,
    24, 32; both directions), and chained flow (composition of cycle-consistent adjacent flows,
    :mod:`tapkit.preprocess.chain`) for every other pair up to M. Flow-supervisor calls:
    ``sum_{d in W, d <= M} 2 (T - d)``: 984 for T = 60 (28 % of all pairs) and 4,784 for
    T = 250 (8 %). Chaining costs a few bilinear warps and one file write per chained pair
    (27.5 ms at 640x512, measured on a loaded 2-core CPU), far less than a RAFT call.

**Anchors** (``anchor_intervals``, "auto" on long clips under ``schedule="auto"``)
    A few intervals beyond M (48, 64, 96, 128, 192, ... below T for M = 32) get direct flow,
    never chained, and matches: without them nothing ties frames more than M apart, and a
    region that leaves the view for longer than M frames comes back unrelated to where it
    was. They add ``sum_a 2 (T - a)`` calls: 1,444 for T = 250, 4,664 for T = 500, about
    O(T log T).

Disk (both schedules), per stored ordered pair at H x W: the flow as float32 (8 bytes per
pixel) plus two validity masks packed to bits (2 bits per pixel): about 2.7 MB at 640x512. The
direct flows are stored for the direct pairs, and chained flows separately (for the window
schedule's chained-only pairs densely; for direct pairs only the pixels chaining replaced).
So T = 60 at 640x512 takes about 9.9 GB with ``"all"`` (extrapolated) and, with chaining to
M = T - 1, 9.8 GB with ``"window"`` (measured): the saving is flow-supervisor time, not disk;
limit M to bound the disk. docs/preprocessing.md has the measured times.
"""

from __future__ import annotations

from dataclasses import dataclass

from tapkit.preprocess.config import PreprocessConfig, explicit_anchors, resolve_for_clip

Pair = tuple[int, int]


@dataclass(frozen=True)
class FlowSchedule:
    """The ordered pairs of a clip's flow preprocessing.

    Attributes:
        num_frames: T.
        max_interval: the largest |i - j| of the dense window (every pair up to it has flow
            with chaining on); only the anchor intervals lie beyond it.
        direct: ordered pairs that get direct flow from the supervisor, sorted. Closed under
            reversal (the cycle check needs both directions).
        chained_only: ordered pairs with |i - j| <= max_interval that get only chained flow
            (empty for ``schedule="all"``, or when chaining is off).
        anchors: the intervals beyond ``max_interval`` whose pairs are direct, never chained.
    """

    num_frames: int
    max_interval: int
    direct: tuple[Pair, ...]
    chained_only: tuple[Pair, ...]
    anchors: tuple[int, ...] = ()

    @property
    def longest_interval(self) -> int:
        """The largest |i - j| that gets any flow."""
        return max((self.max_interval, *self.anchors))

    @property
    def flow_calls(self) -> int:
        """Flow-supervisor evaluations (one per ordered direct pair)."""
        return len(self.direct)

    @property
    def stored_pairs(self) -> int:
        """Ordered pairs that end up with flow."""
        return len(self.direct) + len(self.chained_only)

    def unordered_direct(self) -> list[Pair]:
        """The direct pairs as (i, j) with i < j: each is computed in both directions at once."""
        return [(i, j) for i, j in self.direct if i < j]


def effective_max_interval(num_frames: int, config: PreprocessConfig) -> int:
    """``config.max_interval`` clamped to the clip, ``T - 1`` when unset."""
    longest = max(num_frames - 1, 0)
    if config.max_interval is None:
        return longest
    return min(int(config.max_interval), longest)


def flow_schedule(num_frames: int, config: PreprocessConfig) -> FlowSchedule:
    """The flow pairs of a clip of ``num_frames`` frames under ``config``.

    Args:
        num_frames: T.
        config: ``schedule``, ``window_intervals``, ``max_interval`` and ``chain`` are used
            (``schedule="auto"`` resolved for the clip first: :func:`resolve_for_clip`).

    Returns:
        The :class:`FlowSchedule`.

    Example:
        >>> s = flow_schedule(60, PreprocessConfig(schedule="window"))
        >>> s.flow_calls, s.stored_pairs
        (984, 3540)
        >>> flow_schedule(60, PreprocessConfig()).flow_calls   # auto: all pairs up to 60 frames
        3540
        >>> s = flow_schedule(250, PreprocessConfig(anchor_intervals=None))  # auto: the window
        >>> s.flow_calls, s.stored_pairs, s.max_interval
        (4784, 14944, 32)
        >>> s = flow_schedule(250, PreprocessConfig())  # ... and anchors at 48, 64, ..., 192
        >>> s.flow_calls, s.stored_pairs, s.anchors
        (6228, 16388, (48, 64, 96, 128, 192))
    """
    config = resolve_for_clip(config, num_frames)
    longest = effective_max_interval(num_frames, config)
    intervals = set(_direct_intervals(num_frames, config))
    direct = tuple(
        sorted(
            (i, j)
            for i in range(num_frames)
            for j in range(num_frames)
            if i != j and abs(i - j) in intervals
        )
    )
    chained_only: tuple[Pair, ...] = ()
    if config.chain:
        have = set(direct)
        chained_only = tuple(
            sorted(
                (i, j)
                for i in range(num_frames)
                for j in range(num_frames)
                if i != j and abs(i - j) <= longest and (i, j) not in have
            )
        )
    anchors = tuple(d for d in explicit_anchors(config) if d > longest)
    return FlowSchedule(num_frames, longest, direct, chained_only, anchors)


def flow_calls(num_frames: int, config: PreprocessConfig) -> int:
    """Number of flow-supervisor evaluations, without building the pair lists.

    >>> flow_calls(250, PreprocessConfig(schedule="window")), flow_calls(250, PreprocessConfig(schedule="all"))
    (4784, 62250)
    """
    config = resolve_for_clip(config, num_frames)
    return sum(2 * (num_frames - d) for d in _direct_intervals(num_frames, config))


def _direct_intervals(num_frames: int, config: PreprocessConfig) -> list[int]:
    """Sorted |i - j| with direct flow, for a config already resolved for the clip."""
    longest = effective_max_interval(num_frames, config)
    if config.schedule == "all":
        dense = set(range(1, longest + 1))
    else:
        dense = {int(d) for d in config.window_intervals if int(d) <= longest}
    return sorted(dense | set(explicit_anchors(config)))
