"""Articulating parts: points on an instrument carried by its motion and their part's flow.

One similarity per instrument (:mod:`tapkit.tools.motion`) carries a jaw or a wrist point with
the shaft, so the articulation (a wrist that bends, jaws that open) stays in the track as
error. Here a point is carried, frame pair by frame pair, by the instance's step composed
with a local articulation: the residual flow (the flow minus the instance's step) of the part
around the point, i.e. the instance mask's pixels within ``part_radius_px`` of where the point
is. That step is taken only where the part's flow is reliable and says something:

- enough forward-backward consistent samples of the part (``part_min_samples``), whose
  residuals agree (a median absolute deviation within ``part_max_spread_px``: one rigid part,
  not a mix of a jaw and the tissue or the other jaw) -- blur and the tool's edge fail this;
- the instance's own step came from the flow (:data:`~tapkit.tools.motion.FLOW`; unless
  ``part_needs_flow_step`` is off): when the outline had to be used, the flow inside the mask
  was found wrong for the instrument as a whole, and is not trusted for a piece of it either
  (without this check, tools AJ on four synthetic clips was 5.7, against 24.1 without parts);
- a median residual of at most ``part_max_step_px``: a joint turns a few px per frame at
  most, and a larger residual that still agrees is the flow wrong over the part (seen on the
  synthetic suite as 12 px coherent residuals on a shaft while the instance's fit was right).

Elsewhere the point takes the instance's step, so the articulation reached so far is held
(the part moves rigidly with the instrument) -- which is today's behaviour from the query
frame on when the part's flow is never reliable. The same residual also corrects a rigid
(shaft) point where the instance's similarity is off around it; on the synthetic suite that is
as much of the gain as the jaws are, whose DIS flow is itself ~1 px per frame off.
"""

from __future__ import annotations

import cv2
import numpy as np

from tapkit.errors import DataError
from tapkit.tools import similarity as sim
from tapkit.tools.config import ToolMotionConfig
from tapkit.tools.motion import FLOW, ToolMotion


