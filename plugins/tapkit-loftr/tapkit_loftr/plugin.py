"""The hook implementations of tapkit-loftr (the module named by its ``tapkit`` entry point).

Light on purpose: it imports the config dataclass only. The matcher class is named by a
dotted string and imported when a run builds ``matcher=loftr``.
"""

from __future__ import annotations

from tapkit.hookspecs import hookimpl
from tapkit_loftr import __version__
from tapkit_loftr.config import LoFTRConfig

__all__ = ["__version__", "tapkit_register_components"]


@hookimpl
def tapkit_register_components(registry) -> None:
    registry.add(
        "matcher",
        "loftr",
        LoFTRConfig,
        "tapkit_loftr._core.LoFTRMatcher",
        "LoFTR detector-free matching (kornia), local checkpoint, coordinates in frame pixels",
    )
