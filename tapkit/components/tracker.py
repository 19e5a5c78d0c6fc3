"""Kind ``tracker``: a complete tracking method.

The run hands a tracker everything it asked for and takes its tracks back; a tracker never
reaches up into the run. It says what it uses with two class attributes:

- :attr:`Tracker.uses`: the component kinds the run builds for it (``("flow",)`` for a flow
  chain; ``("flow", "matcher", "mask", "deformation", "rigidity", "loss")`` for test-time
  optimisation), passed built in :attr:`TrackInputs.components` (``loss``: the list of the
  run's loss terms);
- :attr:`Tracker.needs_supervision`: the run preprocesses the clip with its flow, matcher and
  mask components (cached: :mod:`tapkit.preprocess`) and passes the result as
  :attr:`TrackInputs.supervision`.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tapkit.types import Clip, Queries, Tracks

if TYPE_CHECKING:
    from tapkit.pipeline.settings import RunSettings


@dataclass
class TrackInputs:
    """What a tracker works from: explicit inputs, and two sinks for what it reports.

    Attributes:
        clip: the clip at working resolution (what the tracker tracks in).
        components: kind -> the built component, for each kind in :attr:`Tracker.uses`
            (``None`` for a ``none`` option; ``"loss"`` -> a list of loss terms).
        settings: the run's typed settings (train, render, preprocess ... nodes, the seed, the
            device, the cache dir, whether to show progress).
        run_dir: the run's output folder (checkpoints and logs go below it).
        supervision: the preprocessing result when :attr:`Tracker.needs_supervision`.
        stage: ``with inputs.stage("name"):`` times a stage into metrics.json's ``timing``.
        runtime: how the work ran (e.g. the precision chosen), written into metrics.json's
            ``runtime``.
    """

    clip: Clip
    components: dict[str, Any]
    settings: RunSettings
    run_dir: Path
    supervision: Any = None
    stage: Callable[[str], contextlib.AbstractContextManager[None]] = field(
        default=lambda name: contextlib.nullcontext())
    runtime: dict[str, Any] = field(default_factory=dict)

    @property
    def device(self) -> str:
        """The run's device ("cpu" or "cuda[:N]"), resolved."""
        return self.settings.device

    @property
    def progress(self) -> bool:
        """Whether to show progress bars."""
        return self.settings.progress


class Tracker(ABC):
    """Turns a clip and queries into tracks.

    Test-time-optimisation methods (``tto``) and direct trackers (``flow_chain``) share this
    contract, so every method is evaluated and visualised by the same code.
    """

    #: Component kinds the run builds and passes in ``inputs.components``.
    uses: tuple[str, ...] = ()
    #: The run passes the cached preprocessing of the clip as ``inputs.supervision``.
    needs_supervision: bool = False

    def __init__(self, config: Any) -> None:
        self.config = config

    @abstractmethod
    def track(self, inputs: TrackInputs, queries: Queries) -> Tracks:
        """Track ``queries`` through ``inputs.clip``.

        Args:
            inputs: the clip (at working resolution), the components and supervision asked
                for, the settings, the run dir, and the stage timer / runtime record.
            queries: points in pixels of the working-resolution frames.

        Returns:
            Tracks [N, T] in the same pixels.
        """

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name}
