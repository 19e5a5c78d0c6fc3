"""Config dataclasses of the built-in flow, matcher and mask components.

Light on purpose (no torch, no cv2): the plugin module imports these at start-up; the
component classes live in their own modules and are imported when a run builds them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from tapkit.components.base import ComponentConfig
from tapkit.tools.config import ToolMotionConfig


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


# Rigidity prior / trackers "none" ---------------------------------------------------------


@dataclass
class NoRigidityConfig(ComponentConfig):
    """No rigidity prior."""

    name: str = "none"


@dataclass
class FlowChainConfig(ComponentConfig):
    """Chained optical flow with a forward-backward occlusion test (the paper's "RAFT" row
    when flow=raft)."""

    name: str = "flow_chain"
    cycle_threshold: float = 3.0  # px: forward-backward error above this marks occlusion
    relative_threshold: float = 0.05  # ... or above this fraction of the flow magnitudes
    reacquire: bool = True  # keep chaining through short occlusions at the predicted position
    batch_pairs: int = 8  # frame pairs per flow-supervisor call
    backward: bool = True  # also track to frames before the query frame


@dataclass
class MFTConfig(ComponentConfig):
    """MFT (Neoral et al., WACV 2024) over any flow component, with weight-free uncertainty and
    occlusion from the forward-backward check (tapkit.trackers.mft)."""

    name: str = "mft"
    deltas: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16, 32])  # frame gaps of the
    #   reference frames t - delta each frame's candidates start from; must include 1
    from_query: bool = True  # also a candidate by direct flow from the query frame (MFT's
    #   "delta = infinity"): costs 2 (T - 1) flows per distinct query frame
    occlusion_threshold: float = 3.0  # px: a step whose forward-backward error is above this
    relative_threshold: float = 0.05  # ... plus this fraction of |f| + |b| is occluded
    step_variance: float = 1.0  # px^2: variance every flow step adds besides the squared
    #   forward-backward error, so that of equally consistent chains the shortest wins
    appearance_threshold: float | None = 0.5  # a step is also occluded where the zero-mean
    #   normalised cross-correlation of grey patches at both ends is below this (null: off);
    #   it catches flows that are wrong in both directions alike, which the cycle check passes
    appearance_patch: int = 7  # side of the square patches compared, px (odd)
    appearance_flat_std: float = 0.02  # patches with a grey std (in [0, 1]) under this carry no
    #   evidence: a step between two flat patches passes the appearance check
    max_disagreement: float | None = 6.0  # px: while the step from the previous frame is not
    #   occluded, drop far candidates landing further than this from it (null: pure MFT)
    uncertainty_threshold: float | None = None  # px: report a point occluded where the standard
    #   deviation of its chosen chain exceeds this (null: never)
    batch_pairs: int = 8  # ordered pairs per flow-supervisor call


@dataclass
class TTOConfig(ComponentConfig):
    """Test-time optimisation (OmniMotion / SurgMotion). Its training, loss and rendering
    options are the top-level ``train``, ``loss`` and ``render`` nodes (tapkit.engine.config)."""

    name: str = "tto"
    occlusion_threshold: float = 0.99  # occlusion score above this = occluded (reference 0.99)
    query_batch: int = 256  # query points per inference batch
    # Occlusion from the tool masks, added to the depth-order test (tapkit.engine.occlusion):
    # "off" (the reference), "tissue" (tissue points landing on a tool are hidden by it) or
    # "all" (also tool points landing off every tool). Needs a mask provider.
    mask_occlusion: str = "off"
    mask_occlusion_px: int = 2  # margin: tissue inside the mask eroded by it, tools outside dilated
    # Lift each query from its own depth layer: tool queries (on a tool mask in their frame)
    # from the ray's samples in front of loss.layer_split, tissue queries from those behind it
    # (tapkit.engine.inference.track_points). For runs trained with the layer prior
    # (loss.layers); needs a mask provider.
    layered_lift: bool = False


@dataclass
class ToolChainConfig(ComponentConfig):
    """Instruments carried by their estimated 2-D motion (tapkit.tools.motion), tissue by the
    flow chain on tissue-only flow, occlusion from the tool masks' depth order (issue 13)."""

    name: str = "tool_chain"
    motion: ToolMotionConfig = field(default_factory=ToolMotionConfig)  # the tool-motion estimate
    query_radius_px: int = 2  # a query this close to an instance's mask is on that instrument
    tool_occlusion_px: int = 2  # a tool point off its instance's mask grown by this is hidden (-1: off)
    tissue_occlusion_px: int = 1  # a tissue point on the tool mask shrunk by this is hidden
    fill_dilate_px: int = 3  # tissue flow: flow within this of a tool is replaced ...
    fill_sigma_px: float = 12.0  # ... by a Gaussian average of the tissue flow around it
    cycle_threshold: float = 3.0  # tissue flow chain: as flow_chain.cycle_threshold
    relative_threshold: float = 0.05  # as flow_chain.relative_threshold
    reacquire: bool = True  # as flow_chain.reacquire
    batch_pairs: int = 8  # frame pairs per flow-supervisor call

    def flow_chain_config(self) -> FlowChainConfig:
        """The flow-chain options the tissue queries run with."""
        return FlowChainConfig(
            cycle_threshold=self.cycle_threshold, relative_threshold=self.relative_threshold,
            reacquire=self.reacquire, batch_pairs=self.batch_pairs,
        )
