"""What every component config has in common."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ComponentConfig:
    """Base of every component config dataclass.

    Subclasses set ``name`` to their option name and add one documented field per option.
    """

    name: str = ""  # the option name in its config group, e.g. "dis" for flow=dis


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
