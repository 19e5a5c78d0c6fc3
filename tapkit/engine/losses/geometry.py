"""The geometric regularisers' math: depth range, distortion, scene-flow smoothness, sphere."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from tapkit.components.deformation import DeformationModel
from tapkit.engine.losses.robust import masked_l1


def depth_range_loss(depth: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """sum_{z<min} (z - min)^2 + sum_{z>max} (z - max)^2, over the number of samples.

    Args:
        depth: float [...], mapped sample depths (the reference: all of ``samples_j[..., 2]``).
        min_depth: near end.
        max_depth: far end.
    """
    below = F.relu(min_depth - depth).square()
    above = F.relu(depth - max_depth).square()
    return (below + above).sum() / depth.numel()


def distortion_loss(depths: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's L_dist on the edges [z_0, ..., z_{K-1}, z_{K-1}], mean over rays.

    sum_ij w_i w_j |u_i - u_j| + 1/3 sum_i w_i^2 (t_{i+1} - t_i), with u the bin midpoints.
    The pairwise sum is evaluated in O(K) with prefix sums (2 sum_i w_i (u_i W_<i - S_<i)),
    which needs depths sorted along the ray, as every sampler here gives.

    Args:
        depths: float [..., K], sorted.
        weights: float [..., K] (the reference: the depth-range-masked weights).
    """
    edges = torch.cat([depths, depths[..., -1:]], dim=-1)
    mids = 0.5 * (edges[..., 1:] + edges[..., :-1])
    widths = edges[..., 1:] - edges[..., :-1]
    w = weights.to(mids.dtype)
    wu = w * mids
    w_before = torch.cumsum(w, dim=-1) - w
    wu_before = torch.cumsum(wu, dim=-1) - wu
    inter = 2.0 * (w * (mids * w_before - wu_before)).sum(dim=-1)
    intra = (w.square() * widths).sum(dim=-1) / 3.0
    return (inter + intra).mean()


def scene_flow_smoothness(
    model: DeformationModel,
    canonical: torch.Tensor,
    samples_i: torch.Tensor,
    frames_i: torch.Tensor,
    num_frames: int,
    drop_max: bool = True,
) -> torch.Tensor:
    """Scene-flow smoothness: robust L1 of (x - T_{i-1<-i} x) - (T_{i+1<-i} x - x) per sample.

    Reuses the main pass's canonical samples c = T_i(x), so only the two inverses run (one
    call over 2B rows). Only frames 1 <= i <= F - 2 count, as the reference: other rows are
    computed with clamped neighbours and masked out (no data-dependent shapes).

    Args:
        model: the deformation model.
        canonical: float [B, M, K, 3], ``outputs.canonical[:, :M]``.
        samples_i: float [B, M, K, 3], the same samples in frame i (``render.lift`` of
            ``batch.xy_i[:, :M]`` at ``outputs.depths[:, :M]``).
        frames_i: long [B].
        num_frames: F.
        drop_max: drop the largest residual (reference ``trimmed_l1_loss``).

    Returns:
        Scalar; 0 if no row is valid.
    """
    b, m, k, _ = canonical.shape
    valid = (frames_i >= 1) & (frames_i <= num_frames - 2)
    before = (frames_i - 1).clamp(0, num_frames - 1)
    after = (frames_i + 1).clamp(0, num_frames - 1)
    flat = canonical.reshape(b, m * k, 3)
    mapped = model.from_canonical(torch.cat([flat, flat]), torch.cat([before, after]))
    x_before, x_after = mapped.reshape(2, b, m, k, 3).unbind(0)
    x = samples_i.to(mapped.dtype)
    mask = valid[:, None, None].expand(b, m, k)
    return masked_l1(x - x_before, x_after - x, None, mask, drop_max=drop_max)


def sphere_loss(canonical: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """Mean over canonical points with |x|^2 >= radius of (|x|^2 - 1)^2 (0 if none).

    Args:
        canonical: float [..., 3].
        radius: threshold on the squared norm (the reference's quirk: compared to |x|^2).
    """
    sq = canonical.square().sum(dim=-1)
    outside = sq >= radius
    count = outside.sum().to(sq.dtype)
    return torch.where(outside, (sq - 1.0).square(), 0.0).sum() / count.clamp_min(1.0)
