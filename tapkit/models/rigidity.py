"""As-rigid-as-possible prior over K-means motion clusters of lifted tool points
(component ``rigidity=kmeans_arap``; docs/reference.md §3.2, 3.4 and 7.1).

Per pair, the tool points' composited 3-D positions x_i (frame i) and x_j (mapped to frame
j) are clustered by their motion features [x_i - x_j, x_i, x_j], so that instruments moving
differently (two tools, or a shaft and a jaw) are constrained separately. Within each
cluster every pair of points (a, b) is then compared:

- ``form="distance"`` (tapkit's default, true ARAP): | |x_i^a - x_i^b| - |x_j^a - x_j^b| |,
  zero exactly for rigid motion (rotations included);
- ``form="reference"``: | abs(d_a) - abs(d_b) |_2 with d = x_i - x_j, the reference's
  "common translation" comparison (signs dropped, not rotation-invariant).

The sum over within-cluster pairs of all pairs of the batch is divided by their number, as
the reference. The reference computes this on detached numpy arrays, so it has no gradient
at all; ``differentiable=False`` reproduces that (the value is returned detached).

Clustering runs batched in torch on the training device: no scikit-learn, no host round
trip, no ``.item()``. Lloyd iterations from a deterministic farthest-point initialisation
replace scikit-learn's ``KMeans(n_init=10, random_state=0)``; the clustering needs no
gradient and is computed on detached values.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from tapkit.components.rigidity import RigidityPrior
from tapkit.models.config import KMeansARAPConfig

_FORMS = ("distance", "reference")


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis with a zero (not NaN) gradient at 0."""
    return v.square().sum(dim=-1).clamp_min(1e-20).sqrt()


def select_points(tool: torch.Tensor, max_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``max_points`` tool points of each pair, compacted to the front.

    Args:
        tool: bool [B, N].
        max_points: P_max.

    Returns:
        index long [B, P] into N, and valid bool [B, P], with P = min(N, P_max).
    """
    order = torch.argsort((~tool).to(torch.int32), dim=1, stable=True)
    p = min(tool.shape[1], max_points)
    index = order[:, :p]
    valid = torch.arange(p, device=tool.device)[None, :] < tool.sum(dim=1, keepdim=True)
    return index, valid


def kmeans(
    features: torch.Tensor, valid: torch.Tensor, clusters: int, iterations: int
) -> torch.Tensor:
    """Batched K-means (Lloyd) with a deterministic farthest-point initialisation.

    The first centre is the valid point farthest from the valid points' mean, each next one
    the valid point farthest from the centres so far; then ``iterations`` rounds of assign
    and update (an emptied cluster keeps its centre). Fixed shapes and iteration counts: no
    host synchronisation.

    Args:
        features: float [B, P, D].
        valid: bool [B, P], the points to cluster (others get label 0 and are ignored).
        clusters: K.
        iterations: Lloyd rounds.

    Returns:
        labels long [B, P] in [0, K).
    """
    features = features.detach()
    b, p, d = features.shape
    validf = valid.to(features.dtype)[..., None]
    count = validf.sum(dim=1).clamp_min(1.0)  # [B, 1]
    mean = (features * validf).sum(dim=1) / count  # [B, D]
    # A fill, not torch.tensor(...): a Python scalar copied to the GPU would synchronise.
    neg_inf = features.new_full((), -math.inf)
    cluster_ids = torch.arange(clusters, device=features.device)

    def farthest(distance: torch.Tensor) -> torch.Tensor:
        idx = torch.where(valid, distance, neg_inf).argmax(dim=1)  # [B]
        return features.gather(1, idx[:, None, None].expand(b, 1, d))[:, 0]

    centres = [farthest((features - mean[:, None]).square().sum(-1))]
    nearest = (features - centres[0][:, None]).square().sum(-1)
    for _ in range(1, clusters):
        centres.append(farthest(nearest))
        nearest = torch.minimum(nearest, (features - centres[-1][:, None]).square().sum(-1))
    centres = torch.stack(centres, dim=1)  # [B, K, D]

    def assign(c: torch.Tensor) -> torch.Tensor:
        return torch.cdist(features, c, compute_mode="donot_use_mm_for_euclid_dist").argmin(-1)

    for _ in range(iterations):
        onehot = (assign(centres)[..., None] == cluster_ids).to(features.dtype) * validf
        sizes = onehot.sum(dim=1)[..., None]  # [B, K, 1]; onehot is [B, P, K]
        sums = onehot.transpose(1, 2) @ features  # [B, K, D]
        centres = torch.where(sizes > 0, sums / sizes.clamp_min(1.0), centres)
    return torch.where(valid, assign(centres), 0)


class KMeansARAP(RigidityPrior):
    """The K-means ARAP rigidity prior.

    Args:
        config: :class:`~tapkit.models.config.KMeansARAPConfig`.
    """

    def __init__(self, config: KMeansARAPConfig) -> None:
        super().__init__(config)
        if config.form not in _FORMS:
            raise ValueError(f"KMeansARAP form must be one of {_FORMS}, got {config.form!r}")
        if config.clusters < 1:
            raise ValueError(f"KMeansARAP needs clusters >= 1, got {config.clusters}")

    def forward(self, x_i: torch.Tensor, x_j: torch.Tensor, tool: torch.Tensor) -> torch.Tensor:
        """The prior for a batch of pairs.

        Args:
            x_i: float [B, N, 3], composited points in frame i.
            x_j: float [B, N, 3], the same points mapped to frame j.
            tool: bool [B, N], the instrument points (the only ones constrained).

        Returns:
            Scalar: the mean over within-cluster point pairs; 0 without any such pair.
            Detached when ``config.differentiable`` is False.
        """
        if not self.config.differentiable:
            with torch.no_grad():
                return self._loss(x_i.detach(), x_j.detach(), tool)
        return self._loss(x_i, x_j, tool)

    def _loss(self, x_i: torch.Tensor, x_j: torch.Tensor, tool: torch.Tensor) -> torch.Tensor:
        index, valid = select_points(tool.to(torch.bool), self.config.max_points)
        gather = index[..., None].expand(*index.shape, x_i.shape[-1])
        a, b = x_i.gather(1, gather), x_j.gather(1, gather)  # [B, P, 3]
        features = torch.cat([a - b, a, b], dim=-1)
        labels = kmeans(features, valid, self.config.clusters, self.config.iterations)

        p = index.shape[1]
        upper = torch.ones(p, p, dtype=torch.bool, device=tool.device).triu(diagonal=1)
        pairs = (
            upper
            & valid[:, :, None]
            & valid[:, None, :]
            & (labels[:, :, None] == labels[:, None, :])
        )  # [B, P, P]
        if self.config.form == "distance":
            d_i = _safe_norm(a[:, :, None] - a[:, None, :])
            d_j = _safe_norm(b[:, :, None] - b[:, None, :])
            cost = (d_i - d_j).abs()
        else:
            motion = (a - b).abs()
            cost = _safe_norm(motion[:, :, None] - motion[:, None, :])
        count = pairs.sum().to(cost.dtype)
        return torch.where(pairs, cost, 0.0).sum() / count.clamp_min(1.0)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.config.name,
            "differentiable": bool(self.config.differentiable),
            "form": self.config.form,
            "clusters": self.config.clusters,
        }
