"""Drift correction of an instrument's chained motion by its own texture in a key frame.

Chaining per-frame steps drifts, and on an instrument it drifts mostly along the shaft: the
outline cannot see a slide along a featureless edge, and the flow of a plain shaft is blind
to it too (the aperture problem) and smoothed towards the tissue around it. Measured on the
synthetic generator's 200-frame clip (seed 0, medium), the steps underestimate the motion along
the axis by about 6 %, 0.2 px a frame, and tool points ended 10-20 px off along the shaft while
within 1-2 px across it.

What does see the slide is the instrument's texture -- its rings, wrist, screw heads and
jaws. So every frame the chained transform from the instance's key frame is refined by
direct image alignment (Lucas-Kanade, Gauss-Newton on a 2-D similarity, coarse to fine) of
the key frame's textured mask pixels against the frame, and kept when the aligned patch
correlates well (zero-mean normalised cross-correlation) -- the correction of "the template
update problem" (Matthews, Ishikawa and Baker, PAMI 2004): align to the last key, which
moves only when the appearance has changed, not to the previous frame. A blurred frame
correlates badly and keeps its chained transform; the key frame is moved only to a sharp frame
whose alignment still holds but correlates less well (articulated jaws, a roll of the shaft).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tapkit.tools import similarity as sim

#: Gaussian sigmas (px) of the coarse-to-fine levels: coarse first, for a chain a few px off.
LEVELS = (3.0, 1.0)


@dataclass
class Frame:
    """One frame's grey levels per level, for sampling: ``grey[l]`` float32 [H, W] in [0, 1]
    blurred by ``LEVELS[l]``, ``grad[l]`` float32 [H, W, 2] its (d/dx, d/dy)."""

    grey: list[np.ndarray]
    grad: list[np.ndarray]
    texture: np.ndarray  # float32 [H, W]: the structure tensor's smaller eigenvalue (5 x 5)


def prepare(frame: np.ndarray) -> Frame:
    """The :class:`Frame` of a uint8 [H, W, 3] RGB frame."""
    grey = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
    levels, grads = [], []
    for sigma in LEVELS:
        g = cv2.GaussianBlur(grey, (0, 0), sigma)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        levels.append(g)
        grads.append(np.stack([gx, gy], axis=-1))
    return Frame(levels, grads, cv2.cornerMinEigenVal(grey, 5, 3))


@dataclass
class Template:
    """An instance's textured pixels in its key frame.

    Attributes:
        frame: the key frame's index.
        points: float64 [M, 2] (x, y) pixels of the key frame.
        values: float32 [L, M] their grey level at each of :data:`LEVELS`.
    """

    frame: int
    points: np.ndarray
    values: np.ndarray


def template(frame: Frame, index: int, mask: np.ndarray, erode_px: int, texture_min: float,
             max_points: int, min_points: int = 20) -> Template | None:
    """The textured pixels of ``mask`` (eroded: edge pixels mix in the tissue), at most
    ``max_points`` of them spread evenly; None when fewer than ``min_points``."""
    m = mask.astype(np.uint8)
    if erode_px > 0:
        m = cv2.erode(m, np.ones((2 * erode_px + 1,) * 2, np.uint8))
    ys, xs = np.nonzero((m > 0) & (frame.texture >= texture_min))
    if len(xs) < max(min_points, 20):
        return None
    if len(xs) > max_points:
        keep = np.linspace(0, len(xs) - 1, max_points).astype(np.int64)
        xs, ys = xs[keep], ys[keep]
    points = np.stack([xs, ys], axis=1).astype(np.float64)
    values = np.stack([g[ys, xs] for g in frame.grey]).astype(np.float32)
    return Template(index, points, values)


def zncc(a: np.ndarray, b: np.ndarray) -> float:
    """Zero-mean normalised cross-correlation of two [M] samples (0 for a flat one)."""
    a, b = a - a.mean(), b - b.mean()
    norm = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum()) / norm if norm > 1e-12 else 0.0


def align(
    start: np.ndarray,
    tpl: Template,
    frame: Frame,
    valid: np.ndarray,
    iterations: int,
    border_px: int,
    levels: tuple[int, ...] | None = None,
) -> tuple[np.ndarray, float, float, int]:
    """Refine the similarity key -> frame by Gauss-Newton on the grey levels.

    The residual is that of zero-mean, unit-variance samples (a global brightness change
    between the frames costs nothing), with Tukey-like weights (residuals beyond three
    median deviations get none: a jaw that turned, a specular highlight).

    Args:
        start: [3, 3] the chained transform key -> frame.
        tpl: the key frame's :class:`Template`.
        frame: the frame's :class:`Frame`.
        valid: bool [H, W], where a template pixel may land (the instance's mask in the
            frame: a pixel mapped off it is hidden by another instrument or out of view).
        iterations: Gauss-Newton iterations per level.
        border_px: points mapped this close to the frame border are not used.
        levels: which of :data:`LEVELS` to run, coarse to fine (None: all); the ZNCCs are
            those of the last one.

    Returns:
        ([3, 3] the refined transform, ZNCC before, ZNCC after at the last level run, the
        number of template points used at the end).
    """
    height, width = valid.shape
    current = start.copy()

    def usable(transform: np.ndarray) -> np.ndarray:
        q = sim.apply(transform, tpl.points)
        keep = sim._inside(q, (width, height), border_px)
        px = np.rint(q[keep]).astype(np.int64)
        keep[np.flatnonzero(keep)] = valid[px[:, 1], px[:, 0]]
        return keep

    def score(transform: np.ndarray, level: int) -> tuple[float, int]:
        keep = usable(transform)
        if keep.sum() < 20:
            return 0.0, int(keep.sum())
        q = sim.apply(transform, tpl.points[keep])
        return zncc(sim.bilinear(frame.grey[level], q), tpl.values[level][keep]), int(keep.sum())

    levels = tuple(range(len(LEVELS))) if levels is None else tuple(levels)
    finest = levels[-1]
    before, _ = score(current, finest)
    for level in levels:
        for _ in range(iterations):
            keep = usable(current)
            if keep.sum() < 20:
                break
            p = tpl.points[keep]
            q = sim.apply(current, p)
            b = sim.bilinear(frame.grey[level], q)
            a = tpl.values[level][keep].astype(np.float64)
            sb, sa = max(float(b.std()), 1e-6), max(float(a.std()), 1e-6)
            r = (b - b.mean()) / sb - (a - a.mean()) / sa
            g = sim.bilinear(frame.grad[level], q) / sb
            c = q.mean(axis=0)
            d = q - c
            spread = max(float(np.sqrt((d**2).sum(axis=1).mean())), 1.0)
            j_theta = np.stack([-d[:, 1], d[:, 0]], axis=1) / spread
            jac = np.stack(
                [(g * j_theta).sum(1), (g * d / spread).sum(1), g[:, 0], g[:, 1]], axis=1
            )
            jac -= jac.mean(axis=0)  # the samples' mean is subtracted from the residual
            mad = float(np.median(np.abs(r - np.median(r)))) * 1.4826 + 1e-6
            w = (np.abs(r) < 3 * mad).astype(np.float64)
            h = (jac * w[:, None]).T @ jac
            step = -np.linalg.solve(
                h + 1e-3 * np.trace(h) / 4 * np.eye(4) + 1e-9 * np.eye(4), jac.T @ (w * r)
            )
            current = sim._small_similarity(step, spread, c) @ current
            if np.abs(step[2:]).max() < 0.01:
                break
    after, used = score(current, finest)
    return current, before, after, used


def point_templates(frame: Frame, xy: np.ndarray, mask: np.ndarray, radius: int,
                    level: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's disc of grey levels in its query frame, on the instrument only.

    Args:
        frame: the query frame's :class:`Frame`; xy: float [N, 2] (x, y) query positions;
        mask: bool [H, W] the instrument's mask there; radius: the disc's radius, px.

    Returns:
        offsets float64 [K, 2] of the disc, values float32 [N, K], on bool [N, K] (the sample
        is on the mask and in the frame).
    """
    height, width = mask.shape
    r = int(radius)
    grid = np.stack(np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)), -1).reshape(-1, 2)
    offsets = grid[(grid**2).sum(1) <= r * r].astype(np.float64)
    q = np.asarray(xy, np.float64)[:, None] + offsets[None]
    px = np.rint(q).astype(np.int64)
    inside = (px[..., 0] >= 0) & (px[..., 0] < width) & (px[..., 1] >= 0) & (px[..., 1] < height)
    px = np.where(inside[..., None], px, 0)
    on = inside & mask[px[..., 1], px[..., 0]]
    values = sim.bilinear(frame.grey[level], q.reshape(-1, 2)).reshape(q.shape[:2])
    return offsets, values.astype(np.float32), on


