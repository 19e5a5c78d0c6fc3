"""The data terms' math: flow, long-range matches and photometric (docs/reference.md §3.2)."""

from __future__ import annotations

import torch

from tapkit.engine.batch import PairBatch, PairOutputs
from tapkit.engine.losses.robust import gradient_loss, masked_l1, selection
from tapkit.engine.render import in_frame


def flow_mask(batch: PairBatch, outputs: PairOutputs, validity: str = "and") -> torch.Tensor:
    """The points the flow terms supervise: flow (not match) points whose target is valid
    and whose prediction is in the frame. ``validity="or"`` reproduces the reference's
    ``flow_mask | in_range`` (docs/reference.md §7.2).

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
    """Flow L1 in pixels: mean over kept points of w * mean_xy |pred - target|; the long-term
    term is the same L1 on the match points (:func:`match_mask`).

    Args:
        xy_pred: float [B, N, 2], predicted pixels in frame j.
        xy_target: float [B, N, 2], the supervisor's pixels.
        weight: float [B, N], per-point weights.
        mask: bool [B, N], e.g. :func:`flow_mask`.
        drop_max: drop the largest residual.
    """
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
    selected = selection(mask, rgb_pred[..., 0])
    sq = (rgb_pred - rgb_target).square()
    count = selected.sum().to(sq.dtype) * sq.shape[-1]
    mse = torch.where(selected[..., None], sq, 0.0).sum() / count.clamp_min(1.0)
    return mse + gradient_loss(rgb_pred, rgb_target, None, selected, drop_max)



def query_in_frame(batch: PairBatch) -> torch.Tensor:
    """bool [B, N]: the query pixels inside frame i (the photometric term's selection)."""
    return in_frame(batch.xy_i, batch.height, batch.width)
