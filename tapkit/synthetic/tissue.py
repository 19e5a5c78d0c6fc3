"""Tissue of a synthetic scene: the analytic warp ``F_t`` and the textured layer it carries.

``x = F_t(u) = s_t R_t (u + D_t(u) - c) + c + b_t`` maps canonical tissue coordinates ``u`` to
frame ``t`` (camera drift ``b_t``, roll ``R_t`` and zoom ``s_t`` about the frame centre ``c``;
``D_t`` a few low-frequency travelling-wave fields and a breathing bump). :class:`TissueMotion`
evaluates it and inverts it on the pixel grid by Newton's method; :class:`TissueLayer` holds the
canonical albedo, reliefs and wetness and renders the tissue a frame sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tapkit.data.grid import pixel_grid, point_grid
from tapkit.synthetic.instrument import Wave
from tapkit.synthetic.scene_config import SceneConfig
from tapkit.synthetic.texture import (
    fractal_noise,
    specular_highlights,
    specular_reliefs,
    tissue_texture,
)

__all__ = ["TissueLayer", "TissueMotion", "canonical_offsets", "make_tissue_motion"]

_TEXTURE_SCALE = 1.25  # tissue feature size relative to max(W, H)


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
        coarse = point_grid(cx, cy)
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
        grid = pixel_grid(height, width, dtype=np.float64)
        ux = grid[..., 0] + full[..., 0]
        uy = grid[..., 1] + full[..., 1]
        vx, vy = self._undeformed(t, grid)
        ux, uy = self._newton(t, vx, vy, ux, uy, tol, 30)
        return np.stack([ux, uy], -1)


def make_tissue_motion(cfg: SceneConfig, rng: np.random.Generator) -> TissueMotion:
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


def canonical_offsets(
    motion: TissueMotion, t_len: int, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``F_t^{-1}(x) - x`` for every frame (float32 [T, H, W, 2]) and the canonical bounds."""
    grid = pixel_grid(height, width, dtype=np.float64)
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
class TissueLayer:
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
    ) -> TissueLayer:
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
