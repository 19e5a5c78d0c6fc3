"""Config dataclasses of the built-in flow, matcher, mask and rigidity-"none" components
(the trackers' are in :mod:`tapkit.trackers.config`, the loss terms' in
:mod:`tapkit.engine.config`).

Light on purpose (no torch, no cv2): the plugin module imports these at start-up; the
component classes live in their own modules and are imported when a run builds them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from tapkit.components.base import ComponentConfig


def weight_free_description(config: ComponentConfig, leave_out: tuple[str, ...] = ()) -> dict:
    """``describe()`` of a weight-free component: its config's fields in order (``name``
    first) except ``leave_out``, and ``"checkpoint": "none"``.

    What it returns is part of the preprocessing cache key, so a field that cannot change the
    result (a thread count) belongs in ``leave_out``.
    """
    described: dict[str, Any] = {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(config)
        if f.name not in leave_out
    }
    described["checkpoint"] = "none"
    return described

# Flow supervisors -------------------------------------------------------------------------


@dataclass
class DISConfig(ComponentConfig):
    """OpenCV's DIS optical flow (Kroeger et al. 2016): fast, weight-free, robust."""

    name: str = "dis"
    preset: str = "medium"  # "ultrafast", "fast" or "medium" (cv2.DISOPTICAL_FLOW_PRESET_*)
    finest_scale: int | None = None  # override the preset's finest pyramid level (0 = full res)
    variational_iterations: int | None = None  # override the preset's refinement iterations
    use_spatial_propagation: bool = True  # DIS spatial propagation of patch flows
    threads: int = 0  # cv2 threads for the batch loop (0 = OpenCV default)


@dataclass
class FarnebackConfig(ComponentConfig):
    """OpenCV's Farneback polynomial-expansion flow (breaks on large motion)."""

    name: str = "farneback"
    pyr_scale: float = 0.5  # image scale between pyramid levels
    levels: int = 5  # number of pyramid levels
    winsize: int = 15  # averaging window size
    iterations: int = 3  # iterations at each level
    poly_n: int = 7  # neighbourhood of the polynomial expansion
    poly_sigma: float = 1.5  # Gaussian sigma of the expansion


# Long-range matchers ----------------------------------------------------------------------


@dataclass
class SIFTConfig(ComponentConfig):
    """OpenCV SIFT with mutual nearest neighbours, Lowe's ratio test and a local-motion check
    suited to deforming scenes (no global homography: tissue is not planar or rigid)."""

    name: str = "sift"
    max_features: int = 2000  # keypoints detected per frame (strongest first)
    ratio: float = 0.8  # Lowe's ratio test threshold
    mutual: bool = True  # keep only mutual nearest neighbours
    local_consistency: bool = True  # drop matches whose motion disagrees with their neighbours'
    neighbours: int = 8  # neighbours used by the local-consistency check
    consistency_px: float = 12.0  # max deviation from the neighbours' median motion, pixels
    contrast_threshold: float = 0.02  # SIFT detector contrast threshold (lower = more points)


@dataclass
class NoMatcherConfig(ComponentConfig):
    """No long-range matches (the long-term loss is then off)."""

    name: str = "none"


# Mask providers ---------------------------------------------------------------------------


@dataclass
class FileMasksConfig(ComponentConfig):
    """Tool masks from files: the clip's own masks (a dataset's mask/ folder, or
    data.masks=<folder>), or the folder given here."""

    name: str = "files"
    path: str | None = None  # a mask folder (one PNG per frame, sorted); null = the clip's masks
    threshold: int = 127  # mask pixel > threshold is a tool (RGB masks are summed first)


@dataclass
class ColorMasksConfig(ComponentConfig):
    """A classical instrument segmenter: metallic, low-saturation regions against red tissue,
    cleaned morphologically."""

    name: str = "color"
    max_saturation: float = 0.30  # HSV saturation (0-1) below which a pixel may be metal
    min_value: float = 0.12  # HSV value (0-1) above which (too dark is shadow, not metal)
    max_redness: float = 0.12  # max (r - max(g, b)) in [0, 1]: tissue is red, metal is not
    open_radius: int = 2  # morphological opening radius, pixels (removes speckle)
    close_radius: int = 4  # morphological closing radius, pixels (fills the shaft)
    min_area_fraction: float = 0.005  # drop components smaller than this fraction of the frame
    temporal_window: int = 1  # median over this many frames (1 = per frame)
    border_connected: bool = False  # keep only components touching the frame border
    fill_holes: bool = True  # fill background holes enclosed by a tool region
    work_width: int = 640  # segment at this width (radii are pixels at it); 0 = native size


@dataclass
class NoMasksConfig(ComponentConfig):
    """No tool masks: every point is tissue to the mask and rigidity terms (they are off)."""

    name: str = "none"


# Rigidity prior "none" ---------------------------------------------------------


@dataclass
class NoRigidityConfig(ComponentConfig):
    """No rigidity prior."""

    name: str = "none"
