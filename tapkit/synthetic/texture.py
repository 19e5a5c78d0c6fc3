"""Tissue appearance: canonical albedo and relief, moist speculars, vignetting, smoke.

Everything here is a pure function of a ``numpy.random.Generator`` and sizes. The canonical
images (albedo, relief) live in tissue coordinates and are sampled through the tissue warp;
speculars, vignetting and smoke are computed in frame coordinates, because real highlights
depend on the light attached to the endoscope and slide over the moving tissue.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "fractal_noise",
    "smoke_layer",
    "specular_highlights",
    "specular_reliefs",
    "tissue_texture",
    "vessel_map",
    "vignette",
]

# Tissue palette (RGB, 0..255): deep red in folds, red-pink mucosa, pale pink, yellowish fat.
_DEEP = np.array([150.0, 38.0, 46.0], np.float32)
_RED = np.array([204.0, 84.0, 84.0], np.float32)
_PINK = np.array([232.0, 150.0, 144.0], np.float32)
_FAT = np.array([236.0, 196.0, 156.0], np.float32)
_VESSEL = np.array([176.0, 22.0, 36.0], np.float32)
_CAPILLARY = np.array([212.0, 52.0, 58.0], np.float32)


def _value_noise(rng: np.random.Generator, height: int, width: int, cell: float) -> np.ndarray:
    """One octave of smooth value noise with feature size ``cell`` px, values about N(0, 1)."""
    cell = max(float(cell), 1.0)
    gh, gw = int(np.ceil(height / cell)) + 4, int(np.ceil(width / cell)) + 4
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(
        grid, (int(round(gw * cell)), int(round(gh * cell))), interpolation=cv2.INTER_CUBIC
    )
    oy = int(rng.integers(0, max(1, big.shape[0] - height - int(cell)) + 1))
    ox = int(rng.integers(0, max(1, big.shape[1] - width - int(cell)) + 1))
    return big[oy : oy + height, ox : ox + width]


def fractal_noise(
    rng: np.random.Generator,
    height: int,
    width: int,
    cell: float,
    octaves: int = 4,
    persistence: float = 0.5,
) -> np.ndarray:
    """Multi-octave value noise normalised to zero mean and unit std.

    Args:
        rng: random source.
        height: output rows.
        width: output columns.
        cell: feature size of the coarsest octave, px.
        octaves: number of octaves; each halves the feature size.
        persistence: amplitude ratio between consecutive octaves.

    Returns:
        float32 [height, width].
    """
    out = np.zeros((height, width), np.float32)
    amp = 1.0
    for octave in range(octaves):
        out += amp * _value_noise(rng, height, width, cell / 2**octave)
        amp *= persistence
    out -= out.mean()
    out /= out.std() + 1e-6
    return out


def vessel_map(
    rng: np.random.Generator,
    height: int,
    width: int,
    num_trees: int,
    trunk_width: float,
    step: float | None = None,
) -> np.ndarray:
    """Branching vessels drawn as random walks that split and thin out.

    Args:
        rng: random source.
        height: output rows.
        width: output columns.
        num_trees: number of vessel trees (trunks).
        trunk_width: trunk thickness, px.
        step: length of one random-walk segment, px (default 1.2 % of the larger side).

    Returns:
        float32 [height, width] opacity in [0, 1].
    """
    canvas = np.zeros((height, width), np.uint8)
    step = max(2.0, step or 0.012 * max(height, width))
    shift = 4  # cv2 sub-pixel bits, so thin vessels are smooth
    scale = float(1 << shift)
    stack = []
    for _ in range(num_trees):
        # Trunks start just outside the canvas and head inwards: no visible blunt start.
        side = int(rng.integers(0, 4))
        along = rng.uniform(0.1, 0.9)
        x, y = [
            (along * width, -5.0),
            (width + 5.0, along * height),
            (along * width, height + 5.0),
            (-5.0, along * height),
        ][side]
        inward = [0.5 * np.pi, np.pi, 1.5 * np.pi, 0.0][side] + rng.uniform(-0.6, 0.6)
        stack.append((x, y, inward, trunk_width, 0))
    max_depth = 5
    while stack:
        x, y, angle, thick, depth = stack.pop()
        length = int(rng.integers(30, 70) / (1 + 0.6 * depth))
        curl = rng.normal(0, 0.05)
        taper = 0.45 ** (1.0 / length)  # vessels thin out towards their end
        for _ in range(length):
            angle += curl + rng.normal(0, 0.22)
            nx, ny = x + step * np.cos(angle), y + step * np.sin(angle)
            value = int(255 * min(1.0, 0.25 + 0.75 * thick / trunk_width))
            cv2.line(
                canvas,
                (int(x * scale), int(y * scale)),
                (int(nx * scale), int(ny * scale)),
                value,
                max(1, int(round(thick))),
                cv2.LINE_AA,
                shift,
            )
            x, y = nx, ny
            thick *= taper
            if not (-20 < x < width + 20 and -20 < y < height + 20):
                break
            if depth < max_depth and rng.random() < 0.09:
                side_sign = rng.choice([-1.0, 1.0])
                branch_angle = angle + side_sign * rng.uniform(0.5, 1.2)
                stack.append((x, y, branch_angle, max(0.7, thick * 0.6), depth + 1))
    out = canvas.astype(np.float32) / 255.0
    return cv2.GaussianBlur(out, (0, 0), 0.6)


def tissue_texture(
    rng: np.random.Generator, height: int, width: int, feature_size: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Canonical tissue: albedo with vessels and fat, and a relief used for shading and speculars.

    Feature sizes are relative to ``feature_size`` so small test scenes look alike.

    Args:
        rng: random source.
        height: canonical rows.
        width: canonical columns.
        feature_size: reference length of the features, px (default ``max(height, width)``).

    Returns:
        albedo float32 [height, width, 3] RGB in 0..255 (diffuse shading baked in), and
        relief float32 [height, width] (arbitrary units, about unit std, smooth).
    """
    size = float(feature_size or max(height, width))
    # Relief: rounded lobes separated by creases (the zero set of a smooth noise), plus ripples.
    lobes = fractal_noise(rng, height, width, 0.4 * size, octaves=2, persistence=0.4)
    divide = fractal_noise(rng, height, width, 0.3 * size, octaves=2, persistence=0.35)
    crease = np.exp(-((divide / 0.12) ** 2))
    groove = 1.0 - np.exp(-((divide / 0.45) ** 2))  # 0 on the crease, 1 inside a lobe
    relief = 0.6 * lobes + 1.2 * groove + 0.25 * fractal_noise(rng, height, width, 0.06 * size, 2)
    relief = (relief - relief.mean()) / (relief.std() + 1e-6)

    tone = fractal_noise(rng, height, width, 0.22 * size, octaves=3)
    fat = fractal_noise(rng, height, width, 0.3 * size, octaves=2)
    fine = fractal_noise(rng, height, width, max(4.0, 0.025 * size), octaves=3, persistence=0.6)
    mottle = fractal_noise(rng, height, width, max(3.0, 0.012 * size), octaves=2)

    t = np.clip(0.5 + 0.3 * tone, 0.0, 1.0)[..., None]
    albedo = (1 - t) * _RED + t * _PINK
    fat_w = np.clip((fat - 1.3) * 1.2, 0.0, 0.7)[..., None]
    albedo = (1 - fat_w) * albedo + fat_w * _FAT
    dark = np.clip(0.8 * crease + 0.3 * (1 - groove), 0.0, 1.0)[..., None]
    albedo = (1 - 0.7 * dark) * albedo + 0.7 * dark * _DEEP

    cover = height * width / size**2  # more trees on a larger canvas
    step = 0.012 * size
    capillaries = vessel_map(rng, height, width, int((3 + size / 80) * cover), 2.0, step)
    vessels = vessel_map(rng, height, width, int((4 + size / 100) * cover), 0.009 * size, step)
    cap_a = (0.5 * capillaries)[..., None]
    albedo = (1 - cap_a) * albedo + cap_a * _CAPILLARY
    ves_a = (0.8 * vessels)[..., None]
    albedo = (1 - ves_a) * albedo + ves_a * _VESSEL

    # Fine mucosal texture makes tissue points trackable; brighter spots are paler (less blood),
    # so it varies most in green and blue.
    albedo += (0.7 * fine + 0.3 * mottle)[..., None] * np.array([6.0, 11.0, 10.0], np.float32)
    # Lambertian shading of the relief, light along the optical axis (the endoscope carries it).
    gy, gx = np.gradient(relief * (0.06 * size))
    shade = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
    albedo *= (0.6 + 0.4 * shade * (0.85 + 0.15 * np.tanh(relief)))[..., None]
    return np.clip(albedo, 0, 255).astype(np.float32), relief.astype(np.float32)


