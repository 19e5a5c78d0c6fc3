"""The options of ``mask=sam``: no torch here, so listing plugins stays fast."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tapkit.components.base import WeightedConfig


@dataclass
class SAMConfig(WeightedConfig):
    """SAM (Kirillov et al. 2023) or MedSAM (Ma et al. 2024), prompted with boxes and carried
    through the video: the first frame's boxes come from ``prompt``, each next frame is
    prompted with the dilated boxes of the objects found in the previous one, and a lost
    object is re-seeded from the colour segmenter (``mask=color``).

    ``checkpoint: auto`` reads ``$TORCH_HOME/hub/checkpoints/medsam_vit_b.pth`` for
    ``variant: medsam`` (the SurgMotion paper's choice) or the official SAM file of
    ``model_type`` for ``variant: sam`` (``sam_vit_b_01ec64.pth`` ...); nothing is downloaded.
    """

    name: str = "sam"
    checkpoint: str | None = "auto"  # "auto" (torch hub checkpoints/), a .pth path, or null
    fallback: str | None = "files,color"  # used instead when the checkpoint is missing: the
    #                                        clip's own masks if it has them, else colour
    device: str = "auto"  # "auto" (the run's device), "cpu" or "cuda[:N]"
    variant: str = "medsam"  # "medsam" (MedSAM weights and preprocessing) or "sam"
    model_type: str = "vit_b"  # SAM image encoder: vit_b, vit_l or vit_h (MedSAM: vit_b only)
    prompt: str = "auto"  # first-frame boxes from: "mask" (clip masks), "boxes", "color"; "auto":
    # the clip's masks when it has them, else the colour segmenter
    boxes: list[Any] | None = None  # prompt=boxes: [[x0, y0, x1, y1], ...] in frame-0 pixels
    box_margin: float = 8.0  # pixels added on each side of a carried box (room for motion)
    min_area_fraction: float = 0.0005  # an object smaller than this fraction of the frame is lost
    reseed: bool = True  # re-seed lost objects (or an empty frame) from the colour segmenter
    reseed_every: int = 0  # also look for new objects every N frames (0: only on a loss)
    max_objects: int = 8  # at most this many boxes are carried (largest first)
    color: dict[str, Any] = field(default_factory=dict)  # options of the seeding colour segmenter
    image_size: int = 1024  # encoder input side (SAM/MedSAM: 1024; smaller is faster, coarser)
    encoder: str = "vit"  # "vit" (model_type) or "tiny": a 1-block encoder for tests only
