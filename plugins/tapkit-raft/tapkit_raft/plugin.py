"""The hook implementations of tapkit-raft (the module named by its ``tapkit`` entry point).

Light on purpose: it imports the config dataclass only. The model class is named by a dotted
string and imported when a run builds ``flow=raft``.
"""

from __future__ import annotations

from tapkit.hookspecs import hookimpl
from tapkit_raft import __version__
from tapkit_raft.config import RAFTConfig

__all__ = ["__version__", "tapkit_register_components"]


@hookimpl
def tapkit_register_components(registry) -> None:
    registry.add(
        "flow",
        "raft",
        RAFTConfig,
        "tapkit_raft._core.RAFTFlow",
        "RAFT optical flow (torchvision raft_large / raft_small), local checkpoint",
    )
