"""The ``preprocess`` config node: which pairs get flow and matches, and how they are filtered.

The defaults reproduce the reference's filtering rules (docs/reference.md §5: 3 px cycle
check, occluded-but-reliable for intervals under 3, chaining with the RGB check < 0.3) on the
reference's all-pairs schedule for short clips. ``schedule="auto"`` (the default) keeps all
pairs up to ``all_pairs_max_frames`` frames and uses the bounded window beyond, so a long
clip's preprocessing is linear in its length (docs/preprocessing.md gives the costs).

``auto`` and ``match_budget_per_frame`` are resolved into explicit values for the clip by
:func:`resolve_for_clip` before anything is hashed: a resolved ``auto`` config has the cache
key of the explicit config it stands for, and an explicit schedule hashes exactly as before.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

#: Fields that only affect the matching stage. They are hashed into the matches' own cache key,
#: so changing them (or the matcher) recomputes matches but never the flows.
MATCH_FIELDS: tuple[str, ...] = (
    "matcher_pairs",
    "min_match_interval",
    "match_budget",
    "match_budget_per_frame",
    "match_max_interval",
    "match_flow_check",
    "match_flow_check_px",
)

#: Fields that change nothing on disk (how the work is batched or reported), and the rules
#: :func:`resolve_for_clip` turns into explicit values (which are what is hashed).
NON_KEY_FIELDS: tuple[str, ...] = (
    "batch_pairs", "chain_threads", "all_pairs_max_frames", "match_budget_per_frame",
)

#: Fields hashed only when set (not None): a config that leaves them unset keeps the key it
#: had before they existed.
KEY_WHEN_SET: tuple[str, ...] = ("match_max_interval", "anchor_intervals")

#: The values of ``schedule``.
SCHEDULES = ("auto", "all", "window")


@dataclass
class PreprocessConfig:
    """Options of the cached preprocessing stage (:func:`tapkit.preprocess.preprocess`)."""

    # Flow pairs ---------------------------------------------------------------------------
    schedule: str = "auto"  # "all": every ordered pair i != j (reference); "window": see
    #                         below; "auto": "all" up to all_pairs_max_frames frames, else
    #                         "window" bounded at max(window_intervals) (linear in T)
    all_pairs_max_frames: int = 60  # schedule=auto: longest clip that gets every pair
    #                                 (3,540 flow calls at 60; 100 frames would take 9,900)
    window_intervals: list[int] = field(
        default_factory=lambda: [1, 2, 3, 4, 6, 8, 12, 16, 24, 32]
    )  # schedule="window": |i - j| that get direct flow (both directions); must include 1
    max_interval: int | None = None  # largest |i - j| with dense flow (null = T - 1, every
    #                                  pair); beyond it only the anchor intervals get flow
    anchor_intervals: Any = "auto"  # |i - j| beyond max_interval with direct flow only
    #     (never chained) and matches, so frames far apart stay tied (a region that leaves
    #     the view for longer than the window and comes back). "auto" (a str, or a list of
    #     ints, or null): with schedule=auto past all_pairs_max_frames, 1.5x and 2x the
    #     window, doubling (48, 64, 96, 128, 192, ...) below T; null: none (the old schedule)
    batch_pairs: int = 8  # ordered pairs per flow-supervisor call: batch_pairs // 2 frame pairs,
    #                       each in both directions (at least one pair)
    chain_threads: int | None = None  # chaining sweeps run at once (numpy and OpenCV release
    #                                   the GIL; null: the CPUs this process may use, at most 8)

    # Filtering (docs/reference.md §5.3) -------------------------------------------------
    cycle_threshold: float = 3.0  # px: forward-backward discrepancy below this is consistent
    occlusion_factor: float = 1.5  # occluded-but-reliable needs a first-cycle error above
    #                                 cycle_threshold * this (reference 4.5 px)
    occlusion_max_interval: int = 2  # occluded-but-reliable only for |i - j| <= this (ref. < 3)
    appearance_check: bool = False  # also require similar local appearance at both ends
    #                                 (stands in for the reference's DINO > 0.5; off by default)
    appearance_min_interval: int = 3  # the appearance check applies for |i - j| >= this (ref. 3)
    appearance_patch: int = 7  # side of the square patch compared, px (odd)
    appearance_threshold: float = 0.5  # min zero-mean normalised cross-correlation of patches
    appearance_flat_std: float = 0.02  # patches with a grey-level std under this (in [0, 1])
    #                                    are compared by mean colour instead of correlation
    appearance_flat_rgb: float = 0.1  # ... and pass when the mean RGB distance is under this

    # Chaining (docs/reference.md §5.4) --------------------------------------------------
    chain: bool = True  # chain cycle-consistent adjacent flows (reference: always on)
    chain_rgb_threshold: float = 0.3  # chained pixels need RGB L2 distance (in [0,1]) below this

    # Long-range matches ----------------------------------------------------------------------
    matcher_pairs: str = "all"  # "all": every ordered pair with |i-j| >= min_match_interval;
    #                             "budget": at most match_budget pairs spread over intervals
    min_match_interval: int = 2  # closest frames that get matched (adjacent ones have flow)
    match_budget: int = 400  # matcher_pairs="budget": number of ordered pairs matched
    match_budget_per_frame: float | None = None  # set: the budget is round(this x T) instead
    #                                              (linear in the clip; preset fast: 7.5)
    match_max_interval: int | None = None  # largest |i - j| matched (null: T - 1). A pair
    #           needs flow to be drawn in training, so schedule=auto sets it to the window's
    #           max_interval on long clips: matches further apart would never be used
    match_flow_check: bool = True  # drop matches that disagree with cycle-valid flow
    match_flow_check_px: float = 8.0  # ... by more than this many pixels

    def __post_init__(self) -> None:
        # Validation lives with the dataclass so that a bad YAML value fails at composition.
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"preprocess.schedule must be one of {', '.join(SCHEDULES)}, got "
                f"{self.schedule!r}"
            )
        if self.matcher_pairs not in ("all", "budget"):
            raise ValueError(
                f"preprocess.matcher_pairs must be 'all' or 'budget', got {self.matcher_pairs!r}"
            )
        if self.schedule in ("window", "auto") and 1 not in self.window_intervals:
            raise ValueError(
                "preprocess.window_intervals must include 1: the cycle-consistent adjacent flows "
                "are what chaining composes"
            )
        anchors = self.anchor_intervals
        if isinstance(anchors, str):
            if anchors != "auto":
                raise ValueError(
                    f"preprocess.anchor_intervals must be 'auto', a list of intervals or null, "
                    f"got {anchors!r}"
                )
        elif anchors is not None and any(int(d) < 2 for d in anchors):
            raise ValueError("preprocess.anchor_intervals must be intervals of 2 or more")
        if any(int(d) < 1 for d in self.window_intervals):
            raise ValueError("preprocess.window_intervals must be positive")
        if self.max_interval is not None and self.max_interval < 1:
            raise ValueError(f"preprocess.max_interval must be >= 1, got {self.max_interval}")
        if self.batch_pairs < 1:
            raise ValueError(f"preprocess.batch_pairs must be >= 1, got {self.batch_pairs}")
        if self.chain_threads is not None and self.chain_threads < 1:
            raise ValueError(
                f"preprocess.chain_threads must be >= 1 (or null), got {self.chain_threads}"
            )
        if self.appearance_patch < 1 or self.appearance_patch % 2 == 0:
            raise ValueError("preprocess.appearance_patch must be a positive odd number")
        if self.all_pairs_max_frames < 1:
            raise ValueError(
                f"preprocess.all_pairs_max_frames must be >= 1, got {self.all_pairs_max_frames}"
            )
        if self.match_budget_per_frame is not None and not self.match_budget_per_frame > 0:
            raise ValueError("preprocess.match_budget_per_frame must be > 0 (or null)")
        if self.match_max_interval is not None and self.match_max_interval < 1:
            raise ValueError("preprocess.match_max_interval must be >= 1 (or null)")


def auto_anchor_intervals(window: int, num_frames: int) -> list[int]:
    """The ``anchor_intervals="auto"`` rule: 1.5 x and 2 x the window's longest interval,
    doubling, below the clip's length.

    >>> auto_anchor_intervals(32, 200)
    [48, 64, 96, 128, 192]
    >>> auto_anchor_intervals(32, 40)
    []
    """
    found: set[int] = set()
    base = int(window)
    while base < num_frames - 1:
        found |= {d for d in (int(round(base * 1.5)), base * 2) if window < d <= num_frames - 1}
        base *= 2
    return sorted(found)


def resolve_anchor_intervals(
    anchors: str | list[int] | None, max_interval: int | None, num_frames: int, long_clip: bool
) -> list[int] | None:
    """Explicit anchor intervals for a clip: only those beyond the dense window and within the
    clip, sorted; None when there are none.

    ``"auto"`` applies only where ``schedule=auto`` chose the window (``long_clip``); elsewhere
    it is left as it is and means none (:func:`explicit_anchors`): an explicit schedule keeps
    the pairs it names (MFT's own window, the reference's all pairs) and its cache key.
    """
    if anchors is None:
        return None
    if isinstance(anchors, str):
        if not (long_clip and max_interval is not None):
            return anchors
        anchors = auto_anchor_intervals(int(max_interval), num_frames)
    dense = num_frames - 1 if max_interval is None else min(int(max_interval), num_frames - 1)
    kept = sorted({int(d) for d in anchors if dense < int(d) <= num_frames - 1})
    return kept or None


def explicit_anchors(config: PreprocessConfig) -> list[int]:
    """The anchor intervals of a config resolved for its clip (``"auto"`` left by
    :func:`resolve_for_clip` on a short clip or an explicit schedule means none)."""
    anchors = config.anchor_intervals
    return [] if anchors is None or isinstance(anchors, str) else [int(d) for d in anchors]


def resolve_for_clip(config: PreprocessConfig, num_frames: int) -> PreprocessConfig:
    """``config`` with its length rules made explicit for a clip of ``num_frames`` frames.

    - ``schedule="auto"``: ``"all"`` when ``num_frames <= all_pairs_max_frames`` (the
      reference's schedule; the config is otherwise unchanged); else ``"window"`` with
      ``max_interval`` = ``max(window_intervals)`` unless set, and ``match_max_interval`` =
      that ``max_interval`` unless set. Flow calls, stored pairs and matches are then
      O(T x window), not O(T^2).
    - ``match_budget_per_frame`` set: ``match_budget = max(1, round(match_budget_per_frame
      x T))``, and the rule itself is cleared.
    - ``anchor_intervals``: the explicit intervals beyond the dense window and within the
      clip (:func:`resolve_anchor_intervals`), or None; ``"auto"`` stays where it means none.

    An explicit config without these rules comes back unchanged, so its cache key is what it
    was. Resolving twice gives the same config.

    Example:
        >>> c = resolve_for_clip(PreprocessConfig(), 200)
        >>> c.schedule, c.max_interval, c.match_max_interval
        ('window', 32, 32)
        >>> resolve_for_clip(PreprocessConfig(), 40).schedule
        'all'
        >>> resolve_for_clip(PreprocessConfig(match_budget_per_frame=7.5), 40).match_budget
        300
        >>> c.anchor_intervals, explicit_anchors(resolve_for_clip(PreprocessConfig(), 40))
        ([48, 64, 96, 128, 192], [])
    """
    changes: dict = {}
    long_clip = config.schedule == "auto" and num_frames > config.all_pairs_max_frames
    if config.schedule == "auto":
        if not long_clip:
            changes["schedule"] = "all"
        else:
            longest = (int(config.max_interval) if config.max_interval is not None
                       else max(int(d) for d in config.window_intervals))
            changes.update(schedule="window", max_interval=longest)
            if config.match_max_interval is None:
                changes["match_max_interval"] = longest
    if config.anchor_intervals is not None:
        anchors = resolve_anchor_intervals(
            config.anchor_intervals, changes.get("max_interval", config.max_interval),
            num_frames, long_clip,
        )
        if anchors != config.anchor_intervals:
            changes["anchor_intervals"] = anchors
    if config.match_budget_per_frame is not None:
        changes["match_budget"] = max(1, int(round(config.match_budget_per_frame * num_frames)))
        changes["match_budget_per_frame"] = None
    return replace(config, **changes) if changes else config
