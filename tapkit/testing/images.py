"""Small test images with a known motion, for contract suites."""

from __future__ import annotations

import numpy as np


def textured_pair(
    height: int = 64, width: int = 80, shift: tuple[float, float] = (3.0, 2.0), seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two RGB frames of a smooth random texture, the second translated by ``shift``.

    Returns:
        image_i uint8 [H, W, 3], image_j uint8 [H, W, 3], and the true flow float32 [H, W, 2]
        (constant ``shift`` = (dx, dy)).
    """
    import cv2

    rng = np.random.default_rng(seed)
    pad = 16
    big = rng.random((height + 2 * pad, width + 2 * pad, 3)).astype(np.float32)
    big = cv2.GaussianBlur(big, (0, 0), 2.0)
    big = (big - big.min()) / (big.max() - big.min() + 1e-9)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    image_i = cv2.remap(big, xs + pad, ys + pad, cv2.INTER_LINEAR)
    image_j = cv2.remap(big, xs + pad - shift[0], ys + pad - shift[1], cv2.INTER_LINEAR)
    flow = np.empty((height, width, 2), np.float32)
    flow[..., 0], flow[..., 1] = shift
    to_u8 = lambda a: np.clip(a * 255 + 0.5, 0, 255).astype(np.uint8)  # noqa: E731
    return to_u8(image_i), to_u8(image_j), flow


def translating_clip(
    num_frames: int = 6,
    height: int = 48,
    width: int = 64,
    shift: tuple[float, float] = (3.0, 0.0),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A short RGB video of a smooth random texture moving by ``shift`` per frame.

    Returns:
        frames uint8 [T, H, W, 3], and the motion of every surface point: the offset of frame
        t from frame 0, float32 [T, 2] (``t * shift``, (dx, dy)); new texture enters from
        the side the motion comes from.
    """
    import cv2

    rng = np.random.default_rng(seed)
    pad = 16 + int(np.ceil(max(abs(shift[0]), abs(shift[1])) * (num_frames - 1)))
    big = rng.random((height + 2 * pad, width + 2 * pad, 3)).astype(np.float32)
    big = cv2.GaussianBlur(big, (0, 0), 2.0)
    big = (big - big.min()) / (big.max() - big.min() + 1e-9)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    offsets = np.arange(num_frames, dtype=np.float32)[:, None] * np.asarray(shift, np.float32)
    frames = np.stack([
        cv2.remap(big, xs + pad - dx, ys + pad - dy, cv2.INTER_LINEAR) for dx, dy in offsets
    ])
    return np.clip(frames * 255 + 0.5, 0, 255).astype(np.uint8), offsets
