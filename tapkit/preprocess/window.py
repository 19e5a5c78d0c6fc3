"""A window of frames of a clip's supervision, seen as the supervision of a shorter clip.

The windowed test-time optimisation (``tracker.window``, :mod:`tapkit.trackers.windows`) fits
one model per window of W frames. Each fit reads the supervision of its window through
:class:`SupervisionWindow`: frame ``i`` of the window is frame ``start + i`` of the clip, and
only the flow and match pairs with both frames inside the window exist. Nothing is copied or
recomputed: the flows are read from the clip's cache on demand, so the same preprocessing
serves the whole clip and every window, and a window's memory is that of a W-frame clip.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tapkit.preprocess.supervision import MissingPairError, PairFlow
from tapkit.types import Matches

Pair = tuple[int, int]


class SupervisionWindow:
    """Frames ``[start, stop)`` of ``base`` (a :class:`~tapkit.preprocess.supervision.Supervision`),
    re-indexed from 0.

    Args:
        base: the whole clip's supervision.
        start: the window's first frame in the clip.
        stop: one past its last frame (``start < stop <= base.num_frames``).

    Attributes:
        num_frames: ``stop - start``.
        height, width: the clip's.
        masks: bool [stop - start, H, W], the window's tool masks (None without masks).
        manifest: the clip's manifest with this window's ``num_frames`` and ``window``.

    The count maps (how many frames each pixel has a valid correspondence in) are the clip's:
    with a bounded pair window (``preprocess.schedule``) they differ from a W-frame clip's
    only within ``max_interval`` frames of the window's ends, and they only weight sampling.
    """

    def __init__(self, base: Any, start: int, stop: int) -> None:
        total = int(base.num_frames)
        if not 0 <= int(start) < int(stop) <= total:
            raise ValueError(f"window [{start}, {stop}) is not inside the clip's {total} frames")
        self.base = base
        self.start, self.stop = int(start), int(stop)
        self.num_frames = self.stop - self.start
        self.height, self.width = int(base.height), int(base.width)
        masks = getattr(base, "masks", None)
        self.masks = None if masks is None else masks[self.start:self.stop]
        self.components = getattr(base, "components", {})
        self.manifest = {**(getattr(base, "manifest", None) or {}),
                         "num_frames": self.num_frames, "window": [self.start, self.stop]}
        self.timings: dict[str, float] = {}  # the clip's preprocessing is recorded once
        self.computed: dict[str, int] = {}
        self._flow_pairs = [(i - self.start, j - self.start) for i, j in base.flow_pairs()
                            if self._inside(i) and self._inside(j)]
        self._flow_set = set(self._flow_pairs)
        pairs = base.match_pairs() if hasattr(base, "match_pairs") else []
        self._match_pairs = [(i - self.start, j - self.start) for i, j in pairs
                             if self._inside(i) and self._inside(j)]

    def _inside(self, frame: int) -> bool:
        return self.start <= int(frame) < self.stop

    # Flow ------------------------------------------------------------------------------------

    def flow_pairs(self) -> list[Pair]:
        """Ordered pairs (i, j) of window frames with flow, sorted."""
        return list(self._flow_pairs)

    def has_flow(self, i: int, j: int) -> bool:
        return (int(i), int(j)) in self._flow_set

    def flow(self, i: int, j: int) -> PairFlow:
        """The flow between window frames i and j (clip frames start + i, start + j).

        Raises:
            MissingPairError: the pair has no flow, or leaves the window.
        """
        self._require(i, j)
        return self.base.flow(self.start + int(i), self.start + int(j))

    def _require(self, i: int, j: int) -> None:
        """Raise the MissingPairError that names window pair (i, j) when it has no flow."""
        if not self.has_flow(i, j):
            raise MissingPairError(
                f"no flow for window frame pair ({i}, {j}) (clip frames {self.start + int(i)}, "
                f"{self.start + int(j)}; window [{self.start}, {self.stop}))",
                hint="check has_flow(i, j) or flow_pairs() first")

    def flow_at(
        self, i: int, j: int, pixels: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``flow(i, j)`` at flat pixels only (:meth:`Supervision.flow_at`)."""
        self._require(i, j)
        return self.base.flow_at(self.start + int(i), self.start + int(j), pixels)

    def valid_mask(self, i: int, j: int) -> np.ndarray:
        if not self.has_flow(i, j):
            return np.zeros((self.height, self.width), bool)
        return self.base.valid_mask(self.start + int(i), self.start + int(j))

    # Statistics ------------------------------------------------------------------------------

    def pair_stats(self) -> np.ndarray:
        """int64 [W, W]: the clip's pair statistics of the window's frames."""
        stats = np.asarray(self.base.pair_stats())
        return stats[self.start:self.stop, self.start:self.stop].copy()

    def count_map(self, i: int) -> np.ndarray:
        return self.base.count_map(self.start + int(i))

    # Matches ---------------------------------------------------------------------------------

    def match_pairs(self) -> list[Pair]:
        return list(self._match_pairs)

    def matches(self, i: int, j: int) -> Matches:
        if not (self._inside(self.start + int(i)) and self._inside(self.start + int(j))):
            return Matches.empty()
        return self.base.matches(self.start + int(i), self.start + int(j))
