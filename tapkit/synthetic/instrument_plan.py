"""Where a scene's instruments go: trocars, enter/leave events, fast phases and the crossing.

:func:`plan_instruments` draws one :class:`~tapkit.synthetic.instrument.InstrumentTrajectory`
per grasper from the config's knobs; :func:`force_crossing` then bends the front one's path so
that it swings over the back one once (``instrument_crossing``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tapkit.synthetic.instrument import (
    InstrumentPose,
    InstrumentShape,
    InstrumentTrajectory,
    Wave,
    part_transforms,
)
from tapkit.synthetic.scene_config import SceneConfig

__all__ = ["force_crossing", "plan_instruments"]

_ENTER_SPEED = 18.0  # peak speed of an instrument entering or leaving, px/frame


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


def plan_instruments(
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


def force_crossing(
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
