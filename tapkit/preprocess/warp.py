"""Bilinear sampling of per-pixel fields at flowed positions (the one warp every stage uses).

``cv2.remap`` with float32 maps: the sampling position is quantised to 1/32 px (OpenCV's
``INTER_TAB_SIZE``), which is far below the 3 px tolerances of the filtering, and it is 10-20x
faster than a numpy gather at 640x512. Samples outside the frame blend with zeros, as
``grid_sample(..., padding_mode="zeros", align_corners=True)`` does in the reference.
"""

from __future__ import annotations

import cv2
import numpy as np


def sample(field: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field`` at ``positions``.

    Args:
        field: float32 [H, W] or [H, W, C] with C <= 4.
        positions: float32 [h, w, 2], (x, y) pixels of ``field``.

    Returns:
        float32 [h, w] or [h, w, C]; zero-padded outside the field.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    return cv2.remap(
        np.ascontiguousarray(field, dtype=np.float32),
        positions[..., 0],
        positions[..., 1],
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def inside(positions: np.ndarray, height: int, width: int) -> np.ndarray:
    """bool [h, w]: positions within the frame's pixel centres, [0, W-1] x [0, H-1]."""
    x, y = positions[..., 0], positions[..., 1]
    # Chained comparisons in place: this runs once per chaining step on every pixel.
    out = x >= 0
    out &= x <= width - 1
    out &= y >= 0
    out &= y <= height - 1
    return out


def sample_points(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field`` at sparse points (exact, numpy; border-clamped).

    Args:
        field: float [H, W, C].
        xy: float [M, 2], (x, y) pixels.

    Returns:
        float32 [M, C].
    """
    height, width = field.shape[:2]
    x = np.clip(np.asarray(xy[:, 0], np.float64), 0, width - 1)
    y = np.clip(np.asarray(xy[:, 1], np.float64), 0, height - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), width - 2) if width > 1 else np.zeros_like(x, int)
    y0 = (
        np.minimum(np.floor(y).astype(np.int64), height - 2)
        if height > 1
        else np.zeros_like(y, int)
    )
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    top = field[y0, x0] * (1 - ax) + field[y0, x1] * ax
    bottom = field[y1, x0] * (1 - ax) + field[y1, x1] * ax
    return (top * (1 - ay) + bottom * ay).astype(np.float32)
