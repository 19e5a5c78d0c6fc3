"""What every component config has in common."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

#: The size every component falls back to when the run's ``size`` is not in its table: the
#: reference's sizes.
DEFAULT_SIZE = "paper"


@dataclass
class ComponentConfig:
    """Base of every component config dataclass.

    Subclasses set ``name`` to their option name and add one documented field per option.

    Sizes: a component whose cost depends on widths or counts lists them per size in
    :attr:`SIZES` (``{"paper": {...}, "fast": {...}, "test": {...}}``) and declares those
    fields ``None`` by default. The run's top-level ``size`` (set by ``preset=``) fills every
    field still ``None`` (:meth:`sized`), so a preset never writes a component's own keys and
    any component composes with any preset; a value the user sets wins.
    """

    #: size name -> {field: value} for the fields left None (see above).
    SIZES: ClassVar[dict[str, dict[str, Any]]] = {}

    name: str = ""  # the option name in its config group, e.g. "dis" for flow=dis

    def sized(self, size: str | None = None) -> ComponentConfig:
        """This config with its ``None`` size fields filled from :attr:`SIZES` for ``size``
        (its :data:`DEFAULT_SIZE` row when ``size`` is None or not in the table)."""
        if not self.SIZES:
            return self
        row = self.SIZES.get(size or DEFAULT_SIZE, self.SIZES.get(DEFAULT_SIZE, {}))
        fill = {k: v for k, v in row.items() if getattr(self, k) is None}
        return dataclasses.replace(self, **fill) if fill else self


@dataclass
class WeightedConfig(ComponentConfig):
    """Base config of a component that loads a checkpoint.

    ``checkpoint`` is ``"auto"`` (the library's usual cache location), a path to a local
    file, or ``None`` (random weights: for tests and for training from scratch). When the
    file is not found: a path the user gave stops the run with an error that names it and
    where to get the file; with ``"auto"`` the run substitutes ``fallback`` (a weight-free
    component of the same kind) if one is named, records the substitution in metrics.json and
    logs a warning with the same advice, and with ``fallback: null`` it stops with that error.
    """

    checkpoint: str | None = "auto"  # "auto" (library cache), a file path, or null (random)
    fallback: str | None = None  # weight-free component to run if the checkpoint is missing
    device: str = "auto"  # "auto" (the run's device), "cpu" or "cuda[:N]"
