"""Procedural surgical scenes with exact ground truth: config, tissue motion and the generator.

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

import cv2
import numpy as np

from tapkit.synthetic.instrument import (
    InstrumentPose,
    InstrumentShape,
    InstrumentTrajectory,
    Wave,
    part_transforms,
    render_instrument,
)
from tapkit.synthetic.texture import (
    fractal_noise,
    smoke_layer,
    specular_highlights,
    specular_reliefs,
    tissue_texture,
    vignette,
)

__all__ = [
    "DIFFICULTY_LEVELS",
    "SceneConfig",
    "SyntheticScene",
    "TissueMotion",
    "difficulty_preset",
    "generate_scene",
]

REFERENCE_WIDTH = 320  # pixel-valued knobs are given for this width and scale with the frame
TISSUE_POINTS = 15
POINTS_PER_INSTRUMENT = 5
_SMOKE_COLOUR = np.array([226.0, 220.0, 218.0], np.float32)
_ENTER_SPEED = 18.0  # peak speed of an instrument entering or leaving, px/frame
_SPECULAR_MASK_LEVEL = 0.04  # highlight fraction above which a pixel counts as specular
_BLUR_STEP = 2.5  # px of instrument travel per motion-blur sample
_TEXTURE_SCALE = 1.25  # tissue feature size relative to max(W, H)
_SWEPT_POINTS = 5  # tissue points picked where instruments pass at other times


@dataclass
class SceneConfig:
    """Knobs of a synthetic scene; pixel quantities are for a 320 px wide frame and scale."""

    seed: int = 0  # the only source of randomness (numpy Generator streams spawned from it)
    num_frames: int = 40  # T
    width: int = 320  # W, px
    height: int = 256  # H, px
    fps: float = 10.0  # frame rate written with the scene (motion is defined per frame)
    num_instruments: int = 2  # 1 or 2 graspers
    difficulty: str = "medium"  # label used in the scene name; difficulty_preset sets the knobs
    tissue_deformation: float = 4.0  # peak non-rigid tissue displacement, px
    breathing: float = 0.04  # peak local expansion of the breathing bump (0.04 = 4 %)
    camera_motion: float = 1.5  # peak camera drift speed, px/frame (roll and zoom scale with it)
    tool_speed: float = 1.0  # time scale of the slow instrument motion (2 = twice as fast)
    fast_motion: float = 0.5  # expected fast phases per instrument per 20 frames; > 0: at least 1
    fast_speed: float = 24.0  # peak instrument speed during a fast phase, px/frame
    motion_blur: bool = True  # average sub-frame instrument renders over the exposure
    blur_samples: int = 7  # most sub-frame renders per frame (used where the tool moves fast)
    shutter: float = 0.6  # exposure time as a fraction of the frame interval
    enter_exit: bool = True  # instruments enter and/or leave the view through the border
    specular: bool = True  # moist specular highlights on the tissue
    smoke: float = 0.0  # peak opacity of cautery haze (0 = none)
    noise: float = 2.0  # std of additive Gaussian sensor noise, grey levels
    vignetting: float = 0.45  # darkening at the frame corners (0 none, 1 black)
    # Two instruments: the front one swings across the other once (its shaft passes over the
    # other's wrist at mid-scene), so instruments occlude each other; off, they rarely touch.
    instrument_crossing: bool = False

    def __post_init__(self) -> None:
        if self.num_instruments not in (1, 2):
            raise ValueError(f"num_instruments must be 1 or 2, got {self.num_instruments}")
        if self.num_frames < 2:
            raise ValueError(f"num_frames must be at least 2, got {self.num_frames}")
        if self.width < 48 or self.height < 48:
            raise ValueError(f"frames must be at least 48x48, got {self.width}x{self.height}")
        if self.blur_samples < 1:
            raise ValueError(f"blur_samples must be >= 1, got {self.blur_samples}")

    @property
    def px(self) -> float:
        """Scale from reference-width pixels to this frame's pixels."""
        return self.width / REFERENCE_WIDTH

    @property
    def name(self) -> str:
        """Sequence name, e.g. ``synthetic_seed0_medium``."""
        return f"synthetic_seed{self.seed}_{self.difficulty}"


