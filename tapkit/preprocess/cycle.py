"""Forward-backward cycle consistency of a flow pair, and the optional appearance check.

Rules (docs/reference.md §5.3, ``filter_raft.py`` of the reference), for a pixel p of frame i with
target q = p + f_ij(p):

- **cycle-consistent** when ``|f_ij(p) + f_ji(q)| < cycle_threshold`` (3 px), f_ji sampled
  bilinearly at q. Unlike the reference, q must also lie inside frame j: outside it there is no
  backward flow to check against (the reference's zero padding then compares f_ij with 0 and
  passes small flows that leave the frame).
- **occluded but reliable**, only for ``|i - j| <= occlusion_max_interval`` (reference: < 3):
  the first cycle fails by more than ``cycle_threshold * occlusion_factor`` (4.5 px), yet a
  second cycle agrees: from the round-trip landing point p' = p + f_ij(p) + f_ji(q), the
  forward flow lands within ``cycle_threshold`` of q, i.e. ``|p' + f_ij(p') - q| < 3``; and q
  is inside frame j. These are pixels that become hidden in frame j (so the backward flow at q
  belongs to the occluder) while the forward flow itself is locally coherent.
- **appearance** (optional, ``appearance_check``, for ``|i - j| >= appearance_min_interval``):
  the reference ANDs a DINO-feature cosine > 0.5 into the cycle mask. tapkit has no DINO, so
  this check compares cheap local appearance instead: the zero-mean normalised
  cross-correlation (ZNCC) of grey-level patches (``appearance_patch`` px square) between
  frame i and frame j warped into frame i by the flow must exceed ``appearance_threshold``.
  On flat patches (grey-level std < ``appearance_flat_std``) the correlation means nothing:
  two flat patches are compared by their mean colour instead (RGB distance in [0, 1] below
  ``appearance_flat_rgb``), and a flat patch against a textured one fails. It is off by default. Measured on a 16-frame 256x256
  synthetic scene with DIS flow, all pairs and chaining (2026-12-13): it raised the share of
  valid pixels within 3 px of the true flow from 0.966 to 0.975 (4-8 frames apart) and from
  0.964 to 0.977 (9+ apart), but cut the valid share of truly visible pixels from 0.991 to 0.892
  and from 0.987 to 0.871: a poor trade when the loss is robust, a good one for a supervisor
  whose errors are cycle-consistent (one that returns small flow both ways on large motion).
"""

from __future__ import annotations

import cv2
import numpy as np

from tapkit.data.grid import pixel_grid
from tapkit.preprocess.config import PreprocessConfig
from tapkit.preprocess.warp import inside, sample


def cycle_check(
    flow_ij: np.ndarray,
    flow_ji: np.ndarray,
    interval: int,
    config: PreprocessConfig,
    frame_i: np.ndarray | None = None,
    frame_j: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cycle-consistent and occluded-but-reliable pixels of the flow i -> j.

    Args:
        flow_ij: float32 [H, W, 2], (dx, dy) from frame i to frame j.
        flow_ji: float32 [H, W, 2], from frame j to frame i.
        interval: |i - j|, which decides whether the occlusion rule and the appearance check
            apply.
        config: thresholds (``cycle_threshold``, ``occlusion_factor``,
            ``occlusion_max_interval``, ``appearance_*``).
        frame_i: uint8 [H, W, 3] RGB, needed only when the appearance check applies.
        frame_j: uint8 [H, W, 3] RGB, likewise.

    Returns:
        ``cycle_valid`` bool [H, W] and ``occluded_reliable`` bool [H, W] (disjoint).

    Example:
        >>> f = np.zeros((4, 5, 2), np.float32); f[..., 0] = 1.0
        >>> valid, occluded = cycle_check(f, -f, 1, PreprocessConfig())
        >>> bool(valid[:, :4].all()), bool(valid[:, 4].any()), bool(occluded.any())  # x = 4 leaves
        (True, False, False)
    """
    height, width = flow_ij.shape[:2]
    grid = pixel_grid(height, width)
    target = grid + flow_ij
    in_frame = inside(target, height, width)
    round_trip = flow_ij + sample(flow_ji, target)  # [H, W, 2]
    discrepancy = _length(round_trip)
    threshold = float(config.cycle_threshold)
    cycle_valid = (discrepancy < threshold) & in_frame

    if config.appearance_check and interval >= config.appearance_min_interval:
        if frame_i is None or frame_j is None:
            raise ValueError("the appearance check needs frame_i and frame_j")
        cycle_valid &= appearance_consistent(frame_i, frame_j, flow_ij, config)

    if interval <= config.occlusion_max_interval:
        landing = grid + round_trip
        second = _length(landing + sample(flow_ij, landing) - target)
        occluded_reliable = (
            (second < threshold)
            & (discrepancy > threshold * float(config.occlusion_factor))
            & in_frame
        )
    else:
        occluded_reliable = np.zeros((height, width), bool)
    return cycle_valid, occluded_reliable


def _length(vectors: np.ndarray) -> np.ndarray:
    """[..., 2] -> [...] Euclidean length (np.hypot: several times faster than linalg.norm)."""
    return np.hypot(vectors[..., 0], vectors[..., 1])


def _box(image: np.ndarray, size: int) -> np.ndarray:
    return cv2.boxFilter(image, -1, (size, size), normalize=True, borderType=cv2.BORDER_REFLECT)


def appearance_consistent(
    frame_i: np.ndarray, frame_j: np.ndarray, flow_ij: np.ndarray, config: PreprocessConfig
) -> np.ndarray:
    """Whether each pixel's neighbourhood looks the same at both ends of the flow.

    Args:
        frame_i: uint8 [H, W, 3], RGB.
        frame_j: uint8 [H, W, 3], RGB.
        flow_ij: float32 [H, W, 2] from frame i to frame j.
        config: ``appearance_patch``, ``appearance_threshold``, ``appearance_flat_std``,
            ``appearance_flat_rgb``.

    Returns:
        bool [H, W]: ZNCC of grey patches above the threshold, or (flat patches) mean colours
        close. False where the target leaves frame j.
    """
    height, width = flow_ij.shape[:2]
    target = pixel_grid(height, width) + flow_ij
    rgb_i = frame_i.astype(np.float32) / 255.0
    rgb_j = sample(frame_j.astype(np.float32) / 255.0, target)  # frame j seen from frame i
    gray_i = cv2.cvtColor(rgb_i, cv2.COLOR_RGB2GRAY)
    gray_j = cv2.cvtColor(rgb_j, cv2.COLOR_RGB2GRAY)
    size = int(config.appearance_patch)
    mean_i, mean_j = _box(gray_i, size), _box(gray_j, size)
    var_i = np.maximum(_box(gray_i * gray_i, size) - mean_i**2, 0.0)
    var_j = np.maximum(_box(gray_j * gray_j, size) - mean_j**2, 0.0)
    covariance = _box(gray_i * gray_j, size) - mean_i * mean_j
    zncc = covariance / np.sqrt(np.maximum(var_i * var_j, 1e-12))
    flat_var = float(config.appearance_flat_std) ** 2
    flat_i, flat_j = var_i < flat_var, var_j < flat_var
    colour_distance = np.linalg.norm(_box(rgb_i, size) - _box(rgb_j, size), axis=-1)
    similar = np.where(
        flat_i & flat_j,
        colour_distance < float(config.appearance_flat_rgb),
        (zncc > float(config.appearance_threshold)) & ~(flat_i | flat_j),
    )
    return similar & inside(target, height, width)
