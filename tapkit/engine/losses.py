"""The loss terms of test-time optimisation (REFERENCE.md section 3), one function each.

Every function takes dense tensors and boolean selection masks instead of boolean-indexed
lists: the reference's ``x[mask]`` has a data-dependent shape, which on a GPU means a host
synchronisation per term per step. The selections here are ``torch.where``s, and the one
term that needs the compacted list (the "gradient" losses) orders it with a stable sort.

Reference semantics kept on purpose (switches where tapkit's default differs):

- The robust L1 drops the single largest residual and its ties (``quantile=1``,
  ``drop_max=True``); an empty selection gives 0, not the reference's NaN.
- The "gradient" losses difference consecutive entries of the flattened, masked point list,
  i.e. random point pairs, not a spatial gradient.
- The distortion loss uses the edges [z_0, ..., z_{K-1}, z_{K-1}] (a zero-width last bin).
- The scene-flow term reuses the main pass's canonical samples instead of recomputing T_i
  (the reference's recomputation is about 15% of a step).

Mask losses: :func:`mask_loss_reference` is the reference's one-sided bilinear MSE (no
gradient away from mask edges, REFERENCE 7.4); :func:`mask_loss_distance` (tapkit's default)
samples a signed distance field made by :func:`tool_distance_field`, whose gradient is
useful everywhere and which also keeps tissue points off the tools.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from tapkit.components.deformation import DeformationModel
from tapkit.engine.batch import PairBatch, PairOutputs
from tapkit.engine.config import Ramp
from tapkit.engine.render import in_frame, normalize_coords

#: Tool-mask values above this are tool pixels in the reference (200 of 255).
REFERENCE_TOOL_THRESHOLD = 200.0 / 255.0


# -- schedules -------------------------------------------------------------------------------


def weight_at(ramp: Ramp, step: int, total_steps: int) -> float:
    """A loss weight at ``step``, as the reference's ``weight_scheduler``.

    0 while ``step <= start * total_steps``; then linear, reaching ``value`` at
    ``end * total_steps`` (at once when ``end <= start``), and constant after.

    Args:
        ramp: the schedule, in fractions of ``total_steps``.
        step: the current step.
        total_steps: ``train.steps``.

    Returns:
        The weight, a Python float (no tensor: schedules never touch the device).

    Example:
        >>> weight_at(Ramp(10.0, 0.0, 0.5), 25_000, 100_000)
        5.0
    """
    # Rounded so that 0.2 * 100_000 is 20000 exactly, as the reference's integer steps.
    start = round(ramp.start * total_steps, 6)
    end = round(ramp.end * total_steps, 6)
    if step <= start:
        return 0.0
    if end <= start:
        return float(ramp.value)
    weight = ramp.value * (step - start) / (end - start)
    low, high = min(0.0, ramp.value), max(0.0, ramp.value)
    return float(min(max(weight, low), high))


# -- robust means ----------------------------------------------------------------------------


def _selection(mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    if mask is None:
        return torch.ones_like(like, dtype=torch.bool)
    return mask.to(torch.bool).expand_as(like)


def _drop_max(err: torch.Tensor, selected: torch.Tensor) -> torch.Tensor:
    """The selection without its largest error and that error's ties (``e < quantile(e, 1)``)."""
    err = err.detach()
    largest = torch.where(selected, err, torch.full_like(err, -math.inf)).max()
    return selected & (err < largest)


def masked_l1(
    pred: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    normalize: bool = False,
    drop_max: bool = True,
) -> torch.Tensor:
    """The reference's ``masked_l1_loss`` / ``trimmed_l1_loss`` (``quantile=1``).

    Per entry, e = mean over the last axis of |pred - target|. With ``drop_max`` the largest
    selected e and its ties are dropped. Then: without ``weight`` the mean of the kept e;
    with ``weight`` and ``normalize=False`` the mean of e * w over the kept entries; with
    ``normalize=True`` sum(e w) / (sum(w) + 1e-8) over them.

    Args:
        pred: float [..., D].
        target: float [..., D].
        weight: optional float [...].
        mask: optional bool [...], the entries that take part (all if None).
        normalize: divide by the kept weights instead of the kept count.
        drop_max: drop the largest residual (reference ``quantile=1``).

    Returns:
        Scalar; 0 when nothing is kept.

    Example:
        >>> e = torch.arange(5.0)[:, None]
        >>> float(masked_l1(e, torch.zeros_like(e)))
        1.5
    """
    err = (pred - target).abs().mean(dim=-1)
    selected = _selection(mask, err)
    keep = _drop_max(err, selected) if drop_max else selected
    count = keep.sum().to(err.dtype)
    if weight is None:
        return torch.where(keep, err, 0.0).sum() / count.clamp_min(1.0)
    weight = weight.to(err.dtype).expand_as(err)
    weighted = torch.where(keep, err * weight, 0.0).sum()
    if normalize:
        return weighted / (torch.where(keep, weight, 0.0).sum() + 1e-8)
    return weighted / count.clamp_min(1.0)