# (blur sigma as a fraction of the canonical size, slope tolerance, gain) of the two highlight
# scales: broad glossy patches on smooth lobes, then small glints on the ripples.
_SPECULAR_SCALES = ((0.028, 0.03, 1.0), (0.006, 0.004, 0.8))


def specular_reliefs(relief: np.ndarray, feature_size: float) -> list[np.ndarray]:
    """The canonical relief smoothed at each highlight scale (blurred once, warped per frame)."""
    size = feature_size
    return [
        cv2.GaussianBlur(relief, (0, 0), max(0.8, sigma * size)) for sigma, _, _ in _SPECULAR_SCALES
    ]


def specular_highlights(
    reliefs_frame: list[np.ndarray],
    wetness_frame: np.ndarray,
    light: np.ndarray,
    feature_size: float,
) -> np.ndarray:
    """Moist specular highlights where the surface slope mirrors the light into the camera.

    The reliefs and wetness are canonical maps already warped into the frame, so highlights
    follow the tissue shape, while ``light`` (which moves with the endoscope) makes them slide
    over the tissue, as real speculars do.

    Args:
        reliefs_frame: float32 [H, W] per scale, ``specular_reliefs`` sampled in the frame.
        wetness_frame: float32 [H, W] in [0, 1], how glossy each surface point is.
        light: float [2] slope (d relief/dx, d relief/dy) that reflects the light to the camera.
        feature_size: the ``tissue_texture`` feature size, which scales the relief slopes.

    Returns:
        float32 [H, W] highlight intensity in [0, 1].
    """
    k = 0.06 * feature_size / 8.0  # Sobel 3x3 sums 8 differences; match the albedo shading
    spec = np.zeros_like(wetness_frame)
    for smooth, (_, tol, gain) in zip(reliefs_frame, _SPECULAR_SCALES):
        gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3) * k - light[0]
        gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3) * k - light[1]
        spec = np.maximum(spec, gain * np.exp(-(gx * gx + gy * gy) / tol))
    return np.clip(spec * wetness_frame * 1.6, 0.0, 1.0) ** 1.5


