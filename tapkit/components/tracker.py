"""Kind ``tracker``: a complete tracking method."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

from tapkit.types import Queries, Tracks

if TYPE_CHECKING:
    from tapkit.run import RunContext


class Tracker(ABC):
    """Turns a clip and queries into tracks.

    Test-time-optimisation methods (``tto``) and direct trackers (``flow_chain``) share this
    contract, so every method is evaluated and visualised by the same code.
    """

    def __init__(self, config: Any) -> None:
        self.config = config

    @abstractmethod
    def track(self, context: RunContext, queries: Queries) -> Tracks:
        """Track ``queries`` through ``context.clip``.

        Args:
            context: the run: clip (at working resolution), built components, run dir,
                device, stage timer and the record of components that ran.
            queries: points in pixels of the working-resolution frames.

        Returns:
            Tracks [N, T] in the same pixels.
        """

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name}
