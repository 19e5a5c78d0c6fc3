"""The tracked points of a synthetic scene: where they are, and when they are hidden.

Instrument points are rigidly attached to the parts (five per instrument); tissue points are
well-textured corners moved by the tissue warp. :func:`occlusion` judges every point at its
nearest pixel of the instrument id map.
"""

from __future__ import annotations

import cv2
import numpy as np

from tapkit.data.grid import pixel_grid
from tapkit.synthetic.instrument import InstrumentShape
from tapkit.synthetic.scene_config import SceneConfig
from tapkit.synthetic.tissue import TissueLayer, TissueMotion

__all__ = [
    "POINTS_PER_INSTRUMENT",
    "TISSUE_POINTS",
    "attach_tool_points",
    "occlusion",
    "pixel_index",
    "select_tissue_points",
]

TISSUE_POINTS = 15
POINTS_PER_INSTRUMENT = 5
_SWEPT_POINTS = 5  # tissue points picked where instruments pass at other times


def pixel_index(xy: np.ndarray) -> np.ndarray:
    """Nearest pixel (column, row) of (x, y) positions; pixel centres are integers."""
    return np.floor(np.asarray(xy) + 0.5).astype(np.int64)


def occlusion(
    xy: np.ndarray, instrument_ids: np.ndarray, owner: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """In-view and occlusion [N, T] from the id map at each point's nearest pixel."""
    t_len, h, w = instrument_ids.shape
    idx = pixel_index(xy)
    in_view = (idx[..., 0] >= 0) & (idx[..., 0] < w) & (idx[..., 1] >= 0) & (idx[..., 1] < h)
    cx = np.clip(idx[..., 0], 0, w - 1)
    cy = np.clip(idx[..., 1], 0, h - 1)
    seen = instrument_ids[np.arange(t_len)[None, :], cy, cx]
    return in_view, ~in_view | (seen != owner[:, None])


def _instrument_point_templates(shape: InstrumentShape) -> list[list[tuple[int, float, float]]]:
    """Five slots of points rigidly attached to the parts: (part, x, y) in part-local px.

    Each slot lists fallbacks, nearest the tip last, for when a shaft point far back never
    enters a small or short scene.
    """
    w, lw, wh, lj, hj = (
        shape.half_width,
        shape.wrist_length,
        shape.wrist_half,
        shape.jaw_length,
        shape.jaw_half,
    )
    return [
        [(0, -2.4 * w, 0.4 * w), (0, -1.8 * w, 0.4 * w)],
        [
            (0, -4.2 * w, -0.35 * w),
            (0, -3.4 * w, -0.35 * w),
            (0, -2.8 * w, -0.35 * w),
            (0, -2.0 * w, -0.45 * w),
            (0, -1.0 * w, -0.5 * w),
        ],
        [(1, 0.55 * lw, 0.4 * wh)],
        [(2, 0.6 * lj, 0.42 * hj), (2, 0.4 * lj, 0.45 * hj)],
        [(3, 0.6 * lj, -0.42 * hj), (3, 0.4 * lj, -0.45 * hj)],
    ]


def attach_tool_points(
    rng: np.random.Generator,
    shape: InstrumentShape,
    instrument_ids: np.ndarray,
    part_ids: np.ndarray,
    part_a: np.ndarray,
    part_b: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Points rigidly attached to each instrument's parts, each visible in some frame.

    Returns:
        trajectories float64 [5 K, T, 2] and part ids int [5 K] (as in ``part_ids``).
    """
    slots = _instrument_point_templates(shape)
    assert len(slots) == POINTS_PER_INSTRUMENT
    trajectories, parts = [], []
    for k in range(part_a.shape[0]):
        for slot in slots:
            jitter = rng.uniform(-0.08, 0.08, 2) * shape.half_width
            for part, lx, ly in slot:
                local = np.array([lx, ly]) + jitter
                xy = part_a[k, :, part] @ local + part_b[k, :, part]
                _, hidden = occlusion(xy[None], instrument_ids, np.array([k + 1]))
                if not hidden.all():
                    break
            else:
                part, xy = _visible_part_pixel(k, slot[0][0], xy, part_ids, part_a, part_b)
            trajectories.append(xy)
            parts.append(1 + 4 * k + part)
    t_len = part_a.shape[1]
    return np.asarray(trajectories, np.float64).reshape(-1, t_len, 2), np.asarray(parts)


def _visible_part_pixel(
    k: int,
    part: int,
    guess: np.ndarray,
    part_ids: np.ndarray,
    part_a: np.ndarray,
    part_b: np.ndarray,
) -> tuple[int, np.ndarray]:
    """Fallback for a tool point that is never visible: the interior pixel of the part (or of
    another part of the same instrument) nearest to where the point would be, at the first
    frame where one shows. Returns the part and the trajectory [T, 2]."""
    kernel = np.ones((3, 3), np.uint8)
    for p in [part] + [q for q in range(4) if q != part]:
        pid = 1 + 4 * k + p
        for t in range(part_ids.shape[0]):
            inner = cv2.erode((part_ids[t] == pid).astype(np.uint8), kernel)
            ys, xs = np.nonzero(inner)
            if len(xs) == 0:
                continue
            best = np.argmin((xs - guess[t, 0]) ** 2 + (ys - guess[t, 1]) ** 2)
            pixel = np.array([xs[best], ys[best]], np.float64)
            local = np.linalg.solve(part_a[k, t, p], pixel - part_b[k, t, p])
            return p, part_a[k, :, p] @ local + part_b[k, :, p]
    raise RuntimeError(f"instrument {k + 1} is never visible; use a longer or larger scene")


def select_tissue_points(
    cfg: SceneConfig,
    rng: np.random.Generator,
    motion: TissueMotion,
    tissue: TissueLayer,
    canonical_offset: np.ndarray,
    instrument_ids: np.ndarray,
    specular_mask: np.ndarray,
) -> np.ndarray:
    """Well-textured tissue points, each visible at a random frame; trajectories [N, T, 2].

    Corners of the tissue albedo seen in the frame, away from instruments, highlights and the
    border, and apart from each other in canonical coordinates.
    """
    t_len, h, w = instrument_ids.shape
    margin = 3
    kernel = np.ones((5, 5), np.uint8)
    grid = pixel_grid(h, w)
    query_frames = np.where(
        rng.random(TISSUE_POINTS) < 0.6, 0, rng.integers(0, t_len, TISSUE_POINTS)
    )
    wanted = {int(t): int((query_frames == t).sum()) for t in np.unique(query_frames)}
    swept = instrument_ids.any(0)
    chosen: list[np.ndarray] = []  # canonical positions
    min_dist = max(3.0, 0.05 * max(w, h))
    # First the planned query frames; if they run short, any frame, with a smaller spacing.
    plans = [wanted, None, None]
    for plan in plans:
        frames = list(plan) if plan is not None else list(range(t_len))
        for t in frames:
            need = plan[t] if plan is not None else TISSUE_POINTS - len(chosen)
            if need <= 0 or len(chosen) >= TISSUE_POINTS:
                continue
            rgb = tissue.sample(tissue.albedo, grid + canonical_offset[t])
            gray = cv2.cvtColor(np.clip(rgb, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
            allowed = cv2.erode((instrument_ids[t] == 0).astype(np.uint8), kernel)
            allowed[cv2.dilate(specular_mask[t].astype(np.uint8), kernel) > 0] = 0
            allowed[:margin], allowed[-margin:] = 0, 0
            allowed[:, :margin], allowed[:, -margin:] = 0, 0
            corners = cv2.goodFeaturesToTrack(
                gray, maxCorners=200, qualityLevel=0.01, minDistance=2, mask=allowed * 255
            )
            if corners is None:
                continue
            corners = corners.reshape(-1, 2).astype(np.float64)
            order = rng.permutation(len(corners))
            if len(chosen) < _SWEPT_POINTS:
                # A few points where an instrument passes at other times, so that tissue
                # occlusion and disocclusion are exercised rather than left to chance.
                ix = pixel_index(corners[order])
                in_sweep = order[swept[ix[:, 1], ix[:, 0]]][: _SWEPT_POINTS - len(chosen)]
                order = np.concatenate([in_sweep, order[~np.isin(order, in_sweep)]])
            for idx in order:
                if need == 0 or len(chosen) >= TISSUE_POINTS:
                    break
                xy = corners[idx] + rng.uniform(-0.4, 0.4, 2)
                canon = motion.inverse(t, xy)
                if any(np.linalg.norm(canon - c) < min_dist for c in chosen):
                    continue
                chosen.append(canon)
                need -= 1
        min_dist *= 0.5
    if len(chosen) < TISSUE_POINTS:
        raise RuntimeError(f"found only {len(chosen)} textured tissue points (seed {cfg.seed})")
    canon = np.stack(chosen)
    return np.stack([motion.forward(t, canon) for t in range(t_len)], 1)
