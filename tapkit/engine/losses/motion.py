"""The tool-motion term's math: correspondences along each instrument's estimated 2-D motion.

The tool-motion estimate (:mod:`tapkit.tools.motion`) gives, per instrument instance, a
similarity from its first frame to every frame where it is in view and an outline-alignment
uncertainty per step. :class:`MotionTargets` holds it as dense tensors, so that one step's
correspondences are gathers, not Python loops: a point at ``xy_i`` in frame i that lies on
instance k goes to ``S_k(j) S_k(i)^-1 xy_i`` in frame j. The correspondence weighs

    w = 1 / (1 + (u / sigma)^2),   u = |U_k(j) - U_k(i)|,

with U_k the instance's accumulated step uncertainty (px): a long or poorly aligned chain
counts less. It is 0 where the point is on no instance, where the instance is absent at i or
j, where the mapped point leaves the frame, and where it falls off the instance's mask at j
(grown by a tolerance): there another instrument hides it, or the estimate is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np
import torch

from tapkit.errors import DataError

#: The most instances a run can supervise: the per-frame instance masks are bits of an int64.
MAX_INSTANCES = 62


@dataclass
class MotionTargets:
    """A :class:`~tapkit.tools.motion.ToolMotion` as tensors (K instances, id 0 = none).

    Attributes:
        owner: uint8 [T, H, W], the instance a pixel of frame t is on (0: none; where two
            overlap, the one whose mask is smaller: the thinner instrument in front).
        near: long [T, H, W], bit k set where the pixel is within the tolerance of instance
            k's mask (the "still on its instrument" test at frame j).
        to_first: float32 [K + 1, T, 3, 3], frame t -> the instance's first frame (identity
            where absent and for id 0).
        from_first: float32 [K + 1, T, 3, 3], the instance's first frame -> frame t.
        present: bool [K + 1, T], the instance is in view (False for id 0).
        drift: float32 [K + 1, T], accumulated step uncertainty U_k(t), px.
    """

    owner: torch.Tensor
    near: torch.Tensor
    to_first: torch.Tensor
    from_first: torch.Tensor
    present: torch.Tensor
    drift: torch.Tensor

    @property
    def num_instances(self) -> int:
        return int(self.present.shape[0]) - 1

    def to(self, device: torch.device | str) -> MotionTargets:
        """The same targets on ``device``."""
        return MotionTargets(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def motion_targets(motion, tolerance_px: int = 2, interior_px: int = 0) -> MotionTargets:
    """Tensors of a tool-motion estimate.

    Args:
        motion: :class:`~tapkit.tools.motion.ToolMotion` (instance ids 1..K).
        tolerance_px: a mapped point within this of its instance's mask at frame j is on it.
        interior_px: only points at least this far inside their instance's mask at frame i
            are supervised (``owner`` is 0 in the rim): a rim pixel may be tissue the mask
            took in, and its target would drag the tissue beside the instrument.

    Raises:
        DataError: no instance, or masks of unequal shapes. Of more than
            :data:`MAX_INSTANCES` instances, those with the most mask pixels are kept.
    """
    ids = sorted(motion.masks)
    if ids != list(range(1, len(ids) + 1)):
        raise DataError(f"tool motion: instance ids must be 1..K, got {ids}",
                        hint="build it with tapkit.tools.motion.estimate_tool_motion")
    if not ids:
        raise DataError("tool motion: no instrument instance in the masks",
                        hint="the term needs tool masks with instruments in them")
    num_frames, height, width = motion.masks[ids[0]].shape
    if len(ids) > MAX_INSTANCES:
        # A long clip's instruments come and go (each return is a new instance), and noisy
        # masks add short-lived ones: supervise the MAX_INSTANCES with the most mask pixels
        # over the clip, renumbered 1..K (the caller records how many were left out).
        pixels = {k: int(motion.masks[k].sum()) for k in ids}
        ids = sorted(sorted(ids, key=lambda k: -pixels[k])[:MAX_INSTANCES])
    # uint8: ids fit (MAX_INSTANCES), and a long clip's map is 8x smaller than in int64.
    owner = np.zeros((num_frames, height, width), np.uint8)
    owner_area = np.full((num_frames, height, width), np.inf, np.float32)
    near = np.zeros((num_frames, height, width), np.int64)
    kernel = np.ones((2 * tolerance_px + 1,) * 2, np.uint8) if tolerance_px > 0 else None
    inner = np.ones((2 * interior_px + 1,) * 2, np.uint8) if interior_px > 0 else None
    k1 = len(ids) + 1
    to_first = np.tile(np.eye(3, dtype=np.float64), (k1, num_frames, 1, 1))
    from_first = to_first.copy()
    present = np.zeros((k1, num_frames), bool)
    drift = np.zeros((k1, num_frames), np.float32)
    for n, k in enumerate(ids, 1):  # n: the id in the tensors, k: the estimate's
        masks = motion.masks[k]
        if masks.shape != (num_frames, height, width):
            raise DataError(f"tool motion: instance {k}'s masks are {masks.shape}, "
                            f"instance 1's {(num_frames, height, width)}")
        here = motion.present(k)
        present[n] = here
        from_first[n, here] = motion.transforms[k][here]
        to_first[n, here] = np.linalg.inv(motion.transforms[k][here])
        # U_k(t): the steps' outline costs summed from the first frame (inf where absent: 0).
        steps = np.where(here, np.nan_to_num(motion.uncertainty[k], posinf=0.0), 0.0)
        drift[n] = np.cumsum(steps)
        area = masks.reshape(num_frames, -1).sum(1).astype(np.float32)[:, None, None]
        owned = masks if inner is None else np.stack(
            [cv2.erode(m.astype(np.uint8), inner).astype(bool) for m in masks])
        smaller = owned & (area < owner_area)
        owner = np.where(smaller, np.uint8(n), owner)
        owner_area = np.where(smaller, area, owner_area)
        for t in np.flatnonzero(here):
            m = masks[t].astype(np.uint8)
            grown = cv2.dilate(m, kernel) if kernel is not None else m
            near[t] |= grown.astype(np.int64) << n
    return MotionTargets(
        owner=torch.from_numpy(owner), near=torch.from_numpy(near),
        to_first=torch.from_numpy(to_first.astype(np.float32)),
        from_first=torch.from_numpy(from_first.astype(np.float32)),
        present=torch.from_numpy(present), drift=torch.from_numpy(drift),
    )


def correspondences(
    targets: MotionTargets,
    frames_i: torch.Tensor,
    frames_j: torch.Tensor,
    xy_i: torch.Tensor,
    sigma_px: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each point goes by its instrument's motion, and how much to trust it.

    Args:
        targets: the estimate, on the points' device.
        frames_i: long [B]; frames_j: long [B]; xy_i: float [B, N, 2] (x, y) pixels in frame i.
        sigma_px: the accumulated uncertainty at which a correspondence weighs 1/2.

    Returns:
        (float32 [B, N, 2] target (x, y) in frame j, float32 [B, N] weight in [0, 1]).
    """
    num_frames, height, width = targets.owner.shape
    b, n = xy_i.shape[:2]
    xy = xy_i.float()
    px = xy[..., 0].round().long().clamp(0, width - 1)
    py = xy[..., 1].round().long().clamp(0, height - 1)
    fi = frames_i.long()[:, None].expand(b, n)
    fj = frames_j.long()[:, None].expand(b, n)
    k = targets.owner[fi, py, px].long()  # [B, N]
    step = targets.from_first[k, fj] @ targets.to_first[k, fi]  # [B, N, 3, 3]
    target = (step[..., :2, :2] @ xy[..., None])[..., 0] + step[..., :2, 2]
    qx, qy = target[..., 0].round().long(), target[..., 1].round().long()
    inside = (qx >= 0) & (qx <= width - 1) & (qy >= 0) & (qy <= height - 1)
    near = targets.near[fj, qy.clamp(0, height - 1), qx.clamp(0, width - 1)]
    on_mask = ((near >> k) & 1).bool()
    valid = (k > 0) & targets.present[k, fi] & targets.present[k, fj] & inside & on_mask
    u = (targets.drift[k, fj] - targets.drift[k, fi]).abs()
    weight = torch.where(valid, 1.0 / (1.0 + (u / sigma_px).square()), 0.0)
    return target, weight
