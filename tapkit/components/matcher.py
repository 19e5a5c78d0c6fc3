"""Kind ``matcher``: a long-range matcher between distant frames."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from tapkit.types import Matches


class Matcher(ABC):
    """Sparse correspondences between two frames, however far apart in time."""

    def __init__(self, config: Any, device: str = "cpu") -> None:
        self.config = config
        self.device = device

    @abstractmethod
    def __call__(self, image_i: np.ndarray, image_j: np.ndarray) -> Matches:
        """Match two frames.

        Args:
            image_i: uint8 [H, W, 3], RGB.
            image_j: uint8 [H, W, 3], RGB (same size).

        Returns:
            :class:`~tapkit.types.Matches` in pixels of the given frames (x, y), scores in
            [0, 1]. May be empty, never ``None``.
        """

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name}
