"""The tool terms' math: the tool-mask losses (the reference's and the distance field's) and
the tool layer prior."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from tapkit.engine.render import sample_bilinear

#: Tool-mask values above this are tool pixels in the reference (200 of 255).
REFERENCE_TOOL_THRESHOLD = 200.0 / 255.0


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
    nothing (docs/reference.md §3.4, 7.4).

    Args:
        xy_j_pred: float [B, N, 2], predicted pixels in frame j.
        tool_i_values: float [B, N] in [0, 1], frame i's mask at the query pixels.
        mask_j: float or bool [B, H, W] in [0, 1], frame j's mask.
        valid: optional bool [B, N] (the reference: predictions in the frame).
        threshold: tool pixels have a value above this (the reference's 200/255).

    Returns:
        Scalar; 0, not NaN, without tool points.
    """
    sampled = sample_bilinear(mask_j, xy_j_pred, "zeros")
    target = tool_i_values.to(sampled.dtype)
    selected = target > threshold
    if valid is not None:
        selected = selected & valid
    count = selected.sum().to(sampled.dtype)
    return torch.where(selected, (sampled - target).square(), 0.0).sum() / count.clamp_min(1.0)


def exact_distance(mask: np.ndarray) -> np.ndarray:
    """The exact Euclidean distance of every pixel to the nearest zero (False) pixel of ``mask``.

    OpenCV's precise transform (Felzenszwalb's algorithm, ``DIST_MASK_PRECISE``) is exact in
    principle, but it works in float32 and its last bit differs from one process to the next
    (measured: the same mask gave fields one ulp apart in about a third of fresh processes,
    at one thread). That bit reaches the mask loss's gradient through ``grid_sample``, so two
    runs of one seed parted after a few steps (issue 14). The true squared distance is an
    integer (dx^2 + dy^2), and float32's error on it is far below 0.5 at any image size here,
    so rounding it recovers the integer exactly and its float64 square root is the same
    number in every process.

    Args:
        mask: bool [H, W], with at least one False pixel.

    Returns:
        float64 [H, W] (0 on False pixels).
    """
    import cv2

    approx = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.sqrt(np.rint(approx.astype(np.float64) ** 2))


def tool_distance_field(mask):
    """The target field of :func:`mask_loss_distance`: a signed distance to the tool edge.

    Convention: negative inside the tools, positive outside, 0 on the edge (half a pixel
    from the centre of a tool pixel next to a non-tool one). Distances are Euclidean
    (:func:`exact_distance`) in pixels, scaled to normalised image units,
    ``2 / (max(H, W) - 1)`` per pixel (a pixel step of x_n along the longer side). A mask
    without tool pixels gives the image diagonal everywhere; one with only tool pixels, minus it.

    Args:
        mask: bool [H, W], numpy or torch (True on tools).

    Returns:
        float32 [H, W], of the same kind (a torch tensor stays on its device).
    """
    is_tensor = isinstance(mask, torch.Tensor)
    array = mask.detach().cpu().numpy() if is_tensor else np.asarray(mask)
    array = array.astype(bool)
    height, width = array.shape
    scale = 2.0 / max(max(height, width) - 1, 1)
    if array.all() or not array.any():
        far = math.hypot(height, width) * scale
        field = np.full((height, width), -far if array.any() else far, np.float32)
    else:
        outside = exact_distance(~array)
        inside = exact_distance(array)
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
    f = sample_bilinear(field_j, xy_j_pred, "border")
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
