"""The ``preprocess`` config node: which pairs get flow and matches, and how they are filtered.

The defaults reproduce the reference's filtering rules (docs/reference.md §5: 3 px cycle
check, occluded-but-reliable for intervals under 3, chaining with the RGB check < 0.3) on the
reference's all-pairs schedule. ``schedule="window"`` is the cheaper alternative
(docs/preprocessing.md gives the costs of both).
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Fields that only affect the matching stage. They are hashed into the matches' own cache key,
#: so changing them (or the matcher) recomputes matches but never the flows.
MATCH_FIELDS: tuple[str, ...] = (
    "matcher_pairs",
    "min_match_interval",
    "match_budget",
    "match_flow_check",
    "match_flow_check_px",
)

#: Fields that change nothing on disk (how the work is batched or reported).
NON_KEY_FIELDS: tuple[str, ...] = ("batch_pairs",)


@dataclass
class PreprocessConfig:
    """Options of the cached preprocessing stage (:func:`tapkit.preprocess.preprocess`)."""

    # Flow pairs ---------------------------------------------------------------------------
    schedule: str = "all"  # "all": every ordered pair i != j (reference); "window": see below
    window_intervals: list[int] = field(
        default_factory=lambda: [1, 2, 3, 4, 6, 8, 12, 16, 24, 32]
    )  # schedule="window": |i - j| that get direct flow (both directions); must include 1
    max_interval: int | None = None  # largest |i - j| with any flow (null = T - 1, every pair)
    batch_pairs: int = 8  # ordered pairs per flow-supervisor call: batch_pairs // 2 frame pairs,
    #                       each in both directions (at least one pair)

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
    match_flow_check: bool = True  # drop matches that disagree with cycle-valid flow
    match_flow_check_px: float = 8.0  # ... by more than this many pixels

    def __post_init__(self) -> None:
        # Validation lives with the dataclass so that a bad YAML value fails at composition.
        if self.schedule not in ("all", "window"):
            raise ValueError(
                f"preprocess.schedule must be 'all' or 'window', got {self.schedule!r}"
            )
        if self.matcher_pairs not in ("all", "budget"):
            raise ValueError(
                f"preprocess.matcher_pairs must be 'all' or 'budget', got {self.matcher_pairs!r}"
            )
        if self.schedule == "window" and 1 not in self.window_intervals:
            raise ValueError(
                "preprocess.window_intervals must include 1: the cycle-consistent adjacent flows "
                "are what chaining composes"
            )
        if any(int(d) < 1 for d in self.window_intervals):
            raise ValueError("preprocess.window_intervals must be positive")
        if self.max_interval is not None and self.max_interval < 1:
            raise ValueError(f"preprocess.max_interval must be >= 1, got {self.max_interval}")
        if self.batch_pairs < 1:
            raise ValueError(f"preprocess.batch_pairs must be >= 1, got {self.batch_pairs}")
        if self.appearance_patch < 1 or self.appearance_patch % 2 == 0:
            raise ValueError("preprocess.appearance_patch must be a positive odd number")