DIFFICULTY_LEVELS: dict[str, dict] = {
    "easy": dict(
        tissue_deformation=2.0,
        breathing=0.02,
        camera_motion=0.8,
        tool_speed=0.6,
        fast_motion=0.0,
        enter_exit=False,
        specular=False,
        smoke=0.0,
        noise=1.0,
    ),
    "medium": {},
    "hard": dict(
        tissue_deformation=7.0,
        breathing=0.06,
        camera_motion=3.0,
        tool_speed=1.6,
        fast_motion=1.0,
        fast_speed=36.0,
        smoke=0.35,
        noise=4.0,
        instrument_crossing=True,
    ),
}


def difficulty_preset(level: str, **overrides) -> SceneConfig:
    """Config for a difficulty level ('easy', 'medium', 'hard'); keyword overrides win.

    >>> difficulty_preset("hard", seed=3).name
    'synthetic_seed3_hard'
    >>> difficulty_preset("easy").fast_motion
    0.0
    """
    if level not in DIFFICULTY_LEVELS:
        raise ValueError(f"unknown difficulty {level!r}; choose from {sorted(DIFFICULTY_LEVELS)}")
    return SceneConfig(**{**DIFFICULTY_LEVELS[level], "difficulty": level, **overrides})


# --------------------------------------------------------------------------------------------
# Tissue motion


