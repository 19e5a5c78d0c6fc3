"""Kind ``rigidity``: a rigidity prior on lifted 3-D tool points."""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import torch
from torch import nn


class RigidityPrior(nn.Module):
    """A loss that is small when tool points move rigidly between two frames."""

    def __init__(self, config: Any) -> None:
        super().__init__()
        self.config = config

    @abstractmethod
    def forward(self, x_i: torch.Tensor, x_j: torch.Tensor, tool: torch.Tensor) -> torch.Tensor:
        """The prior for a batch of frame pairs.

        Args:
            x_i: float [B, N, 3], composited 3-D points in frame i's local space.
            x_j: float [B, N, 3], the same points mapped to frame j.
            tool: bool [B, N], True for points on instruments (only they are constrained).

        Returns:
            A scalar tensor; it must carry gradient to ``x_i`` and ``x_j`` unless the
            component says otherwise in :meth:`describe` (``"differentiable": False``).
        """

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name}