def refine_points(
    frame: Frame,
    start: np.ndarray,
    linear: np.ndarray,
    offsets: np.ndarray,
    values: np.ndarray,
    on: np.ndarray,
    valid: np.ndarray,
    iterations: int,
    level: int = -1,
) -> tuple[np.ndarray, np.ndarray]:
    """Translate each point's query-frame disc to where it matches in this frame.

    Lucas-Kanade on translation only, all points at once, with the disc turned and scaled
    by the instrument's own motion (``linear``) so that a rotating tool costs nothing; the
    residual is of zero-mean, unit-variance samples.

    Args:
        frame: this frame's :class:`Frame`; start: float [N, 2] the carried positions;
        linear: float [N, 2, 2] each point's instrument motion from its query frame (the
            similarity's linear part); offsets, values, on: :func:`point_templates`;
        valid: bool [H, W], where a disc sample may land (the instrument's mask here).

    Returns:
        float64 [N, 2] the refined positions and float64 [N] their ZNCC with the template
        (0 where fewer than half the disc could be compared).
    """
    height, width = valid.shape
    current = np.asarray(start, np.float64).copy()
    turned = np.einsum("nij,kj->nki", linear, offsets)  # [N, K, 2]
    grey, grad = frame.grey[level], frame.grad[level]
    enough = np.zeros(len(current), bool)
    for _ in range(iterations):
        q = current[:, None] + turned
        px = np.clip(np.rint(q).astype(np.int64), 0, [width - 1, height - 1])
        use = on & valid[px[..., 1], px[..., 0]]
        use &= (q[..., 0] >= 0) & (q[..., 0] <= width - 1) & (q[..., 1] >= 0) & (q[..., 1] <= height - 1)
        enough = use.sum(1) >= 0.5 * on.sum(1).clip(min=1)
        b = sim.bilinear(grey, q.reshape(-1, 2)).reshape(use.shape)
        g = sim.bilinear(grad, q.reshape(-1, 2)).reshape(*use.shape, 2)
        w = use.astype(np.float64)
        n = w.sum(1).clip(min=1)
        mb, ma = (w * b).sum(1) / n, (w * values).sum(1) / n
        sb = np.sqrt((w * (b - mb[:, None]) ** 2).sum(1) / n).clip(min=1e-6)
        sa = np.sqrt((w * (values - ma[:, None]) ** 2).sum(1) / n).clip(min=1e-6)
        r = (b - mb[:, None]) / sb[:, None] - (values - ma[:, None]) / sa[:, None]
        j = g / sb[:, None, None]
        j = j - ((w[..., None] * j).sum(1) / n[:, None])[:, None]
        h = np.einsum("nk,nki,nkj->nij", w, j, j) + 1e-6 * np.eye(2)
        rhs = np.einsum("nk,nki,nk->ni", w, j, r)
        step = -np.linalg.solve(h, rhs[..., None])[..., 0]
        step[~enough] = 0.0
        current += np.clip(step, -2.0, 2.0)
        if np.abs(step).max(initial=0.0) < 0.01:
            break
    q = current[:, None] + turned
    px = np.clip(np.rint(q).astype(np.int64), 0, [width - 1, height - 1])
    use = on & valid[px[..., 1], px[..., 0]]
    b = sim.bilinear(grey, q.reshape(-1, 2)).reshape(use.shape)
    score = np.array([zncc(b[k][use[k]], values[k][use[k]]) if use[k].sum() >= 8 else 0.0
                      for k in range(len(current))])
    score[~enough] = 0.0
    return current, score
