"""Pair statistics and per-pixel count maps (docs/reference.md §5.3, used by the
sampler, §4).

A pixel of a pair is *valid* when it is cycle-consistent (after chaining, where chaining ran)
or occluded-but-reliable; the two are disjoint, so this equals the reference's sum of both
mask channels.

- ``pair_stats[i, j]``: valid pixels of pair (i, j), int64 [T, T]; 0 on the diagonal and for
  pairs without flow. The training sampler draws j for a given i proportionally to it.
- ``count_map[i]``: per pixel of frame i, the number of frames j it has a valid
  correspondence in. The sampler favours pixels with few (weight 1/sqrt(count + 1)).
"""

from __future__ import annotations

import numpy as np


class PairCounts:
    """Accumulates pair statistics and count maps, one pair at a time.

    Args:
        num_frames: T.
        height: H.
        width: W.

    Example:
        >>> counts = PairCounts(3, 2, 2)
        >>> counts.add(0, 1, np.array([[True, False], [True, True]]))
        >>> int(counts.pair_stats[0, 1]), counts.count_maps[0].tolist()
        (3, [[1, 0], [1, 1]])
    """

    def __init__(self, num_frames: int, height: int, width: int) -> None:
        self.pair_stats = np.zeros((num_frames, num_frames), np.int64)
        # uint16 like the reference's count maps: T - 1 < 65536 for any clip tapkit can fit.
        self.count_maps = np.zeros((num_frames, height, width), np.uint16)

    def add(self, i: int, j: int, valid: np.ndarray) -> None:
        """Count the valid pixels (bool [H, W]) of pair (i, j)."""
        self.pair_stats[i, j] = int(np.count_nonzero(valid))
        self.count_maps[i] += valid
