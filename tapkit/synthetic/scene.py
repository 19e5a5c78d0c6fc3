"""Procedural surgical scenes with exact ground truth: the generator and the scene it returns.

A scene is deforming tissue seen through a drifting endoscope, with one or two articulated
instruments in front of it. Tissue is a canonical texture sampled through a per-frame warp

    x = F_t(u) = s_t R_t (u + D_t(u) - c) + c + b_t

(camera drift ``b_t``, roll ``R_t`` and zoom ``s_t`` about the frame centre ``c``; ``D_t`` a few
low-frequency travelling-wave fields and a breathing bump), so the forward motion of every
tissue point is analytic. Rendering needs ``F_t^{-1}`` on the pixel grid; it is solved once per
frame by Newton's method (the warp is a contraction away from identity, checked at
construction) and cached, so the exact flow between any frames i -> j is ``F_j(F_i^{-1}(x)) - x``
on tissue pixels and a composition of the part similarities on instrument pixels: no chained
interpolation anywhere. Instrument motion blur averages sub-frame renders of the instruments only;
masks, ids, points and flows refer to the centre of the exposure.

The pieces: :mod:`~tapkit.synthetic.scene_config` (knobs and presets),
:mod:`~tapkit.synthetic.tissue` (the warp and the tissue layer),
:mod:`~tapkit.synthetic.instrument_plan` (where the instruments go),
:mod:`~tapkit.synthetic.instrument` (their geometry and rendering),
:mod:`~tapkit.synthetic.points` (the tracked points) and :mod:`~tapkit.synthetic.texture`.

Exactness: tissue positions and flows are exact to about 1e-5 px (float32 trigonometry and
float32 storage of the inverse warp); instrument flows are affine per part, exact to float32
rounding. Rendering samples the texture with ``cv2.remap`` (1/32 px interpolation grid).

Speed (default scene: 40 frames, 320x256, two instruments, 'medium'; single-threaded numpy):
1.0-1.4 s of CPU time in a warm process, 2.0-2.1 s in a fresh one; 4.2-4.7 s of wall time on
the project's 2-core machine while other jobs kept its load average near 7.5 (measured December
2026, numpy 2.4, OpenCV 5.1). Flows are computed on demand, about 12 ms of CPU per frame pair;
``forward_flows`` caches the consecutive ones.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np

from tapkit.data.grid import pixel_grid
from tapkit.synthetic.instrument import (
    InstrumentShape,
    InstrumentTrajectory,
    part_transforms,
    render_instrument,
)
from tapkit.synthetic.instrument_plan import force_crossing, plan_instruments
from tapkit.synthetic.points import attach_tool_points, occlusion, pixel_index, select_tissue_points
from tapkit.synthetic.scene_config import DIFFICULTY_LEVELS, SceneConfig, difficulty_preset
from tapkit.synthetic.texture import smoke_layer, vignette
from tapkit.synthetic.tissue import TissueLayer, TissueMotion, canonical_offsets, make_tissue_motion

__all__ = [
    "DIFFICULTY_LEVELS",
    "SceneConfig",
    "SyntheticScene",
    "TissueMotion",
    "difficulty_preset",
    "generate_scene",
]

_SMOKE_COLOUR = np.array([226.0, 220.0, 218.0], np.float32)
_SPECULAR_MASK_LEVEL = 0.04  # highlight fraction above which a pixel counts as specular
_BLUR_STEP = 2.5  # px of instrument travel per motion-blur sample


@dataclass(eq=False)
class SyntheticScene:
    """A rendered scene with exact ground truth. Points are ordered tools first, then tissue."""

    config: SceneConfig  # what generated it
    name: str  # sequence name, e.g. synthetic_seed0_medium
    fps: float  # frame rate
    frames: np.ndarray  # uint8 [T, H, W, 3] RGB
    tool_masks: np.ndarray  # bool [T, H, W] union of instruments at the exposure centre
    instrument_ids: np.ndarray  # int8 [T, H, W]: 0 tissue, k = instrument k (1-based)
    part_ids: np.ndarray  # int8 [T, H, W]: 0 tissue, 1 + 4 (k - 1) + part (shaft, wrist, jaw a, b)
    points_xy: np.ndarray  # float32 [N, T, 2] (x, y) true positions, possibly outside the frame
    occluded: np.ndarray  # bool [N, T] hidden by an instrument or out of view
    in_view: np.ndarray  # bool [N, T] rounded position inside the frame
    query_points: np.ndarray  # float32 [N, 3] (t, y, x) at each point's first visible frame
    group: np.ndarray  # int8 [N]: 1 tool, 0 tissue
    point_instrument: np.ndarray  # int8 [N]: 0 tissue, k = attached to instrument k
    point_part: np.ndarray  # int8 [N]: part id as in part_ids (0 tissue)
    specular_mask: np.ndarray  # bool [T, H, W] visible tissue brightened by a highlight
    blur_mask: np.ndarray  # bool [T, H, W] pixels changed by instrument motion blur
    smoke_alpha: np.ndarray  # float32 [T, H, W] haze opacity (zeros without smoke)
    vignette: np.ndarray  # float32 [H, W] multiplicative lens fall-off
    texture: np.ndarray  # float32 [Hc, Wc, 3] canonical tissue albedo, RGB 0..255
    texture_origin: np.ndarray  # float64 [2] canonical (x, y) of texture pixel (0, 0)
    tissue_motion: TissueMotion = field(repr=False)  # analytic tissue warp
    instruments: list[InstrumentTrajectory] = field(repr=False)  # in 1-based id order
    instrument_shape: InstrumentShape = field(repr=False)
    part_a: np.ndarray = field(repr=False)  # float64 [K, T, 4, 2, 2] part similarities per frame
    part_b: np.ndarray = field(repr=False)  # float64 [K, T, 4, 2] part translations per frame
    canonical_offset: np.ndarray = field(repr=False)  # float32 [T, H, W, 2] F_t^{-1}(x) - x

    @property
    def num_frames(self) -> int:
        return self.frames.shape[0]

    def canonical(self, t: int) -> np.ndarray:
        """Canonical tissue coordinates float64 [H, W, 2] of every pixel of frame t."""
        _, h, w, _ = self.frames.shape
        return pixel_grid(h, w, dtype=np.float64) + self.canonical_offset[t]

    def flow(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact flow from frame i to frame j (any order) and its validity.

        Every pixel of frame i moves with the surface visible there (tissue warp or part
        similarity). Valid where that surface point is inside frame j and visible there, judged
        at its nearest pixel of frame j (same part, or tissue).

        Returns:
            flow float32 [H, W, 2] (dx, dy), valid bool [H, W].
        """
        _, h, w, _ = self.frames.shape
        grid = pixel_grid(h, w, dtype=np.float64)
        target = np.empty_like(grid)
        parts_i = self.part_ids[i]
        tissue = parts_i == 0
        u = grid[tissue] + self.canonical_offset[i][tissue]
        target[tissue] = self.tissue_motion.forward(j, u)
        for pid in np.unique(parts_i[~tissue]):
            k, p = divmod(int(pid) - 1, 4)
            sel = parts_i == pid
            a_i, b_i = self.part_a[k, i, p], self.part_b[k, i, p]
            a_j, b_j = self.part_a[k, j, p], self.part_b[k, j, p]
            m = a_j @ np.linalg.inv(a_i)
            target[sel] = (grid[sel] - b_i) @ m.T + b_j
        idx = pixel_index(target)
        inside = (idx[..., 0] >= 0) & (idx[..., 0] < w) & (idx[..., 1] >= 0) & (idx[..., 1] < h)
        cx = np.clip(idx[..., 0], 0, w - 1)
        cy = np.clip(idx[..., 1], 0, h - 1)
        valid = inside & (self.part_ids[j][cy, cx] == parts_i)
        return (target - grid).astype(np.float32), valid

    @functools.cached_property
    def forward_flows(self) -> tuple[np.ndarray, np.ndarray]:
        """Consecutive flows i -> i+1: float32 [T-1, H, W, 2] and validity bool [T-1, H, W]."""
        pairs = [self.flow(i, i + 1) for i in range(self.num_frames - 1)]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def generate_scene(cfg: SceneConfig | None = None) -> SyntheticScene:
    """Render a scene and its exact ground truth from a config (deterministic in ``cfg.seed``).

    Args:
        cfg: the scene knobs; the default is the 40-frame 320x256 'medium' demo scene.

    Returns:
        The frames, masks, point tracks with occlusion, and the analytic motions behind
        ``SyntheticScene.flow``.

    >>> scene = generate_scene(SceneConfig(seed=1, num_frames=4, width=64, height=48))
    >>> scene.frames.shape, scene.points_xy.shape
    ((4, 48, 64, 3), (25, 4, 2))
    """
    cfg = cfg or SceneConfig()
    streams = np.random.SeedSequence(cfg.seed).spawn(6)
    rng_tex, rng_tissue, rng_tools, rng_points, rng_noise, rng_smoke = (
        np.random.default_rng(s) for s in streams
    )
    t_len, h, w = cfg.num_frames, cfg.height, cfg.width

    # Tissue: canonical coordinates of every pixel, then a texture covering all of them.
    motion = make_tissue_motion(cfg, rng_tissue)
    canonical_offset, lo, hi = canonical_offsets(motion, t_len, w, h)
    tissue = TissueLayer.create(cfg, rng_tex, lo, hi)

    shape = InstrumentShape.for_frame(w, h)
    tools = plan_instruments(cfg, rng_tools, shape)
    depth_order = [int(k) for k in rng_tools.permutation(len(tools))]  # back to front
    if cfg.instrument_crossing and len(tools) == 2:
        tools = force_crossing(cfg, tools, depth_order, shape)
    k_tools = len(tools)
    part_a = np.empty((k_tools, t_len, 4, 2, 2))
    part_b = np.empty((k_tools, t_len, 4, 2))
    for k, tool in enumerate(tools):
        for t in range(t_len):
            part_a[k, t], part_b[k, t] = part_transforms(tool.pose(float(t)), shape)

    vig = vignette(h, w, cfg.vignetting)
    smoke = (
        smoke_layer(rng_smoke, t_len, h, w, cfg.smoke)
        if cfg.smoke > 0
        else np.zeros((t_len, h, w), np.float32)
    )
    frames = np.empty((t_len, h, w, 3), np.uint8)
    instrument_ids = np.zeros((t_len, h, w), np.int8)
    part_ids = np.zeros((t_len, h, w), np.int8)
    specular_mask = np.zeros((t_len, h, w), bool)
    blur_mask = np.zeros((t_len, h, w), bool)
    grid = pixel_grid(h, w)
    for t in range(t_len):
        rgb, spec = tissue.render(t, grid + canonical_offset[t])
        rgb, blur_mask[t] = _composite_instruments(
            rgb, t, cfg, tools, depth_order, shape, instrument_ids[t], part_ids[t]
        )
        specular_mask[t] = (spec > _SPECULAR_MASK_LEVEL) & (instrument_ids[t] == 0)
        rgb *= vig[..., None]
        if cfg.smoke > 0:
            haze = smoke[t][..., None]
            rgb = rgb * (1 - haze) + haze * _SMOKE_COLOUR * vig[..., None]
        if cfg.noise > 0:
            rgb += rng_noise.standard_normal((h, w, 3), dtype=np.float32) * np.float32(cfg.noise)
        frames[t] = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)

    # Points: instrument points rigidly attached to their parts, then textured tissue points.
    tool_xy, tool_part = attach_tool_points(
        rng_points, shape, instrument_ids, part_ids, part_a, part_b
    )
    tool_owner = ((tool_part - 1) // 4 + 1).tolist()
    tool_part = tool_part.tolist()
    tissue_xy = select_tissue_points(
        cfg, rng_points, motion, tissue, canonical_offset, instrument_ids, specular_mask
    )
    points_xy = np.concatenate([tool_xy, tissue_xy], 0)
    owner = np.array(tool_owner + [0] * len(tissue_xy), np.int8)
    in_view, occluded = occlusion(points_xy, instrument_ids, owner)
    never_seen = occluded.all(1)
    if never_seen.any():
        raise RuntimeError(
            f"points {np.flatnonzero(never_seen).tolist()} are never visible (seed {cfg.seed}); "
            "try another seed or longer scene"
        )
    first = np.argmax(~occluded, axis=1)
    first_xy = points_xy[np.arange(len(points_xy)), first]
    query_points = np.stack([first, first_xy[:, 1], first_xy[:, 0]], 1).astype(np.float32)

    return SyntheticScene(
        config=dataclasses.replace(cfg),
        name=cfg.name,
        fps=float(cfg.fps),
        frames=frames,
        tool_masks=instrument_ids > 0,
        instrument_ids=instrument_ids,
        part_ids=part_ids,
        points_xy=points_xy.astype(np.float32),
        occluded=occluded,
        in_view=in_view,
        query_points=query_points,
        group=(owner > 0).astype(np.int8),
        point_instrument=owner,
        point_part=np.array(tool_part + [0] * len(tissue_xy), np.int8),
        specular_mask=specular_mask,
        blur_mask=blur_mask,
        smoke_alpha=smoke,
        vignette=vig,
        texture=tissue.albedo,
        texture_origin=tissue.origin,
        tissue_motion=motion,
        instruments=tools,
        instrument_shape=shape,
        part_a=part_a,
        part_b=part_b,
        canonical_offset=canonical_offset,
    )


def _exposure_times(
    cfg: SceneConfig, tools: list[InstrumentTrajectory], shape: InstrumentShape, t: int
) -> tuple[list[float], list[bool]]:
    """Sub-frame times to average for motion blur (an odd count, the exposure centre first)
    and, per instrument, whether it moves enough during the exposure to be re-rendered."""
    if not cfg.motion_blur or cfg.blur_samples < 2 or cfg.shutter <= 0:
        return [float(t)], [False] * len(tools)
    half = 0.5 * cfg.shutter
    travels = []
    tip = np.array([shape.jaw_length, 0.0])
    for tool in tools:
        a0, b0 = part_transforms(tool.pose(t - half), shape)
        a1, b1 = part_transforms(tool.pose(t + half), shape)
        travel = max(
            float(np.linalg.norm((a1[2] @ tip + b1[2]) - (a0[2] @ tip + b0[2]))),
            float(np.linalg.norm(b1[0] - b0[0])),
        )
        travels.append(travel)
    n = int(np.clip(np.ceil(max(travels) / _BLUR_STEP), 1, cfg.blur_samples))
    n = n + 1 - n % 2  # odd, so the exposure centre is one of the samples
    if n > cfg.blur_samples:
        n -= 2
    if n <= 1:
        return [float(t)], [False] * len(tools)
    times = [float(t)] + [t + half * (2 * s / (n - 1) - 1) for s in range(n) if 2 * s != n - 1]
    return times, [travel > _BLUR_STEP for travel in travels]


def _composite_instruments(
    tissue: np.ndarray,
    t: int,
    cfg: SceneConfig,
    tools: list[InstrumentTrajectory],
    depth_order: list[int],
    shape: InstrumentShape,
    ids_out: np.ndarray,
    parts_out: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Instruments over the tissue, averaged over the exposure; fills the id maps of frame t.

    Returns:
        colour float32 [H, W, 3] and the pixels that motion blur changed, bool [H, W].
    """
    h, w = tissue.shape[:2]
    times, moving = _exposure_times(cfg, tools, shape, t)
    cache: dict[tuple[int, float], tuple | None] = {}

    def rendered(k: int, tau: float):
        key = (k, tau if moving[k] else float(t))
        if key not in cache:
            pose = tools[k].pose(key[1])
            a, b = part_transforms(pose, shape)
            shaft = float(np.linalg.norm(pose.joint - tools[k].entry) / pose.scale)
            cache[key] = render_instrument(a, b, shape, w, h, shaft + shape.half_width)
        return cache[key]

    total = None
    nominal = None
    for tau in times:  # times[0] is the exposure centre
        img = tissue.copy()
        for k in depth_order:
            out = rendered(k, tau)
            if out is None:
                continue
            (x0, x1, y0, y1), col, alpha, parts = out
            img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - alpha[..., None]) + col
            if nominal is None:
                hit = parts >= 0
                ids_out[y0:y1, x0:x1][hit] = k + 1
                parts_out[y0:y1, x0:x1][hit] = 1 + 4 * k + parts[hit]
        if nominal is None:
            nominal = img
            total = img.copy()
        else:
            total += img
    if len(times) == 1:
        return nominal, np.zeros((h, w), bool)
    total /= len(times)
    diff = np.abs(total - nominal)
    blurred = np.maximum(np.maximum(diff[..., 0], diff[..., 1]), diff[..., 2]) > 1.0
    return total, blurred