def vignette(height: int, width: int, strength: float) -> np.ndarray:
    """Endoscope vignetting: a smooth radial fall-off, 1 at the centre.

    Args:
        height: rows.
        width: columns.
        strength: darkening at the corners (0 none, 1 black corners).

    Returns:
        float32 [height, width] multiplicative gain.
    """
    ys = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / (0.5 * height)
    xs = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / (0.5 * width)
    r2 = (
        xs[None, :] ** 2 * (width / max(height, width)) ** 2
        + ys[:, None] ** 2 * (height / max(height, width)) ** 2
    )
    r2 = r2 / r2.max()
    return (1.0 - strength * r2**1.3).astype(np.float32)


def smoke_layer(
    rng: np.random.Generator, num_frames: int, height: int, width: int, opacity: float
) -> np.ndarray:
    """Semi-transparent cautery haze that drifts and swells over time.

    Args:
        rng: random source.
        num_frames: T.
        height: rows.
        width: columns.
        opacity: peak haze opacity in [0, 1].

    Returns:
        float32 [T, height, width] haze opacity.
    """
    pad = int(0.5 * max(height, width))
    field = fractal_noise(rng, height + 2 * pad, width + 2 * pad, 0.4 * max(height, width), 3)
    field = np.clip(0.5 + 0.4 * field, 0.0, 1.0)
    vx, vy = rng.uniform(-1, 1, 2) * 0.01 * max(height, width)
    centre = rng.uniform(0.3, 0.7) * num_frames
    spread = max(2.0, 0.35 * num_frames)
    out = np.empty((num_frames, height, width), np.float32)
    for t in range(num_frames):
        ox = int(np.clip(pad + vx * (t - centre), 0, 2 * pad))
        oy = int(np.clip(pad + vy * (t - centre), 0, 2 * pad))
        envelope = np.exp(-0.5 * ((t - centre) / spread) ** 2)
        out[t] = opacity * envelope * field[oy : oy + height, ox : ox + width]
    return out
