"""The config of ``matcher=orb``: one field per option, each with its meaning."""

from __future__ import annotations

from dataclasses import dataclass

from tapkit.components.base import ComponentConfig


@dataclass
class ORBConfig(ComponentConfig):
    """ORB keypoints with Hamming brute-force mutual matching."""

    name: str = "orb"  # the option name: matcher=orb
    max_features: int = 1500  # keypoints per frame
    max_hamming: int = 48  # reject matches with a larger descriptor distance (0-256)
