"""The options of ``matcher=loftr``: no torch here, so listing plugins stays fast."""

from __future__ import annotations

from dataclasses import dataclass

from tapkit.components.base import WeightedConfig


@dataclass
class LoFTRConfig(WeightedConfig):
    """LoFTR (Sun et al. 2021), kornia's implementation: the long-range matcher of SurgMotion.

    ``checkpoint: auto`` reads the file kornia itself caches for ``variant``, e.g.
    ``$TORCH_HOME/hub/checkpoints/loftr_outdoor.ckpt``; nothing is ever downloaded. Matches are
    returned in pixels of the frames given (the reference leaves them in its resized frame).
    """

    name: str = "loftr"
    checkpoint: str | None = "auto"  # "auto" (kornia's cache file), a .ckpt path, or null
    fallback: str | None = "sift"  # weight-free matcher run instead when the checkpoint is missing
    device: str = "auto"  # "auto" (the run's device), "cpu" or "cuda[:N]"
    variant: str = "outdoor"  # "outdoor" (MegaDepth, as the reference), "indoor" or "indoor_new"
    confidence_threshold: float = 0.5  # keep matches scored above this (reference: > 0.5)
    coarse_threshold: float = 0.2  # LoFTR's own coarse-match threshold (0 for random weights)
    resize_to: int | None = None  # long side (px) to match at; null = frame size (sides -> x8)
    max_matches: int | None = 2000  # keep the most confident matches; null = all of them
