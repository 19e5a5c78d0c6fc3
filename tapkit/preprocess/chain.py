"""Chaining of cycle-consistent adjacent flows into long-range flows (docs/reference.md §5.4).

One *sweep* starts at frame i and walks j = i + s, i + 2s, ... (s = +1 forward, -1 backward)
up to ``max_interval`` frames away, keeping an accumulated flow F (frame i -> frame j) and a
validity mask V:

1. start: F = f_{i,i+s}, V = its cycle mask;
2. at each j: where the direct flow i -> j exists and is valid (cycle-consistent or
   occluded-but-reliable), F takes its value (direct flow is more reliable than a chain);
3. V keeps only pixels whose colour matches at both ends (``|rgb_i(p) - rgb_j(p + F(p))|``
   < ``chain_rgb_threshold`` = 0.3, RGB in [0, 1]), whose target is inside frame j, and (when
   ``appearance_check`` is on, standing in for the reference's DINO > 0.5) whose local
   appearance matches;
4. then V is set True where the direct flow is cycle-consistent and False where it is
   occluded-but-reliable: the result for pair (i, j);
5. compose with the next adjacent flow: F(p) += f_{j,j+s}(p + F(p)) (bilinear), and V keeps
   only pixels where the bilinear sample of the adjacent cycle mask is exactly 1 (all four
   neighbours consistent).

Unlike the reference (docs/reference.md §7.23), nothing is overwritten: direct flows stay as the
supervisor gave them, and the chained result is stored separately (:mod:`tapkit.preprocess.cache`).
The reference saves F everywhere, garbage included; tapkit keeps the direct flow where the chain
is not valid, and uses F only where V says it is (``replaced``). For pairs with no direct flow
(``schedule="window"``), F is the only estimate and is kept everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from tapkit.data.grid import pixel_grid
from tapkit.preprocess.config import PreprocessConfig
from tapkit.preprocess.cycle import appearance_consistent
from tapkit.preprocess.warp import inside, sample

# The bilinear sample of a 0/1 mask is 1 only if every neighbour with non-zero weight is 1.
# cv2.remap weights are multiples of 1/1024, so this tolerance separates "all ones" exactly.
_ALL_ONES = 1.0 - 1e-4


@dataclass
class DirectFlow:
    """A direct (supervisor) flow and its filtering, as stored by the cache.

    Attributes:
        flow: float32 [H, W, 2].
        cycle_valid: bool [H, W].
        occluded_reliable: bool [H, W].
    """

    flow: np.ndarray
    cycle_valid: np.ndarray
    occluded_reliable: np.ndarray


@dataclass
class ChainedFlow:
    """The result of chaining for one ordered pair.

    Attributes:
        valid: bool [H, W], the chain mask V: the pair's cycle validity after chaining.
        replaced: bool [H, W], pixels whose flow comes from the chain rather than the direct
            flow (all pixels when the pair has no direct flow).
        values: float32 [R, 2], the chained flow at the ``replaced`` pixels (row-major order).
    """

    valid: np.ndarray
    replaced: np.ndarray
    values: np.ndarray

    def flow(self, direct: np.ndarray | None) -> np.ndarray:
        """The pair's flow: ``direct`` with the replaced pixels overwritten (a copy).

        Args:
            direct: float32 [H, W, 2] direct flow, or None for a chained-only pair.
        """
        height, width = self.valid.shape
        out = np.zeros((height, width, 2), np.float32) if direct is None else np.array(direct)
        out[self.replaced] = self.values
        return out


def chain_sweep(
    start: int,
    step: int,
    stop: int,
    frames: np.ndarray,
    direct: Callable[[int, int], DirectFlow | None],
    config: PreprocessConfig,
) -> Iterator[tuple[int, ChainedFlow]]:
    """Chain flows from frame ``start`` to ``start + step``, ``start + 2 step``, ...

    Args:
        start: i, the source frame.
        step: +1 (later frames) or -1 (earlier frames).
        stop: the last frame j to reach (inclusive), e.g. ``min(T - 1, i + max_interval)``.
        frames: uint8 [T, H, W, 3] RGB.
        direct: ``direct(a, b)`` returns the stored direct flow a -> b, or None if the pair has
            none. Every adjacent pair (a, a + step) on the way must exist.
        config: ``chain_rgb_threshold`` and the appearance options.

    Yields:
        ``(j, ChainedFlow)`` for each j in order.

    Raises:
        ValueError: an adjacent flow is missing.
    """
    height, width = frames.shape[1:3]
    grid = pixel_grid(height, width)
    rgb_i = frames[start].astype(np.float32) / 255.0
    first = direct(start, start + step)
    if first is None:
        raise ValueError(f"chaining needs the direct flow {start} -> {start + step}")
    accumulated = np.array(first.flow, dtype=np.float32)
    valid = first.cycle_valid.copy()
    # Compare squared distances: the same test without a square root per pixel.
    threshold_sq = float(config.chain_rgb_threshold) ** 2
    j = start + step
    while True:
        pair = direct(start, j)
        if pair is not None:
            direct_valid = pair.cycle_valid | pair.occluded_reliable
            np.copyto(accumulated, pair.flow, where=direct_valid[..., None])
        target = grid + accumulated
        difference = rgb_i - sample(frames[j].astype(np.float32) / 255.0, target)
        valid &= np.einsum("hwc,hwc->hw", difference, difference) < threshold_sq
        valid &= inside(target, height, width)
        if config.appearance_check:
            valid &= appearance_consistent(frames[start], frames[j], accumulated, config)
        if pair is not None:
            valid |= pair.cycle_valid
            valid &= ~pair.occluded_reliable
            replaced = valid & ~direct_valid
        else:
            replaced = np.ones((height, width), bool)
        yield j, ChainedFlow(valid.copy(), replaced, accumulated[replaced])
        if j == stop:
            return
        adjacent = direct(j, j + step)
        if adjacent is None:
            raise ValueError(f"chaining needs the direct flow {j} -> {j + step}")
        accumulated += sample(adjacent.flow, target)
        valid &= sample(adjacent.cycle_valid.astype(np.float32), target) > _ALL_ONES
        j += step
