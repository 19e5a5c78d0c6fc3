"""What one training step sees (:class:`PairBatch`) and what its forward pass gives
(:class:`PairOutputs`). Shared by the data module, the forward pass and the losses."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass
class PairBatch:
    """B frame pairs (i, j), N points each, sampled in frame i.

    Attributes:
        frames_i: long [B], the query frame of each pair.
        frames_j: long [B], the target frame.
        xy_i: float [B, N, 2], (x, y) pixels in frame i.
        xy_j: float [B, N, 2], (x, y) pixels in frame j: the supervisor's target (flow, or a
            long-range match where ``is_match``).
        rgb_i: float [B, N, 3], colour of frame i at ``xy_i``, in [0, 1].
        weight: float [B, N], per-point weight (the pair's interval decay, covisibility).
        flow_valid: bool [B, N], the preprocessing's validity of the target (cycle-consistent,
            occluded-but-reliable, or adjacent frames); True for matches.
        is_match: bool [B, N], True for long-range match points (the long-term loss).
        tool_i: float [B, N], tool-mask value of frame i at ``xy_i`` in [0, 1] (0 without masks).
        tool_field_j: float [B, H, W] or None, frame j's tool-mask target field for the mask
            loss (the binary mask for the reference loss; a distance-based field otherwise).
        height: frame height H in pixels.
        width: frame width W in pixels.
    """

    frames_i: torch.Tensor
    frames_j: torch.Tensor
    xy_i: torch.Tensor
    xy_j: torch.Tensor
    rgb_i: torch.Tensor
    weight: torch.Tensor
    flow_valid: torch.Tensor
    is_match: torch.Tensor
    tool_i: torch.Tensor
    tool_field_j: torch.Tensor | None
    height: int
    width: int

    def to(self, device: torch.device | str) -> PairBatch:
        """The batch with every tensor on ``device`` (non-blocking where possible)."""
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                value = value.to(device, non_blocking=True)
            moved[f.name] = value
        return PairBatch(**moved)


@dataclass
class PairOutputs:
    """The forward pass of a :class:`PairBatch` (K samples per ray).

    Attributes:
        xy_j: float [B, N, 2], predicted pixel of each point in frame j.
        x_i: float [B, N, 3], composited point in frame i's local space.
        x_j: float [B, N, 3], composited point mapped to frame j's local space.
        in_range: bool [B, N], ``xy_j`` lies inside the frame.
        depths: float [B, N, K], the ray sample depths in frame i.
        weights: float [B, N, K], compositing weights along frame i's rays.
        samples_j: float [B, N, K, 3], every ray sample mapped to frame j.
        canonical: float [B, N, K, 3], every ray sample in the canonical volume.
        rgb: float [B, N, 3], rendered colour of frame i at ``xy_i``.
        corr_index: long [B, N, M] or None: with ``render.correspondence_samples`` = M < K,
            the samples of each ray that were mapped to frame j (``samples_j`` is then
            [B, N, M, 3], those samples only); None when every sample was.
    """

    xy_j: torch.Tensor
    x_i: torch.Tensor
    x_j: torch.Tensor
    in_range: torch.Tensor
    depths: torch.Tensor
    weights: torch.Tensor
    samples_j: torch.Tensor
    canonical: torch.Tensor
    rgb: torch.Tensor
    corr_index: torch.Tensor | None = None
