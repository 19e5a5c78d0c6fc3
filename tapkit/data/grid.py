"""Regular grids of pixel positions: the one builder behind pixel maps and grid queries.

Positions are ``(x, y)`` in pixels with pixel centres at integers (the contract of
:mod:`tapkit.types`), laid out row-major: ``grid[r, c] = (xs[c], ys[r])``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import DTypeLike

__all__ = ["pixel_grid", "point_grid"]


def point_grid(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Every combination of the column positions ``xs`` [Wg] and row positions ``ys`` [Hg].

    Returns:
        [Hg, Wg, 2] (x, y), in the dtype numpy gives ``xs`` and ``ys`` together;
        ``.reshape(-1, 2)`` lists the points row by row.
    """
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=-1)


def pixel_grid(height: int, width: int, step: int = 1, dtype: DTypeLike = np.float32) -> np.ndarray:
    """The pixel centres ``0, step, 2 step, ...`` of a ``height`` x ``width`` frame.

    >>> pixel_grid(2, 3)[1, 2].tolist()
    [2.0, 1.0]
    >>> pixel_grid(5, 9, step=4).reshape(-1, 2)[:4].tolist()
    [[0.0, 0.0], [4.0, 0.0], [8.0, 0.0], [0.0, 4.0]]

    Returns:
        ``dtype`` [ceil(H / step), ceil(W / step), 2] (x, y).
    """
    return point_grid(
        np.arange(0, width, step, dtype=dtype), np.arange(0, height, step, dtype=dtype)
    )
