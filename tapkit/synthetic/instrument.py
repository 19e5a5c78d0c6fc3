"""Articulated laparoscopic instruments: geometry, smooth trajectories and rendering.

An instrument is four rigid parts, each a 2-D similarity of the frame (rotation, uniform scale
for depth, translation), so the motion of every instrument pixel is known exactly:

- ``shaft``: a metal cylinder from the trocar (outside the view) to the wrist joint;
- ``wrist``: a clevis that bends by ``wrist`` radians about the wrist joint;
- ``jaw_a`` / ``jaw_b``: two half-ellipse jaws on the clevis pivot that open by ``jaw`` radians.

Local coordinates of a part are pixels at scale 1 with ``+x`` along the part towards the tip.
The shaft frame has its origin at the wrist joint; the jaw frames at the clevis pivot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "PART_NAMES",
    "InstrumentPose",
    "InstrumentShape",
    "InstrumentTrajectory",
    "Wave",
    "part_transforms",
    "render_instrument",
]

PART_NAMES = ("shaft", "wrist", "jaw_a", "jaw_b")
SHAFT, WRIST, JAW_A, JAW_B = range(4)
# Back-to-front order of the parts inside one instrument: the clevis hides the jaw roots.
_DRAW_ORDER = (SHAFT, JAW_A, JAW_B, WRIST)


@dataclass(frozen=True)
class InstrumentShape:
    """Sizes of one instrument, px at scale 1."""

    half_width: float  # shaft radius
    wrist_length: float  # wrist joint to jaw pivot
    wrist_half: float  # clevis half-width (also the joint disc radius)
    pin_radius: float  # pivot pin disc drawn over the jaw roots
    jaw_length: float  # pivot to jaw tip
    jaw_half: float  # half-width of the closed jaw pair at the pivot

    @classmethod
    def for_frame(cls, width: int, height: int) -> InstrumentShape:
        """Proportions of a da Vinci-like grasper for a frame of the given size."""
        w = max(0.045 * max(width, height), 5.0)
        return cls(
            half_width=w,
            wrist_length=1.5 * w,
            wrist_half=0.82 * w,
            pin_radius=0.45 * w,
            jaw_length=2.4 * w,
            jaw_half=0.8 * w,
        )

    @property
    def reach(self) -> float:
        """Distance from the wrist joint to the farthest point of the tip."""
        return self.wrist_length + self.jaw_length + self.wrist_half


@dataclass(frozen=True)
class Wave:
    """A smooth random signal: a sum of sines, evaluable at any (sub-frame) time."""

    periods: np.ndarray  # [K] frames
    phases: np.ndarray  # [K] rad
    weights: np.ndarray  # [K], sum of |weights| is the peak amplitude bound

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        amplitude: float,
        min_period: float,
        max_period: float,
        terms: int = 3,
    ) -> Wave:
        """Random wave whose absolute value never exceeds ``amplitude``."""
        weights = rng.uniform(0.3, 1.0, terms) * rng.choice([-1.0, 1.0], terms)
        weights *= amplitude / np.abs(weights).sum()
        return cls(
            periods=rng.uniform(min_period, max_period, terms),
            phases=rng.uniform(0, 2 * np.pi, terms),
            weights=weights,
        )

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, np.float64)[..., None]
        return (self.weights * np.sin(2 * np.pi * t / self.periods + self.phases)).sum(-1)


@dataclass(frozen=True)
class InstrumentPose:
    """Pose parameters at one or many times (arrays broadcast over time)."""

    joint: np.ndarray  # [..., 2] wrist joint (x, y) in the frame
    angle: np.ndarray  # [...] shaft direction, rad (x right, y down)
    scale: np.ndarray  # [...] apparent size (depth)
    wrist: np.ndarray  # [...] wrist bend relative to the shaft, rad
    jaw: np.ndarray  # [...] jaw opening, rad (0 closed)


def _bump(s: np.ndarray) -> np.ndarray:
    """C1 pulse on [0, 1]: sin^2(pi s), zero outside."""
    return np.where((s > 0) & (s < 1), np.sin(np.pi * np.clip(s, 0, 1)) ** 2, 0.0)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s)


@dataclass(frozen=True)
class InstrumentTrajectory:
    """Smooth motion of one instrument about its trocar (entry point outside the view).

    The wrist joint sits at ``entry + (border + depth(t)) * (cos angle, sin angle)``: the shaft
    pivots about the entry point and slides along its axis. Fast phases are short out-and-back
    pulses of insertion and rotation; entering and leaving are smooth ramps of the insertion.
    """

    entry: np.ndarray  # [2] trocar (x, y), outside the frame
    base_angle: float  # shaft direction at rest, rad
    border: float  # entry-to-frame-border distance along base_angle, px
    depth_mid: float  # mean joint depth past the border, px
    depth_wave: Wave  # slow insertion
    angle_wave: Wave  # slow pivoting about the trocar, rad
    scale_wave: Wave  # slow depth change, relative
    wrist_wave: Wave  # wrist bend, rad
    jaw_max: float  # widest jaw opening, rad
    jaw_period: float  # open/close period, frames
    jaw_phase: float  # rad
    time_scale: float  # tool_speed: multiplies the time of the slow waves
    fast: tuple[tuple[float, float, float, float], ...] = ()  # (t0, dur, d_depth, d_angle)
    enter: tuple[float, float] | None = None  # (t_start, duration) of the entering ramp
    leave: tuple[float, float] | None = None  # (t_start, duration) of the leaving ramp
    out_depth: float = 0.0  # retraction that takes the whole instrument out of the view, px
    extra: dict = field(default_factory=dict)  # free-form description (for debugging)

    def pose(self, t: np.ndarray | float) -> InstrumentPose:
        """Pose at frame time(s) ``t`` (float; sub-frame times for motion blur)."""
        t = np.asarray(t, np.float64)
        ts = t * self.time_scale
        depth = self.depth_mid + self.depth_wave(ts)
        angle = self.base_angle + self.angle_wave(ts)
        for t0, dur, d_depth, d_angle in self.fast:
            pulse = _bump((t - t0) / dur)
            depth = depth + d_depth * pulse
            angle = angle + d_angle * pulse
        if self.enter is not None:
            depth = depth - self.out_depth * (1 - _smoothstep((t - self.enter[0]) / self.enter[1]))
        if self.leave is not None:
            depth = depth - self.out_depth * _smoothstep((t - self.leave[0]) / self.leave[1])
        direction = np.stack([np.cos(angle), np.sin(angle)], -1)
        joint = self.entry + (self.border + depth)[..., None] * direction
        jaw = self.jaw_max * (0.5 + 0.5 * np.sin(2 * np.pi * ts / self.jaw_period + self.jaw_phase))
        return InstrumentPose(
            joint=joint,
            angle=angle,
            scale=1.0 + self.scale_wave(ts),
            wrist=self.wrist_wave(ts),
            jaw=jaw,
        )


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def part_transforms(pose: InstrumentPose, shape: InstrumentShape) -> tuple[np.ndarray, np.ndarray]:
    """Local-to-frame similarities of the four parts at a single time.

    Args:
        pose: pose at one time (scalar fields).
        shape: instrument sizes.

    Returns:
        A float64 [4, 2, 2] and b float64 [4, 2] with ``x_frame = A[p] @ x_local + b[p]``, parts
        in ``PART_NAMES`` order.
    """
    s = float(pose.scale)
    joint = np.asarray(pose.joint, np.float64)
    r_shaft = s * _rotation(float(pose.angle))
    r_wrist = s * _rotation(float(pose.angle + pose.wrist))
    pivot = joint + r_wrist @ np.array([shape.wrist_length, 0.0])
    half = 0.5 * float(pose.jaw)
    a = np.stack(
        [
            r_shaft,
            r_wrist,
            s * _rotation(float(pose.angle + pose.wrist) + half),
            s * _rotation(float(pose.angle + pose.wrist) - half),
        ]
    )
    b = np.stack([joint, joint, pivot, pivot])
    return a, b


# Metal colours (RGB): brushed steel shaft, polished clevis, satin jaws.
_STEEL = np.array([150.0, 153.0, 160.0], np.float32)
_CHROME = np.array([196.0, 196.0, 202.0], np.float32)
_JAW = np.array([172.0, 172.0, 178.0], np.float32)
_DARK = np.array([46.0, 46.0, 52.0], np.float32)


def _part_sd(part: int, u: np.ndarray, v: np.ndarray, shape: InstrumentShape) -> np.ndarray:
    """Signed distance of a part in its local frame, scale-1 px, negative inside."""
    w = shape.half_width
    if part == SHAFT:
        return np.maximum(np.abs(v) - w, u)
    if part == WRIST:
        rect = np.maximum(np.maximum(np.abs(v) - shape.wrist_half, -u), u - shape.wrist_length)
        joint_disc = np.sqrt(u * u + v * v) - shape.wrist_half
        du = u - shape.wrist_length
        pin_disc = np.sqrt(du * du + v * v) - shape.pin_radius
        return np.minimum(np.minimum(rect, joint_disc), pin_disc)
    # Jaws: half-ellipses on either side of the jaw axis (together the closed tip).
    side = v if part == JAW_A else -v
    lj, hj = shape.jaw_length, shape.jaw_half
    ell = (np.sqrt((u / lj) ** 2 + (v / hj) ** 2) - 1.0) * hj
    return np.maximum(np.maximum(ell, -side), -u - 0.4 * w)


def _part_colour(part: int, u: np.ndarray, v: np.ndarray, shape: InstrumentShape) -> np.ndarray:
    """RGB [..., 3] of a part at local positions (only evaluated where the part covers)."""
    w = shape.half_width
    if part == SHAFT:
        nb = np.clip(v / w, -1, 1)
        diffuse = np.sqrt(1 - nb * nb)
        streak = np.exp(-(((nb + 0.35) / 0.16) ** 2))
        col = _STEEL * (0.3 + 0.7 * diffuse)[..., None] + (95.0 * streak)[..., None]
        # Dark insulating rings and a screw head near the wrist give the shaft trackable texture.
        ring = ((u > -1.55 * w) & (u < -1.15 * w)) | ((u > -3.3 * w) & (u < -3.1 * w))
        screw = (u + 2.0 * w) ** 2 + (v - 0.1 * w) ** 2 < (0.22 * w) ** 2
        dark = _DARK * (0.5 + 0.5 * diffuse)[..., None] + 25.0
        return np.where((ring | screw)[..., None], dark, col)
    if part == WRIST:
        wh = shape.wrist_half
        nb = np.clip(v / wh, -1, 1)
        diffuse = np.sqrt(1 - nb * nb)
        shine = 70.0 * np.exp(-(((nb - 0.3) / 0.2) ** 2))
        col = _CHROME * (0.35 + 0.65 * diffuse)[..., None] + shine[..., None]
        r_joint = np.sqrt(u * u + v * v)
        groove = (np.abs(u - 0.55 * shape.wrist_length) < 0.07 * w) | (
            np.abs(r_joint - 0.5 * wh) < 0.08 * w
        )
        du = u - shape.wrist_length
        pin_r = np.sqrt(du * du + v * v)
        pin = (pin_r < 0.7 * shape.pin_radius) & (pin_r > 0.35 * shape.pin_radius)
        return np.where((groove | pin)[..., None], _DARK + 20.0, col)
    side = v if part == JAW_A else -v
    lj, hj = shape.jaw_length, shape.jaw_half
    nb = np.clip(side / hj, 0, 1)
    col = _JAW * (0.45 + 0.55 * np.sqrt(1 - nb * nb) * (0.75 + 0.25 * (1 - nb)))[..., None]
    # Serrated inner edge.
    teeth = (side < 0.28 * hj) & (np.sin(2 * np.pi * u / (0.32 * w)) > 0.2) & (u > 0.2 * lj)
    return np.where(teeth[..., None], _DARK + 30.0, col)


def _local_extent(part: int, shape: InstrumentShape, shaft_length: float) -> np.ndarray:
    """Corners [4, 2] of a local rectangle that contains the part."""
    w = shape.half_width
    if part == SHAFT:
        lo, hi = (-shaft_length, -w), (0.0, w)
    elif part == WRIST:
        wh = shape.wrist_half
        lo, hi = (-wh, -wh), (shape.wrist_length + shape.pin_radius, wh)
    else:
        lo, hi = (-0.4 * w, -shape.jaw_half), (shape.jaw_length, shape.jaw_half)
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])


def render_instrument(
    a: np.ndarray,
    b: np.ndarray,
    shape: InstrumentShape,
    width: int,
    height: int,
    shaft_length: float,
) -> tuple[tuple[int, int, int, int], np.ndarray, np.ndarray, np.ndarray] | None:
    """Anti-aliased render of one instrument.

    Args:
        a: float64 [4, 2, 2] part similarities (from ``part_transforms``).
        b: float64 [4, 2] part translations.
        shape: instrument sizes.
        width: frame columns.
        height: frame rows.
        shaft_length: visible shaft length behind the wrist joint to draw, scale-1 px.

    Returns:
        None if the instrument misses the frame, else the pixel box (x0, x1, y0, y1) and, over
        that box, premultiplied colour float32 [h, w, 3], coverage float32 [h, w] in [0, 1], and
        the front-most part index int8 [h, w] with coverage >= 0.5 (-1 where none).
    """
    boxes = []
    for part in range(4):
        corners = _local_extent(part, shape, shaft_length) @ a[part].T + b[part]
        x0 = max(int(np.floor(corners[:, 0].min())) - 1, 0)
        x1 = min(int(np.ceil(corners[:, 0].max())) + 2, width)
        y0 = max(int(np.floor(corners[:, 1].min())) - 1, 0)
        y1 = min(int(np.ceil(corners[:, 1].max())) + 2, height)
        boxes.append((x0, x1, y0, y1))
    live = [bx for bx in boxes if bx[0] < bx[1] and bx[2] < bx[3]]
    if not live:
        return None
    box = (
        min(bx[0] for bx in live),
        max(bx[1] for bx in live),
        min(bx[2] for bx in live),
        max(bx[3] for bx in live),
    )
    bw, bh = box[1] - box[0], box[3] - box[2]
    colour = np.zeros((bh, bw, 3), np.float32)
    alpha = np.zeros((bh, bw), np.float32)
    part_index = np.full((bh, bw), -1, np.int8)
    for part in _DRAW_ORDER:
        x0, x1, y0, y1 = boxes[part]
        if x0 >= x1 or y0 >= y1:
            continue
        inv = np.linalg.inv(a[part])
        dx = (np.arange(x0, x1) - b[part, 0])[None, :]
        dy = (np.arange(y0, y1) - b[part, 1])[:, None]
        u = (inv[0, 0] * dx + inv[0, 1] * dy).astype(np.float32)
        v = (inv[1, 0] * dx + inv[1, 1] * dy).astype(np.float32)
        sd = _part_sd(part, u, v, shape)
        scale = float(np.sqrt(abs(np.linalg.det(a[part]))))
        cov = np.clip(0.5 - sd * scale, 0.0, 1.0)
        hit = cov > 0
        if not hit.any():
            continue
        sub = (slice(y0 - box[2], y1 - box[2]), slice(x0 - box[0], x1 - box[0]))
        c = cov[hit][:, None]
        col_box = colour[sub]
        col_box[hit] = col_box[hit] * (1 - c) + _part_colour(part, u[hit], v[hit], shape) * c
        alpha_box = alpha[sub]
        alpha_box[hit] = alpha_box[hit] * (1 - c[:, 0]) + c[:, 0]
        part_index[sub][sd <= 0] = part
    return box, colour, alpha, part_index
