"""Robust means of the reference's losses: the trimmed / masked L1 and the "gradient" loss.

Selections are boolean masks, never ``x[mask]`` (a data-dependent shape means a host
synchronisation per term per step on a GPU); the one compaction (:func:`gradient_loss`) is a
stable sort."""

from __future__ import annotations

import math

import torch


def selection(mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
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
    selected = selection(mask, err)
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
    selected = selection(mask, pred[..., 0]).reshape(-1)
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
