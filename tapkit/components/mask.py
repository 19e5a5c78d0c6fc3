"""Kind ``mask``: instrument (tool) masks for every frame."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from tapkit.types import Clip


class MaskProvider(ABC):
    """Binary tool masks of a clip."""

    def __init__(self, config: Any, device: str = "cpu") -> None:
        self.config = config
        self.device = device

    @abstractmethod
    def __call__(self, clip: Clip) -> np.ndarray:
        """Tool masks of every frame.

        Args:
            clip: the clip; ``clip.masks`` holds masks read with the data, if any.

        Returns:
            bool [T, H, W], True on instruments.
        """

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name}
