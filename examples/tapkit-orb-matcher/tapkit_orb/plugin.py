"""Hook implementations: light, no heavy imports; the class is named by a dotted string."""

from __future__ import annotations

from tapkit.hookspecs import hookimpl
from tapkit_orb.config import ORBConfig


@hookimpl
def tapkit_register_components(registry) -> None:
    registry.add("matcher", "orb", ORBConfig, "tapkit_orb._core.ORBMatcher",
                 "ORB + mutual Hamming matching (example plugin)")
