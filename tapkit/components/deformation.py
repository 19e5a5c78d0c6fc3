"""Kind ``deformation``: the frame <-> canonical bijections and the canonical field."""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import torch
from torch import nn


class DeformationModel(nn.Module):
    """A quasi-3D canonical volume with an invertible map per frame.

    Points are pseudo-3D (x_n, y_n, z): normalised pixel coordinates in [-1, 1] and a
    pseudo-depth z. Constructed as ``Model(config, num_frames=T)``.
    """

    def __init__(self, config: Any, num_frames: int) -> None:
        super().__init__()
        self.config = config
        self.num_frames = num_frames

    @abstractmethod
    def to_canonical(self, x: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Map local points of frame ``frames[b]`` to the canonical volume.

        Args:
            x: float [B, P, 3], points in each frame's local space.
            frames: long [B], the frame index of each batch row.

        Returns:
            float [B, P, 3], canonical points.
        """

    @abstractmethod
    def from_canonical(self, x: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """The exact inverse of :meth:`to_canonical`; same shapes."""

    @abstractmethod
    def canonical_field(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Colour and density at canonical points.

        Args:
            x: float [..., 3], canonical points.

        Returns:
            rgb float [..., 3] in [0, 1], and density sigma float [...] >= 0.
        """

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name, "parameters": sum(p.numel() for p in self.parameters())}
