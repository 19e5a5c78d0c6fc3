"""2-D similarity transforms of one instrument between two frames: from flow, from the outline.

A transform is a float64 [3, 3] homogeneous matrix acting on (x, y) pixel columns:
``[x', y', 1] = S @ [x, y, 1]``, with ``S[:2, :2] = s R(theta)``. Two estimators:

- :func:`fit_flow_similarity`: flow vectors sampled inside the (eroded) mask, RANSAC. Precise
  where the instrument is textured and sharp; wrong under motion blur, where the flow of a
  smeared instrument is a mix of the tool and the tissue behind it.
- :func:`refine_on_outline`: Gauss-Newton on the truncated chamfer distance of the first
  mask's outline to the second's. A silhouette stays sharp in the masks when the texture is
  smeared, so this holds where flow fails; it cannot see motion along a featureless edge,
  which is why it starts from the best of several guesses.
"""

from __future__ import annotations

import cv2
import numpy as np

IDENTITY = np.eye(3)


def apply(transform: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Map points: transform [3, 3], xy [N, 2] (x, y) -> [N, 2]."""
    return xy @ transform[:2, :2].T + transform[:2, 2]


def translation(dxy: np.ndarray) -> np.ndarray:
    """The [3, 3] translation by (dx, dy)."""
    out = np.eye(3)
    out[:2, 2] = dxy
    return out


def outline_points(mask: np.ndarray, border_px: int, limit: int) -> np.ndarray:
    """Outline pixels of a bool [H, W] mask as float64 [M, 2] (x, y), M <= limit.

    Outline within ``border_px`` of the frame border is left out: there the frame cuts the
    instrument, and that edge does not move with it.
    """
    m = mask.astype(np.uint8)
    edge = m & ~cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    height, width = mask.shape
    b = border_px
    edge[:b], edge[height - b :], edge[:, :b], edge[:, width - b :] = 0, 0, 0, 0
    ys, xs = np.nonzero(edge)
    xy = np.stack([xs, ys], axis=1).astype(np.float64)
    if len(xy) > limit:
        xy = xy[np.linspace(0, len(xy) - 1, limit).astype(np.int64)]
    return xy


def distance_field(mask: np.ndarray, truncate: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the mask's outline, truncated, and its gradient.

    Returns:
        float32 [H, W] distance in px (<= truncate) and float32 [H, W, 2] its (d/dx, d/dy).
    """
    return truncated(outline_distance(mask), truncate)


def outline_distance(mask: np.ndarray) -> np.ndarray:
    """float32 [H, W]: distance (px) of every pixel to the outline of a bool [H, W] mask."""
    m = mask.astype(np.uint8)
    edge = m & ~cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return cv2.distanceTransform((1 - edge).astype(np.uint8), cv2.DIST_L2, 3)


def truncated(distance: np.ndarray, truncate: float) -> tuple[np.ndarray, np.ndarray]:
    """An :func:`outline_distance` truncated at ``truncate`` px, and its (d/dx, d/dy) [H, W, 2]."""
    dist = np.minimum(distance, truncate).astype(np.float32)
    gy, gx = np.gradient(dist)
    return dist, np.stack([gx, gy], axis=-1).astype(np.float32)


def bilinear(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear lookup of [H, W] or [H, W, C] at [N, 2] (x, y), border-clamped."""
    height, width = field.shape[:2]
    x = np.clip(xy[:, 0], 0, width - 1.001)
    y = np.clip(xy[:, 1], 0, height - 1.001)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    wx, wy = x - x0, y - y0
    if field.ndim == 3:
        wx, wy = wx[:, None], wy[:, None]
    top = field[y0, x0] * (1 - wx) + field[y0, x0 + 1] * wx
    bottom = field[y0 + 1, x0] * (1 - wx) + field[y0 + 1, x0 + 1] * wx
    return top * (1 - wy) + bottom * wy


def _inside(xy: np.ndarray, size: tuple[int, int], margin: float) -> np.ndarray:
    width, height = size
    return (
        (xy[:, 0] >= margin) & (xy[:, 0] <= width - 1 - margin)
        & (xy[:, 1] >= margin) & (xy[:, 1] <= height - 1 - margin)
    )


def chamfer_cost(
    transform: np.ndarray,
    points_a: np.ndarray,
    field_b: np.ndarray,
    points_b: np.ndarray,
    field_a: np.ndarray,
    border_px: int,
    min_kept: float = 0.3,
) -> float:
    """Symmetric mean truncated outline distance (px) of mask a mapped by ``transform`` to b.

    Outline points that land near the frame border are not counted (the frame may cut the
    instrument there). Returns the truncation value (no evidence) when fewer than
    ``min_kept`` of all outline points are left, or for an implausible motion.
    """
    height, width = field_b.shape
    truncate = float(field_b.max()) if field_b.size else 0.0
    costs = []
    mapped = apply(transform, points_a)
    keep = _inside(mapped, (width, height), border_px)
    if keep.any():
        costs.append(bilinear(field_b, mapped[keep]))
    back = apply(np.linalg.inv(transform), points_b)
    keep = _inside(back, (width, height), border_px)
    if keep.any():
        costs.append(bilinear(field_a, back[keep]))
    total = len(points_a) + len(points_b)
    if not costs or sum(len(c) for c in costs) < min_kept * total or not plausible(transform):
        # Most of the outline mapped off the frame: a transform that explains nothing
        # (e.g. one that shrinks the tool into a corner) must not look like a perfect fit.
        return truncate
    return float(np.concatenate(costs).mean())


def plausible(transform: np.ndarray, max_log_scale: float = 0.2, max_angle: float = 0.6) -> bool:
    """Whether a frame-to-frame similarity is one an instrument can make (depth changes its
    scale by far less than 20 % per frame, and it turns by less than 0.6 rad)."""
    a = transform[:2, :2]
    scale = np.sqrt(abs(np.linalg.det(a)))
    angle = np.arctan2(a[1, 0], a[0, 0])
    return bool(np.isfinite(scale) and abs(np.log(max(scale, 1e-9))) <= max_log_scale
                and abs(angle) <= max_angle)


def refine_on_outline(
    start: np.ndarray,
    points_a: np.ndarray,
    field_b: np.ndarray,
    grad_b: np.ndarray,
    border_px: int,
    iterations: int,
) -> np.ndarray:
    """Gauss-Newton (Levenberg-damped) on the chamfer distance of a's outline mapped into b.

    The update is a small similarity about the mapped points' centroid (rotation, log scale,
    translation), so its four parameters are on comparable scales. Points whose distance is
    at the truncation are outliers (a part hidden in b, an articulating jaw) and get no weight.

    Args:
        start: [3, 3] the initial guess a -> b.
        points_a: [M, 2] outline of a (x, y).
        field_b, grad_b: :func:`distance_field` of b.

    Returns:
        [3, 3] the refined transform a -> b.
    """
    height, width = field_b.shape
    truncate = float(field_b.max())
    current = start.copy()
    for _ in range(iterations):
        q = apply(current, points_a)
        keep = _inside(q, (width, height), border_px)
        if keep.sum() < 8:
            break
        q = q[keep]
        r = bilinear(field_b, q)
        inlier = r < truncate - 0.5
        if inlier.sum() < 8:
            break
        q, r = q[inlier], r[inlier]
        g = bilinear(grad_b, q)
        c = q.mean(axis=0)
        d = q - c
        scale = max(float(np.sqrt((d**2).sum(axis=1).mean())), 1.0)
        # dq/d(theta, log s, tx, ty), rotation and scale normalised by the spread.
        j_theta = np.stack([-d[:, 1], d[:, 0]], axis=1) / scale
        j_scale = d / scale
        jac = np.stack(
            [(g * j_theta).sum(1), (g * j_scale).sum(1), g[:, 0], g[:, 1]], axis=1
        )
        h = jac.T @ jac
        step = -np.linalg.solve(h + 1e-3 * np.trace(h) / 4 * np.eye(4) + 1e-9 * np.eye(4), jac.T @ r)
        # Backtracking: a step must lower the one-sided cost and keep the motion plausible,
        # or the fit can shrink the tool onto a piece of the other outline.
        before = _one_sided(current, points_a, field_b, border_px, truncate)
        for _ in range(4):
            candidate = _small_similarity(step, scale, c) @ current
            if plausible(candidate @ np.linalg.inv(start)) and (
                _one_sided(candidate, points_a, field_b, border_px, truncate) < before
            ):
                break
            step = step / 2
        else:
            break
        current = candidate
        if np.abs(step[2:]).max() < 0.01 and abs(step[0] / scale) < 1e-4:
            break
    return current


def _small_similarity(step: np.ndarray, scale: float, centre: np.ndarray) -> np.ndarray:
    """[3, 3] of (theta * scale, log s * scale, tx, ty) about ``centre``."""
    theta, log_s = step[0] / scale, step[1] / scale
    cos, sin = np.cos(theta), np.sin(theta)
    rot = np.exp(log_s) * np.array([[cos, -sin], [sin, cos]])
    out = np.eye(3)
    out[:2, :2] = rot
    out[:2, 2] = centre - rot @ centre + step[2:]
    return out


def _one_sided(transform, points_a, field_b, border_px, truncate) -> float:
    """Mean truncated distance of a's outline mapped into b; points off the frame count as
    truncated, so that pushing points out of view is not a way to lower it."""
    height, width = field_b.shape
    q = apply(transform, points_a)
    keep = _inside(q, (width, height), border_px)
    d = np.full(len(q), truncate)
    d[keep] = bilinear(field_b, q[keep])
    return float(d.mean())


def tip(mask: np.ndarray) -> np.ndarray | None:
    """The instrument's tip in a bool [H, W] mask as float64 [2] (x, y), None if empty.

    An instrument enters through the frame border (its trocar is outside the view), so the
    tip is the mask pixel farthest from where the mask touches the border; a mask that does
    not touch the border has no such anchor, and then the farthest pixel from its centroid
    is used. The tip pins the motion along the shaft, which the shaft's edges cannot see.
    """
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    height, width = mask.shape
    on_border = (xs == 0) | (ys == 0) | (xs == width - 1) | (ys == height - 1)
    anchor = (
        np.array([xs[on_border].mean(), ys[on_border].mean()])
        if on_border.any() else np.array([xs.mean(), ys.mean()])
    )
    far = np.argmax((xs - anchor[0]) ** 2 + (ys - anchor[1]) ** 2)
    return np.array([xs[far], ys[far]], np.float64)


def fit_flow_similarity(
    mask: np.ndarray,
    forward: np.ndarray,
    backward: np.ndarray,
    erode_px: int,
    stride: int,
    ransac_px: float,
) -> tuple[np.ndarray | None, float]:
    """Similarity a -> b fitted to flow inside the eroded mask of a, under RANSAC.

    Args:
        mask: bool [H, W], the instance in frame a.
        forward: float32 [H, W, 2], flow a -> b; backward: b -> a (for the cycle check).

    Returns:
        ([3, 3] or None when too few samples, the share of forward-backward-consistent
        samples that are RANSAC inliers: the fit's certainty, 0 when none).
    """
    m = mask.astype(np.uint8)
    if erode_px > 0:
        eroded = cv2.erode(m, np.ones((2 * erode_px + 1,) * 2, np.uint8))
        if eroded.sum() >= 20:
            m = eroded
    ys, xs = np.nonzero(m[::stride, ::stride])
    if len(xs) < 10:
        return None, 0.0
    src = np.stack([xs, ys], axis=1).astype(np.float32) * stride
    f = forward[src[:, 1].astype(np.int64), src[:, 0].astype(np.int64)]
    dst = src + f
    b = bilinear(backward, dst.astype(np.float64)).astype(np.float32)
    consistent = np.linalg.norm(dst + b - src, axis=1) < max(1.0, 2 * ransac_px)
    if consistent.sum() < 10:
        return None, 0.0
    matrix, inliers = cv2.estimateAffinePartial2D(
        src[consistent], dst[consistent], method=cv2.RANSAC,
        ransacReprojThreshold=ransac_px, maxIters=500, confidence=0.99,
    )
    if matrix is None:
        return None, 0.0
    out = np.eye(3)
    out[:2] = matrix
    share = float(inliers.sum()) / len(src)
    return out, share