@dataclass(frozen=True)
class TissueMotion:
    """Analytic tissue warp ``F_t`` from canonical tissue coordinates to frame ``t``.

    Canonical coordinates coincide with frame 0 up to the deformation ``D_0``.
    """

    centre: np.ndarray  # [2] frame centre (x, y): roll and zoom pivot
    drift: tuple[Wave, Wave]  # camera translation waves (x, y), px
    drift_velocity: np.ndarray  # [2] steady camera drift, px/frame
    roll: Wave  # camera rotation, rad
    zoom: Wave  # relative zoom
    wave_vectors: np.ndarray  # [K, 2] spatial frequency of each deformation field, rad/px
    wave_phases: np.ndarray  # [K] rad
    wave_dirs: np.ndarray  # [K, 2] unit displacement direction of each field
    wave_amps: tuple[Wave, ...]  # K temporal amplitudes, px
    breath_centre: np.ndarray  # [2] canonical centre of the breathing bump
    breath_sigma: float  # bump radius, px
    breath_amp: Wave  # local expansion factor over time

    @property
    def lipschitz_bound(self) -> float:
        """Upper bound of the Lipschitz constant of ``D_t`` over all t (must be < 1)."""
        wave = sum(
            np.abs(a.weights).sum() * np.linalg.norm(k)
            for a, k in zip(self.wave_amps, self.wave_vectors)
        )
        return float(wave + np.abs(self.breath_amp.weights).sum())

    def _camera(self, t: float) -> tuple[float, float, np.ndarray]:
        offset = np.array(
            [self.drift[0](t) - self.drift[0](0.0), self.drift[1](t) - self.drift[1](0.0)]
        )
        offset = offset + self.drift_velocity * t
        return (
            float(self.roll(t) - self.roll(0.0)),
            float(1 + self.zoom(t) - self.zoom(0.0)),
            offset,
        )

    def _deform(self, t: float, ux: np.ndarray, uy: np.ndarray, jacobian: bool):
        """D_t at (ux, uy) as (dx, dy) and, if asked, the Jacobian entries (j00, j01, j10, j11)."""
        dx = np.zeros_like(ux)
        dy = np.zeros_like(ux)
        jac = [np.zeros_like(ux) for _ in range(4)] if jacobian else None
        cx, cy = ux - self.centre[0], uy - self.centre[1]
        tmp = np.empty_like(ux)
        for k, amp_wave in enumerate(self.wave_amps):
            amp = float(amp_wave(t))
            (kx, ky), (ex, ey) = self.wave_vectors[k], self.wave_dirs[k]
            # Phase in float64 about the centre (|phase| < ~15 rad), trig in float32: ~35x
            # faster than float64 trig here, and the displacement stays exact to ~1e-5 px.
            phase = (kx * cx + ky * cy + self.wave_phases[k]).astype(np.float32)
            tmp[...] = np.sin(phase)
            dx += (amp * ex) * tmp
            dy += (amp * ey) * tmp
            if jac is not None:
                tmp[...] = np.cos(phase)
                jac[0] += (amp * ex * kx) * tmp
                jac[1] += (amp * ex * ky) * tmp
                jac[2] += (amp * ey * kx) * tmp
                jac[3] += (amp * ey * ky) * tmp
        rx = ux - self.breath_centre[0]
        ry = uy - self.breath_centre[1]
        inv_s2 = 1.0 / self.breath_sigma**2
        g = float(self.breath_amp(t)) * np.exp(-0.5 * inv_s2 * (rx * rx + ry * ry))
        dx += g * rx
        dy += g * ry
        if jac is not None:
            cross = g * rx * ry * inv_s2
            jac[0] += g * (1 - rx * rx * inv_s2)
            jac[1] -= cross
            jac[2] -= cross
            jac[3] += g * (1 - ry * ry * inv_s2)
        return dx, dy, jac

    def deformation(self, t: float, u: np.ndarray) -> np.ndarray:
        """Non-rigid displacement ``D_t(u)`` [..., 2] of canonical points ``u`` [..., 2]."""
        u = np.asarray(u, np.float64)
        dx, dy, _ = self._deform(t, u[..., 0], u[..., 1], jacobian=False)
        return np.stack([dx, dy], -1)

    def forward(self, t: float, u: np.ndarray) -> np.ndarray:
        """Frame-t position [..., 2] of canonical tissue points ``u`` [..., 2]."""
        u = np.asarray(u, np.float64)
        roll, zoom, offset = self._camera(t)
        dx, dy, _ = self._deform(t, u[..., 0], u[..., 1], jacobian=False)
        vx = u[..., 0] + dx - self.centre[0]
        vy = u[..., 1] + dy - self.centre[1]
        c, s = np.cos(roll) * zoom, np.sin(roll) * zoom
        x = c * vx - s * vy + self.centre[0] + offset[0]
        y = s * vx + c * vy + self.centre[1] + offset[1]
        return np.stack([x, y], -1)

    def _undeformed(self, t: float, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``v = u + D_t(u)`` for frame positions x: the camera motion undone."""
        roll, zoom, offset = self._camera(t)
        yx = (x[..., 0] - self.centre[0] - offset[0]) / zoom
        yy = (x[..., 1] - self.centre[1] - offset[1]) / zoom
        c, s = np.cos(roll), np.sin(roll)
        return c * yx + s * yy + self.centre[0], -s * yx + c * yy + self.centre[1]

    def _newton(self, t, vx, vy, ux, uy, tol, max_iter):
        for _ in range(max_iter):
            dx, dy, (a, b, c, d) = self._deform(t, ux, uy, jacobian=True)
            rx, ry = ux + dx - vx, uy + dy - vy
            a += 1.0
            d += 1.0
            det = a * d - b * c
            ux = ux - (d * rx - b * ry) / det
            uy = uy - (a * ry - c * rx) / det
            dx, dy, _ = self._deform(t, ux, uy, jacobian=False)
            if max(np.abs(ux + dx - vx).max(initial=0), np.abs(uy + dy - vy).max(initial=0)) < tol:
                return ux, uy
        raise RuntimeError("tissue warp inversion did not converge; lower tissue_deformation")

    def inverse(self, t: float, x: np.ndarray, tol: float = 2e-5, max_iter: int = 30) -> np.ndarray:
        """Canonical coordinates [..., 2] of the tissue seen at frame-t positions ``x`` [..., 2]."""
        x = np.asarray(x, np.float64)
        vx, vy = self._undeformed(t, x)
        ux, uy = self._newton(t, vx, vy, vx.copy(), vy.copy(), tol, max_iter)
        return np.stack([ux, uy], -1)

    def inverse_grid(self, t: float, width: int, height: int, tol: float = 2e-5) -> np.ndarray:
        """``inverse`` on the whole pixel grid: float64 [height, width, 2].

        Solved on a grid 4 px apart, interpolated, then polished by Newton at every pixel (one
        step from the interpolated guess usually reaches ``tol``).
        """
        stride = 4
        nx, ny = -(-(width - 1) // stride) + 1, -(-(height - 1) // stride) + 1
        cx, cy = np.arange(nx) * float(stride), np.arange(ny) * float(stride)
        coarse = np.stack(np.meshgrid(cx, cy), -1)
        coarse_u = self.inverse(t, coarse, tol=tol)
        off = coarse_u - coarse

        # Separable linear interpolation of the node offsets (pixel x = stride * i + r).
        off = np.concatenate([off, off[:, -1:]], 1)
        off = np.concatenate([off, off[-1:]], 0)
        fx = (np.arange(width) % stride / stride)[None, :, None]
        fy = (np.arange(height) % stride / stride)[:, None, None]
        left = np.repeat(off[:, :-1], stride, axis=1)[:, :width]
        right = np.repeat(off[:, 1:], stride, axis=1)[:, :width]
        rows = left * (1 - fx) + right * fx
        top = np.repeat(rows[:-1], stride, axis=0)[:height]
        bottom = np.repeat(rows[1:], stride, axis=0)[:height]
        full = top * (1 - fy) + bottom * fy
        gx, gy = np.meshgrid(
            np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
        )
        ux = gx + full[..., 0]
        uy = gy + full[..., 1]
        vx, vy = self._undeformed(t, np.stack([gx, gy], -1))
        ux, uy = self._newton(t, vx, vy, ux, uy, tol, 30)
        return np.stack([ux, uy], -1)


def _make_tissue_motion(cfg: SceneConfig, rng: np.random.Generator) -> TissueMotion:
    size = float(max(cfg.width, cfg.height))
    px = cfg.px
    k = 4
    wavelengths = rng.uniform(0.7, 1.5, k) * size
    angles = rng.uniform(0, 2 * np.pi, k)
    wave_vectors = (2 * np.pi / wavelengths)[:, None] * np.stack(
        [np.cos(angles), np.sin(angles)], 1
    )
    dir_angles = rng.uniform(0, 2 * np.pi, k)
    share = rng.uniform(0.5, 1.0, k)
    share /= share.sum()
    wave_amps = tuple(
        Wave.random(rng, cfg.tissue_deformation * px * share[i], 12.0, 40.0, terms=2)
        for i in range(k)
    )
    cm = cfg.camera_motion * px
    # A wave of amplitude A and shortest period P moves at most 2 pi A / P px per frame.
    drift_amp = 0.5 * cm * 40.0 / (2 * np.pi)
    direction = rng.uniform(0, 2 * np.pi)
    motion = TissueMotion(
        centre=np.array([(cfg.width - 1) / 2, (cfg.height - 1) / 2]),
        drift=(Wave.random(rng, drift_amp, 40.0, 120.0), Wave.random(rng, drift_amp, 40.0, 120.0)),
        drift_velocity=0.5 * cm * np.array([np.cos(direction), np.sin(direction)]),
        roll=Wave.random(rng, 0.02 * cfg.camera_motion / 1.5, 40.0, 120.0),
        zoom=Wave.random(rng, 0.03 * cfg.camera_motion / 1.5, 40.0, 120.0),
        wave_vectors=wave_vectors,
        wave_phases=rng.uniform(0, 2 * np.pi, k),
        wave_dirs=np.stack([np.cos(dir_angles), np.sin(dir_angles)], 1),
        wave_amps=wave_amps,
        breath_centre=np.array(
            [rng.uniform(0.3, 0.7) * cfg.width, rng.uniform(0.3, 0.7) * cfg.height]
        ),
        breath_sigma=rng.uniform(0.25, 0.4) * size,
        breath_amp=Wave.random(rng, cfg.breathing, 25.0, 40.0, terms=1),
    )
    if motion.lipschitz_bound > 0.6:
        raise ValueError(
            f"tissue_deformation={cfg.tissue_deformation} / breathing={cfg.breathing} make the "
            f"tissue warp fold over itself (Lipschitz bound {motion.lipschitz_bound:.2f} > 0.6)"
        )
    return motion


# --------------------------------------------------------------------------------------------
# Instruments


def _ray_to_frame(origin: np.ndarray, angle: float, width: int, height: int) -> tuple[float, float]:
    """Distances along a ray at which it enters and leaves the frame rectangle."""
    d = np.array([np.cos(angle), np.sin(angle)])
    lo = np.array([-0.5, -0.5])
    hi = np.array([width - 0.5, height - 0.5])
    with np.errstate(divide="ignore"):
        t1 = (lo - origin) / d
        t2 = (hi - origin) / d
    t_in = float(np.max(np.minimum(t1, t2)))
    t_out = float(np.min(np.maximum(t1, t2)))
    return t_in, t_out


def _make_instruments(
    cfg: SceneConfig, rng: np.random.Generator, shape: InstrumentShape
) -> list[InstrumentTrajectory]:
    w, h, t_len = cfg.width, cfg.height, cfg.num_frames
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    radius = 0.5 * np.hypot(w, h) + 0.1 * w
    # Left and right trocars, like the two arms of a surgical robot; sometimes from above.
    sides = [np.deg2rad(150.0), np.deg2rad(30.0)]
    if cfg.num_instruments == 1:
        sides = [sides[int(rng.integers(0, 2))]]
    # Enter/exit plan: at least one event per scene.
    events = []
    for _ in sides:
        events.append(rng.choice(["enter", "leave", "both", "none"], p=[0.35, 0.35, 0.1, 0.2]))
    if cfg.enter_exit and all(e == "none" for e in events):
        events[int(rng.integers(0, len(events)))] = "enter"
    fast_rate = cfg.fast_motion * t_len / 20.0
    fast_counts = [int(rng.poisson(fast_rate)) if cfg.fast_motion > 0 else 0 for _ in sides]
    if cfg.fast_motion > 0 and sum(fast_counts) == 0:
        fast_counts[int(rng.integers(0, len(sides)))] = 1

    out = []
    for i, side in enumerate(sides):
        phi = side + rng.uniform(-0.35, 0.35)
        if rng.random() < 0.3:
            phi = -phi  # from the top instead of the bottom
        entry = centre + radius * np.array([np.cos(phi), np.sin(phi)])
        base_angle = phi + np.pi + rng.uniform(-0.2, 0.2)
        t_in, t_out = _ray_to_frame(entry, base_angle, w, h)
        inside = t_out - t_in
        depth_mid = rng.uniform(0.25, 0.35) * inside
        depth_amp = 0.1 * inside
        # Retracting by out_depth takes the joint past the border by more than the tip's reach.
        out_depth = depth_mid + depth_amp + 1.1 * shape.reach + 3.0
        # Smoothstep ramps peak at 1.5 out_depth / duration: aim for ~18 px/frame.
        ramp = float(np.clip(1.5 * out_depth / (_ENTER_SPEED * cfg.px), 0.0, 0.4 * t_len))
        ramp = max(ramp, min(2.0, 0.4 * t_len))
        enter = leave = None
        if cfg.enter_exit:
            if events[i] in ("enter", "both"):
                enter = (float(rng.uniform(0.0, 0.3) * t_len - 0.3 * ramp), ramp)
            if events[i] in ("leave", "both"):
                leave = (float(rng.uniform(0.6, 0.85) * t_len - 0.7 * ramp), ramp)
                if enter is not None:
                    leave = (max(leave[0], enter[0] + enter[1] + 1.0), ramp)
        fast = []
        for _ in range(fast_counts[i]):
            dur = float(rng.uniform(3.0, 5.0))
            t0 = float(rng.uniform(0.0, max(t_len - 1 - dur, 0.0) + 1e-6))
            speed = cfg.fast_speed * cfg.px * rng.uniform(0.8, 1.2)
            amp = speed * dur / np.pi  # sin^2 pulse: peak speed pi A / dur
            mix = rng.uniform(0, 0.5 * np.pi)
            lever = t_in + depth_mid + shape.reach
            fast.append(
                (
                    t0,
                    dur,
                    float(amp * np.cos(mix) * rng.choice([-1.0, 1.0])),
                    float(amp * np.sin(mix) / lever * rng.choice([-1.0, 1.0])),
                )
            )
        out.append(
            InstrumentTrajectory(
                entry=entry,
                base_angle=float(base_angle),
                border=t_in,
                depth_mid=depth_mid,
                depth_wave=Wave.random(rng, depth_amp, 30.0, 80.0),
                angle_wave=Wave.random(rng, 0.15, 40.0, 100.0),
                scale_wave=Wave.random(rng, 0.07, 30.0, 90.0),
                wrist_wave=Wave.random(rng, 0.35, 20.0, 50.0),
                jaw_max=float(rng.uniform(0.6, 0.9)),
                jaw_period=float(rng.uniform(10.0, 24.0)),
                jaw_phase=float(rng.uniform(0, 2 * np.pi)),
                time_scale=cfg.tool_speed,
                fast=tuple(fast),
                enter=enter,
                leave=leave,
                out_depth=out_depth,
            )
        )
    return out


def _crossing_frame(positions: np.ndarray, width: int, height: int, margin: float) -> int:
    """The frame, nearest the middle of the scene, at which ``positions`` [T, 2] lie inside
    the frame by ``margin``; without such a frame, the one nearest the frame centre."""
    t_len = len(positions)
    x, y = positions[:, 0], positions[:, 1]
    inside = (x >= margin) & (x <= width - 1 - margin) & (y >= margin) & (y <= height - 1 - margin)
    if inside.any():
        frames = np.flatnonzero(inside)
        return int(frames[np.argmin(np.abs(frames - 0.5 * (t_len - 1)))])
    centre = np.array([(width - 1) / 2, (height - 1) / 2])
    return int(np.argmin(np.linalg.norm(positions - centre, axis=1)))


def _force_crossing(
    cfg: SceneConfig,
    tools: list[InstrumentTrajectory],
    depth_order: list[int],
    shape: InstrumentShape,
) -> list[InstrumentTrajectory]:
    """Make the front instrument swing across the back one once (``instrument_crossing``).

    At a frame where the back instrument's wrist is well inside the view, the front
    instrument's shaft axis is made to pass through that wrist point, its joint two shaft
    radii beyond it: one out-and-back pulse of insertion and pivot (the mechanism of the fast
    phases), peaking exactly at that frame. The front instrument is drawn over the back one
    (``depth_order``), so the id maps, masks and the occlusion of the back instrument's points
    follow from rendering. Uses no random numbers: the other knobs draw what they drew before.
    """
    front, back = depth_order[-1], depth_order[0]
    t_len = cfg.num_frames
    wrist_local = np.array([0.55 * shape.wrist_length, 0.4 * shape.wrist_half])
    back_pose = tools[back].pose(np.arange(t_len, dtype=np.float64))
    wrist = np.empty((t_len, 2))
    for t in range(t_len):
        pose_t = InstrumentPose(
            joint=back_pose.joint[t],
            angle=back_pose.angle[t],
            scale=back_pose.scale[t],
            wrist=back_pose.wrist[t],
            jaw=back_pose.jaw[t],
        )
        a, b = part_transforms(pose_t, shape)
        wrist[t] = a[1] @ wrist_local + b[1]
    t_cross = _crossing_frame(wrist, cfg.width, cfg.height, 2.0 * shape.half_width)

    tool = tools[front]
    pose = tool.pose(float(t_cross))
    to_wrist = wrist[t_cross] - tool.entry
    angle = float(np.arctan2(to_wrist[1], to_wrist[0]))
    # The joint sits at entry + (border + depth) * direction: compare the distances along it.
    reach_now = float(np.dot(pose.joint - tool.entry, [np.cos(pose.angle), np.sin(pose.angle)]))
    reach_needed = float(np.linalg.norm(to_wrist)) + 2.0 * shape.half_width * float(pose.scale)
    d_depth = reach_needed - reach_now
    d_angle = float((angle - float(pose.angle) + np.pi) % (2 * np.pi) - np.pi)
    # Peak speed of a sin^2 pulse of amplitude A over `dur` frames is pi A / dur.
    lever = tool.border + tool.depth_mid + shape.reach
    travel = abs(d_depth) + abs(d_angle) * lever
    dur = float(np.clip(np.pi * travel / (cfg.fast_speed * cfg.px), 3.0, max(3.0, 0.5 * t_len)))
    crossing = (t_cross - 0.5 * dur, dur, d_depth, d_angle)
    tools = list(tools)
    tools[front] = dataclasses.replace(
        tool,
        fast=(*tool.fast, crossing),
        extra={**tool.extra, "crossing": {"frame": t_cross, "over": back + 1}},
    )
    return tools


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


# --------------------------------------------------------------------------------------------
# The scene


def _pixel_index(xy: np.ndarray) -> np.ndarray:
    """Nearest pixel (column, row) of (x, y) positions; pixel centres are integers."""
    return np.floor(np.asarray(xy) + 0.5).astype(np.int64)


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
        return _pixel_grid(w, h) + self.canonical_offset[t]

    def flow(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact flow from frame i to frame j (any order) and its validity.

        Every pixel of frame i moves with the surface visible there (tissue warp or part
        similarity). Valid where that surface point is inside frame j and visible there, judged
        at its nearest pixel of frame j (same part, or tissue).

        Returns:
            flow float32 [H, W, 2] (dx, dy), valid bool [H, W].
        """
        _, h, w, _ = self.frames.shape
        grid = _pixel_grid(w, h)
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
        idx = _pixel_index(target)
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


def _occlusion(
    xy: np.ndarray, instrument_ids: np.ndarray, owner: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """In-view and occlusion [N, T] from the id map at each point's nearest pixel."""
    t_len, h, w = instrument_ids.shape
    idx = _pixel_index(xy)
    in_view = (idx[..., 0] >= 0) & (idx[..., 0] < w) & (idx[..., 1] >= 0) & (idx[..., 1] < h)
    cx = np.clip(idx[..., 0], 0, w - 1)
    cy = np.clip(idx[..., 1], 0, h - 1)
    seen = instrument_ids[np.arange(t_len)[None, :], cy, cx]
    return in_view, ~in_view | (seen != owner[:, None])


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
    motion = _make_tissue_motion(cfg, rng_tissue)
    canonical_offset, lo, hi = _canonical_offsets(motion, t_len, w, h)
    tissue = _TissueLayer.create(cfg, rng_tex, lo, hi)

    shape = InstrumentShape.for_frame(w, h)
    tools = _make_instruments(cfg, rng_tools, shape)
    depth_order = [int(k) for k in rng_tools.permutation(len(tools))]  # back to front
    if cfg.instrument_crossing and len(tools) == 2:
        tools = _force_crossing(cfg, tools, depth_order, shape)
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
    grid = _pixel_grid(w, h).astype(np.float32)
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
    tool_xy, tool_part = _attach_tool_points(
        rng_points, shape, instrument_ids, part_ids, part_a, part_b
    )
    tool_owner = ((tool_part - 1) // 4 + 1).tolist()
    tool_part = tool_part.tolist()
    tissue_xy = _select_tissue_points(
        cfg, rng_points, motion, tissue, canonical_offset, instrument_ids, specular_mask
    )
    points_xy = np.concatenate([tool_xy, tissue_xy], 0)
    owner = np.array(tool_owner + [0] * len(tissue_xy), np.int8)
    in_view, occluded = _occlusion(points_xy, instrument_ids, owner)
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


def _pixel_grid(width: int, height: int) -> np.ndarray:
    """(x, y) of every pixel centre, float64 [height, width, 2]."""
    return np.stack(np.meshgrid(np.arange(width), np.arange(height)), -1).astype(np.float64)


def _canonical_offsets(
    motion: TissueMotion, t_len: int, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``F_t^{-1}(x) - x`` for every frame (float32 [T, H, W, 2]) and the canonical bounds."""
    grid = _pixel_grid(width, height)
    offsets = np.empty((t_len, height, width, 2), np.float32)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for t in range(t_len):
        u = motion.inverse_grid(t, width, height)
        offsets[t] = u - grid
        # Per-component reductions: numpy's reduce over a short trailing axis is slow.
        lo = np.minimum(lo, [u[..., 0].min(), u[..., 1].min()])
        hi = np.maximum(hi, [u[..., 0].max(), u[..., 1].max()])
    return offsets, lo, hi


@dataclass(frozen=True)
class _TissueLayer:
    """Canonical tissue maps and the per-frame light: renders the tissue seen in a frame."""

    albedo: np.ndarray  # float32 [Hc, Wc, 3]
    reliefs: list[np.ndarray] | None  # smoothed reliefs for the speculars (None: no speculars)
    wetness: np.ndarray  # float32 [Hc, Wc] glossiness
    origin: np.ndarray  # canonical (x, y) of texture pixel (0, 0)
    light: tuple[Wave, Wave]  # slope of the mirror direction over time
    light0: np.ndarray  # [2] its mean
    size: float  # texture feature size, px

    @classmethod
    def create(
        cls, cfg: SceneConfig, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray
    ) -> _TissueLayer:
        pad = 4
        origin = np.floor(lo) - pad
        tex_w, tex_h = (int(v) for v in np.ceil(hi) - origin + pad + 1)
        # Feature sizes follow the frame, not the canonical extent (which grows with drift).
        size = _TEXTURE_SCALE * max(cfg.width, cfg.height)
        albedo, relief = tissue_texture(rng, tex_h, tex_w, size)
        wet = 0.15 + 0.5 * fractal_noise(rng, tex_h, tex_w, 0.08 * size, 3)
        light = (Wave.random(rng, 0.12, 30.0, 80.0), Wave.random(rng, 0.12, 30.0, 80.0))
        return cls(
            albedo=albedo,
            reliefs=specular_reliefs(relief, size) if cfg.specular else None,
            wetness=np.clip(wet, 0, 1),
            origin=origin,
            light=light,
            light0=rng.uniform(-0.15, 0.15, 2),
            size=size,
        )

    def sample(self, image: np.ndarray, canonical: np.ndarray) -> np.ndarray:
        """Bilinear sample of a canonical map at canonical positions float32 [H, W, 2]."""
        map_x = canonical[..., 0] - np.float32(self.origin[0])
        map_y = canonical[..., 1] - np.float32(self.origin[1])
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    def render(self, t: int, canonical: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tissue colour float32 [H, W, 3] with highlights, and the highlights [H, W]."""
        rgb = self.sample(self.albedo, canonical)
        if self.reliefs is None:
            return rgb, np.zeros(rgb.shape[:2], np.float32)
        light = self.light0 + np.array([self.light[0](t), self.light[1](t)])
        spec = specular_highlights(
            [self.sample(r, canonical) for r in self.reliefs],
            self.sample(self.wetness, canonical),
            light,
            self.size,
        )
        rgb += spec[..., None] * (255.0 - rgb)
        return rgb, spec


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


def _attach_tool_points(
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
                _, hidden = _occlusion(xy[None], instrument_ids, np.array([k + 1]))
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


def _select_tissue_points(
    cfg: SceneConfig,
    rng: np.random.Generator,
    motion: TissueMotion,
    tissue: _TissueLayer,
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
    grid = _pixel_grid(w, h).astype(np.float32)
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
                ix = _pixel_index(corners[order])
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
