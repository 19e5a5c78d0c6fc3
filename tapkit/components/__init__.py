"""The abstract base of each component kind, with its contract, and what a plugin needs.

One module per kind: :mod:`.flow`, :mod:`.matcher`, :mod:`.mask`, :mod:`.deformation`,
:mod:`.rigidity`, :mod:`.tracker`; :mod:`.weights` finds checkpoints for weighted ones. A
plugin author imports everything from here::

    from tapkit.components import ComponentConfig, Matcher, Matches

The bases of ``flow``, ``deformation`` and ``rigidity`` import torch, so every name but the
config bases is resolved on first access (PEP 562): ``import tapkit.components`` (which every
plugin's light ``plugin.py`` does, for :class:`ComponentConfig`) stays free of torch and numpy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from tapkit.components.base import ComponentConfig, WeightedConfig

if TYPE_CHECKING:  # what the lazy names below resolve to, for type checkers and IDEs
    from tapkit.components.deformation import DeformationModel
    from tapkit.components.flow import FlowSupervisor
    from tapkit.components.mask import MaskProvider
    from tapkit.components.matcher import Matcher
    from tapkit.components.rigidity import RigidityPrior
    from tapkit.components.tracker import Tracker
    from tapkit.components.weights import MissingWeights, find_checkpoint, load_checkpoint
    from tapkit.types import Clip, Matches, Queries, Tracks

#: Public name -> the module that defines it (imported when the name is first used).
_LAZY: dict[str, str] = {
    "FlowSupervisor": "tapkit.components.flow",
    "Matcher": "tapkit.components.matcher",
    "MaskProvider": "tapkit.components.mask",
    "DeformationModel": "tapkit.components.deformation",
    "RigidityPrior": "tapkit.components.rigidity",
    "Tracker": "tapkit.components.tracker",
    "MissingWeights": "tapkit.components.weights",
    "find_checkpoint": "tapkit.components.weights",
    "load_checkpoint": "tapkit.components.weights",
    # The data types the bases take and return (defined once, in tapkit.types).
    "Clip": "tapkit.types",
    "Matches": "tapkit.types",
    "Queries": "tapkit.types",
    "Tracks": "tapkit.types",
}

# Spelt out (not built from _LAZY) so that linters and type checkers read it.
__all__ = [
    "Clip",
    "ComponentConfig",
    "DeformationModel",
    "FlowSupervisor",
    "MaskProvider",
    "Matcher",
    "Matches",
    "MissingWeights",
    "Queries",
    "RigidityPrior",
    "Tracker",
    "Tracks",
    "WeightedConfig",
    "find_checkpoint",
    "load_checkpoint",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
