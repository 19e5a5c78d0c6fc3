"""The hook implementations of tapkit-sam (the module named by its ``tapkit`` entry point).

Light on purpose: it imports the config dataclass only. The mask provider is named by a
dotted string and imported when a run builds ``mask=sam``.
"""

from __future__ import annotations

from tapkit.hookspecs import hookimpl
from tapkit_sam import __version__
from tapkit_sam.config import SAMConfig

__all__ = ["__version__", "tapkit_register_components"]


@hookimpl
def tapkit_register_components(registry) -> None:
    registry.add(
        "mask",
        "sam",
        SAMConfig,
        "tapkit_sam._core.SAMMasks",
        "SAM / MedSAM box-prompted tool masks carried through the video, local checkpoint",
    )