def carry_with_parts(
    motion: ToolMotion,
    instance: int,
    t: int,
    xy: np.ndarray,
    forward: np.ndarray,
    backward: np.ndarray,
    config: ToolMotionConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Move points on an instance at frame t to every frame, part by part.

    Args:
        motion: the clip's :class:`~tapkit.tools.motion.ToolMotion`.
        instance: the instance id; t: the frame of ``xy``; xy: float [N, 2] (x, y).
        forward: float32 [T-1, H, W, 2], flow t -> t+1; backward: float32 [T-1, H, W, 2],
            t+1 -> t (the flows the motion was estimated from).
        config: the estimate's options (``part_*``).

    Returns:
        float32 [N, T, 2] positions (held at ``xy`` where the instance is absent) and bool [T],
        the frames where the instance is present -- as :meth:`ToolMotion.carry`.
    """
    transforms = motion.transforms[instance]
    present = motion.present_at(instance, t, "carry_with_parts")
    if forward.shape[0] != len(transforms) - 1 or forward.shape != backward.shape:
        raise DataError(
            f"carry_with_parts: flows {forward.shape} / {backward.shape} do not fit a clip of "
            f"{len(transforms)} frames",
            hint="pass the adjacent flows the tool motion was estimated from",
        )
    xy = np.asarray(xy, np.float64)
    out = np.repeat(xy[:, None], len(transforms), axis=1)
    parts = _PartMasks(motion.masks[instance], config.erode_px)
    # A point beside the mask (taken as the instrument's within the query radius) is on no
    # part: it is carried by the instance alone, as without parts -- often it is tissue.
    height, width = parts.masks.shape[1:]
    px = np.clip(np.rint(xy).astype(np.int64), 0, [width - 1, height - 1])
    on_part = parts.masks[t][px[:, 1], px[:, 0]][:, None]
    source = motion.source[instance]
    # Forward: step t -> t+1 uses the flow forward[t], checked against backward[t]; backward:
    # step t -> t-1 uses backward[t-1], checked against forward[t-1].
    for direction in (1, -1):
        current = xy.copy()
        frame = t
        while 0 <= frame + direction < len(transforms) and present[frame + direction]:
            nxt = frame + direction
            step = transforms[nxt] @ np.linalg.inv(transforms[frame])
            flow_step = _flow_step(motion, instance, frame, nxt, step)
            pair = min(frame, nxt)
            flow, check = (forward[pair], backward[pair]) if direction > 0 else (
                backward[pair], forward[pair])
            # The source of the step between the two frames is recorded at the later one.
            trusted = source[max(frame, nxt)] == FLOW or not config.part_needs_flow_step
            moved = sim.apply(step, current)
            if trusted:
                moved += on_part * _articulation(current, parts.at(frame), flow_step, flow,
                                                 check, config)
            current = moved
            frame = nxt
            out[:, frame] = current
    return out.astype(np.float32), present


def _flow_step(motion: ToolMotion, instance: int, frame: int, nxt: int,
               step: np.ndarray) -> np.ndarray:
    """The step frame -> nxt as the flow or outline estimated it, before the texture's drift
    correction (:attr:`ToolMotion.steps`): the residual flow is measured against it, so that
    it adds the articulation and not the flow's own drift the correction removed."""
    steps = motion.steps.get(instance)
    if steps is None:
        return step
    raw = steps[nxt] if nxt > frame else steps[frame]
    if not np.isfinite(raw[0, 0]):
        return step
    return raw if nxt > frame else np.linalg.inv(raw)


class _PartMasks:
    """The instance's eroded masks, made on demand (flow at the tool's edge mixes tissue in)."""

    def __init__(self, masks: np.ndarray, erode_px: int) -> None:
        self.masks, self.erode_px, self.cache = masks, erode_px, {}

    def at(self, frame: int) -> np.ndarray:
        if frame not in self.cache:
            m = self.masks[frame].astype(np.uint8)
            if self.erode_px > 0:
                m = cv2.erode(m, np.ones((2 * self.erode_px + 1,) * 2, np.uint8))
            self.cache[frame] = m.astype(bool)
        return self.cache[frame]


def _articulation(
    xy: np.ndarray,
    mask: np.ndarray,
    step: np.ndarray,
    flow: np.ndarray,
    check: np.ndarray,
    config: ToolMotionConfig,
) -> np.ndarray:
    """float64 [N, 2]: each point's part's motion beyond the instance's step, 0 where unsure.

    Args:
        xy: [N, 2] (x, y) at the source frame; mask: bool [H, W] its eroded instance mask.
        step: [3, 3] the instance's step source -> target; flow: float32 [H, W, 2] source ->
            target; check: float32 [H, W, 2] target -> source (the cycle check).
    """
    height, width = mask.shape
    r = config.part_radius_px
    offsets = np.stack(np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)), -1).reshape(-1, 2)
    offsets = offsets[(offsets**2).sum(1) <= r * r]
    # All points at once: [N, K] samples of each point's disc, NaN where a sample is not the
    # part's (off the frame, off the eroded mask, or failing the cycle check).
    px = np.rint(xy).astype(np.int64)[:, None] + offsets[None]
    inside = (px[..., 0] >= 0) & (px[..., 0] < width) & (px[..., 1] >= 0) & (px[..., 1] < height)
    px = np.where(inside[..., None], px, 0)
    valid = inside & mask[px[..., 1], px[..., 0]]
    src = px.reshape(-1, 2).astype(np.float64)
    dst = src + flow[px[..., 1], px[..., 0]].reshape(-1, 2)
    back = sim.bilinear(check, dst)
    cycle = np.linalg.norm(dst + back - src, axis=1) < max(1.0, 2 * config.ransac_px)
    valid &= cycle.reshape(valid.shape)
    residual = (dst - sim.apply(step, src)).reshape(*valid.shape, 2)
    residual = np.where(valid[..., None], residual, np.nan)
    enough = valid.sum(1) >= config.part_min_samples
    out = np.zeros_like(xy)
    if not enough.any():
        return out
    residual = residual[enough]
    median = np.nanmedian(residual, axis=1)
    spread = np.nanmedian(np.linalg.norm(residual - median[:, None], axis=-1), axis=1)
    keep = (spread <= config.part_max_spread_px) & (
        np.linalg.norm(median, axis=1) <= config.part_max_step_px
    )
    out[np.flatnonzero(enough)[keep]] = median[keep]
    return out
