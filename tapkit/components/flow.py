"""Kind ``flow``: an optical-flow supervisor between frame pairs."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch


class FlowSupervisor(ABC):
    """Dense optical flow from frame i to frame j.

    Subclasses take their config dataclass as the only constructor argument (plus
    ``device``) and implement :meth:`__call__`. Batched: a call computes B pairs at once on
    :attr:`device`.
    """

    def __init__(self, config: Any, device: str | torch.device = "cpu") -> None:
        self.config = config
        self.device = torch.device(device)

    @abstractmethod
    def __call__(self, images_i: torch.Tensor, images_j: torch.Tensor) -> torch.Tensor:
        """Flow from each image in ``images_i`` to the same-index image in ``images_j``.

        Args:
            images_i: uint8 [B, H, W, 3], RGB.
            images_j: uint8 [B, H, W, 3], RGB.

        Returns:
            float32 [B, H, W, 2] on :attr:`device`: (dx, dy) in pixels, so pixel (x, y) of
            image i moves to (x + dx, y + dy) in image j.
        """

    def describe(self) -> dict[str, Any]:
        """What ran, for metrics.json: at least ``name``; weighted ones add ``checkpoint``."""
        return {"name": self.config.name}