def _compact(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Order that lists the selected entries first, in their original order, and their count.

    Args:
        mask: bool [M].

    Returns:
        order long [M], count long [].
    """
    order = torch.argsort((~mask).to(torch.int32), stable=True)
    return order, mask.sum()


def gradient_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    drop_max: bool = True,
) -> torch.Tensor:
    """The reference's ``gradient_loss``: L1 between consecutive differences of the
    flattened, masked point list (d_k = v_{k+1} - v_k across the whole batch, so across
    pairs too), pair weights w_k w_{k+1}, robust mean normalised by the weights.

    Args:
        pred: float [..., D].
        target: float [..., D].
        weight: optional float [...].
        mask: optional bool [...], the entries of the list (all if None).
        drop_max: as :func:`masked_l1`.

    Returns:
        Scalar; 0 with fewer than 2 selected entries.
    """
    lead, dim = pred.shape[:-1], pred.shape[-1]
    selected = _selection(mask, pred[..., 0]).reshape(-1)
    order, count = _compact(selected)
    pred = pred.reshape(-1, dim)[order]
    target = target.reshape(-1, dim)[order]
    pair = torch.arange(pred.shape[0] - 1, device=pred.device) < count - 1
    pair_weight = None
    if weight is not None:
        w = weight.expand(lead).reshape(-1)[order]
        pair_weight = w[1:] * w[:-1]
    return masked_l1(
        pred[1:] - pred[:-1],
        target[1:] - target[:-1],
        pair_weight,
        pair,
        normalize=True,
        drop_max=drop_max,
    )


# -- data terms ------------------------------------------------------------------------------


def flow_mask(batch: PairBatch, outputs: PairOutputs, validity: str = "and") -> torch.Tensor:
    """The points the flow terms supervise: flow (not match) points whose target is valid
    and whose prediction is in the frame. ``validity="or"`` reproduces the reference's
    ``flow_mask | in_range`` (REFERENCE 7.2).

    Returns:
        bool [B, N].
    """
    if validity == "and":
        valid = batch.flow_valid & outputs.in_range
    elif validity == "or":
        valid = batch.flow_valid | outputs.in_range
    else:
        raise ValueError(f"flow validity must be 'and' or 'or', got {validity!r}")
    return valid & ~batch.is_match


def match_mask(batch: PairBatch, outputs: PairOutputs) -> torch.Tensor:
    """The points the long-term term supervises: matches predicted in the frame. bool [B, N]."""
    return batch.is_match & outputs.in_range


def flow_loss(
    xy_pred: torch.Tensor,
    xy_target: torch.Tensor,
    weight: torch.Tensor,
    mask: torch.Tensor,
    drop_max: bool = True,
) -> torch.Tensor:
    """Flow L1 in pixels: mean over kept points of w * mean_xy |pred - target|.

    Args:
        xy_pred: float [B, N, 2], predicted pixels in frame j.
        xy_target: float [B, N, 2], the supervisor's pixels.
        weight: float [B, N], per-point weights.
        mask: bool [B, N], e.g. :func:`flow_mask`.
        drop_max: drop the largest residual.
    """
    return masked_l1(xy_pred, xy_target, weight, mask, normalize=False, drop_max=drop_max)


def long_term_loss(
    xy_pred: torch.Tensor,
    xy_target: torch.Tensor,
    weight: torch.Tensor,
    mask: torch.Tensor,
    drop_max: bool = True,
) -> torch.Tensor:
    """Long-range match L1 in pixels, as :func:`flow_loss` on the match points
    (:func:`match_mask`)."""
    return masked_l1(xy_pred, xy_target, weight, mask, normalize=False, drop_max=drop_max)


def photometric(
    rgb_pred: torch.Tensor,
    rgb_target: torch.Tensor,
    mask: torch.Tensor | None = None,
    drop_max: bool = True,
) -> torch.Tensor:
    """MSE of the rendered colour plus its unweighted :func:`gradient_loss`.

    Args:
        rgb_pred: float [B, N, 3].
        rgb_target: float [B, N, 3].
        mask: optional bool [B, N] (the reference: query pixels inside the frame).
        drop_max: for the gradient part.
    """
    selected = _selection(mask, rgb_pred[..., 0])
    sq = (rgb_pred - rgb_target).square()
    count = selected.sum().to(sq.dtype) * sq.shape[-1]
    mse = torch.where(selected[..., None], sq, 0.0).sum() / count.clamp_min(1.0)
    return mse + gradient_loss(rgb_pred, rgb_target, None, selected, drop_max)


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


# -- tool masks ------------------------------------------------------------------------------


def _sample_map(field: torch.Tensor, xy: torch.Tensor, padding_mode: str) -> torch.Tensor:
    """Bilinear value of per-pair maps at pixels (align_corners=True, as the reference).

    Args:
        field: float or bool [B, H, W].
        xy: float [B, N, 2] pixels.
        padding_mode: grid_sample's.

    Returns:
        float [B, N].
    """
    height, width = field.shape[-2:]
    grid = normalize_coords(xy.float(), height, width)[:, None]  # [B, 1, N, 2]
    with torch.autocast(device_type=xy.device.type, enabled=False):
        out = F.grid_sample(
            field[:, None].float(), grid, mode="bilinear", padding_mode=padding_mode,
            align_corners=True,
        )
    return out[:, 0, 0]


def mask_loss_reference(
    xy_j_pred: torch.Tensor,
    tool_i_values: torch.Tensor,
    mask_j: torch.Tensor,
    valid: torch.Tensor | None = None,
    threshold: float = REFERENCE_TOOL_THRESHOLD,
) -> torch.Tensor:
    """The reference's tool-mask loss: MSE(M_j(p_j), M_i(p_i)) over tool points of frame i.

    M_j is frame j's mask sampled bilinearly at the prediction (zeros padding); it has a
    gradient only within a pixel of the mask's edges, and tissue landing on a tool costs
    nothing (REFERENCE 3.4, 7.4).

    Args:
        xy_j_pred: float [B, N, 2], predicted pixels in frame j.
        tool_i_values: float [B, N] in [0, 1], frame i's mask at the query pixels.
        mask_j: float or bool [B, H, W] in [0, 1], frame j's mask.
        valid: optional bool [B, N] (the reference: predictions in the frame).
        threshold: tool pixels have a value above this (the reference's 200/255).

    Returns:
        Scalar; 0, not NaN, without tool points.
    """
    sampled = _sample_map(mask_j, xy_j_pred, "zeros")
    target = tool_i_values.to(sampled.dtype)
    selected = target > threshold
    if valid is not None:
        selected = selected & valid
    count = selected.sum().to(sampled.dtype)
    return torch.where(selected, (sampled - target).square(), 0.0).sum() / count.clamp_min(1.0)


def tool_distance_field(mask):
    """The target field of :func:`mask_loss_distance`: a signed distance to the tool edge.

    Convention: negative inside the tools, positive outside, 0 on the edge (half a pixel
    from the centre of a tool pixel next to a non-tool one). Distances are Euclidean
    (``cv2.distanceTransform``, precise L2) in pixels, scaled to normalised image units,
    ``2 / (max(H, W) - 1)`` per pixel (a pixel step of x_n along the longer side). A mask
    without tool pixels gives the image diagonal everywhere; one with only tool pixels, minus it.

    Args:
        mask: bool [H, W], numpy or torch (True on tools).

    Returns:
        float32 [H, W], of the same kind (a torch tensor stays on its device).
    """
    import cv2  # light enough, but only the data module's workers need it

    is_tensor = isinstance(mask, torch.Tensor)
    array = mask.detach().cpu().numpy() if is_tensor else np.asarray(mask)
    array = array.astype(bool)
    height, width = array.shape
    scale = 2.0 / max(max(height, width) - 1, 1)
    if array.all() or not array.any():
        far = math.hypot(height, width) * scale
        field = np.full((height, width), -far if array.any() else far, np.float32)
    else:
        outside = cv2.distanceTransform((~array).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        inside = cv2.distanceTransform(array.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        field = (np.where(array, 0.5 - inside, outside - 0.5) * scale).astype(np.float32)
    if is_tensor:
        return torch.from_numpy(field).to(mask.device)
    return field


def mask_loss_distance(
    xy_j_pred: torch.Tensor,
    tool_i_values: torch.Tensor,
    field_j: torch.Tensor,
    valid: torch.Tensor | None = None,
    threshold: float = 0.5,
    tissue_weight: float = 1.0,
    margin: float = 0.0,
) -> torch.Tensor:
    """tapkit's tool-mask loss: tool points must land inside frame j's tools and tissue
    points outside them.

    With f the :func:`tool_distance_field` of frame j sampled at the prediction (border
    padding): tool points cost relu(f + margin), tissue points ``tissue_weight`` *
    relu(margin - f); the mean is over the points' weights. The cost grows linearly with the
    distance to the right side of the edge, so its gradient has the same size wherever the
    point is on the wrong side, unlike the reference's. Tissue that a tool covers in frame j
    is pushed out of it too: lower ``tissue_weight`` where tools occlude much tissue.

    Args:
        xy_j_pred: float [B, N, 2], predicted pixels in frame j.
        tool_i_values: float [B, N] in [0, 1], frame i's mask at the query pixels.
        field_j: float [B, H, W], frame j's signed distance field.
        valid: optional bool [B, N], the points that take part (e.g. in range).
        threshold: tool points have a mask value above this.
        tissue_weight: weight of the tissue side (0 = one-sided like the reference).
        margin: how far inside (normalised units) the right side begins.

    Returns:
        Scalar; 0 when no point takes part.
    """
    f = _sample_map(field_j, xy_j_pred, "border")
    tool = tool_i_values.to(f.dtype) > threshold
    cost = torch.where(tool, F.relu(f + margin), F.relu(margin - f))
    weight = torch.where(tool, 1.0, tissue_weight).to(f.dtype)
    if valid is not None:
        weight = torch.where(valid, weight, 0.0)
    # Without any weight the numerator is exactly 0, so the guard never shows in a value.
    return (cost * weight).sum() / weight.sum().clamp_min(1e-12)


def layer_loss(
    z_i: torch.Tensor,
    z_j: torch.Tensor,
    tool_i_values: torch.Tensor,
    valid_j: torch.Tensor | None = None,
    split: float = 1.0,
    margin: float = 0.1,
    threshold: float = 0.5,
) -> torch.Tensor:
    """tapkit's tool layer prior: instruments in front of the tissue, in every frame.

    Tool points (frame i's mask above ``threshold`` at the query) must have their surface
    depth at most ``split - margin``, tissue points at least ``split + margin``, both in
    frame i (``z_i``) and where they map to in frame j (``z_j``): hinge costs, linear in the
    depth error, mean over the points (frame j's over ``valid_j``). With the two kinds in
    separate depth slabs, the bijections can move an instrument without dragging the tissue it
    passes over (they see z), and the depth-order occlusion test can see tissue behind a tool.

    Args:
        z_i: float [B, N], composited depth of each point in frame i.
        z_j: float [B, N], its depth mapped to frame j.
        tool_i_values: float [B, N] in [0, 1], frame i's mask at the query pixels.
        valid_j: optional bool [B, N], the points whose frame-j depth counts (e.g. in range).
        split: the depth between the layers (the middle of [min_depth, max_depth]).
        margin: half the gap kept between them.

    Returns:
        Scalar: mean cost over frame i's points plus mean over frame j's valid points.
    """
    tool = tool_i_values.to(z_i.dtype) > threshold

    def cost(z: torch.Tensor) -> torch.Tensor:
        return torch.where(tool, F.relu(z - (split - margin)), F.relu((split + margin) - z))

    total = cost(z_i).mean()
    c_j = cost(z_j)
    if valid_j is None:
        return total + c_j.mean()
    count = valid_j.sum().to(c_j.dtype).clamp_min(1.0)
    return total + torch.where(valid_j, c_j, 0.0).sum() / count


def query_in_frame(batch: PairBatch) -> torch.Tensor:
    """bool [B, N]: the query pixels inside frame i (the photometric term's selection)."""
    return in_frame(batch.xy_i, batch.height, batch.width)
