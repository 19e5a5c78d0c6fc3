"""Config dataclasses of the built-in trackers (light: no torch, no cv2)."""

from __future__ import annotations

from dataclasses import dataclass, field

from tapkit.components.base import ComponentConfig
from tapkit.tools.config import ToolMotionConfig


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
    recover_frames: int | None = None  # a chain that passed through an occlusion is reported
    #   visible again once its steps have been visible for this many frames, and then ranks
    #   after the clean chains and before those occluded now (null: never, MFT's)
    fallback: str = "variance"  # no clean candidate (every chain passed through an occlusion):
    #   the least uncertain one (variance, MFT's) or the chain from the previous frame (previous)
    batch_pairs: int = 8  # ordered pairs per flow-supervisor call


@dataclass
class TTOConfig(ComponentConfig):
    """Test-time optimisation (OmniMotion / SurgMotion). Its training, loss and rendering
    options are the top-level ``train``, ``loss`` and ``render`` nodes (tapkit.engine.config)."""

    name: str = "tto"
    occlusion_threshold: float = 0.99  # occlusion score above this = occluded (reference 0.99)
    # A point predicted outside the frame (by more than half a pixel) is occluded, score 2, as
    # TAP-Vid's ground truth marks out-of-view points and flow_chain / mft do; the reference
    # reports it by depth order alone (false: +experiment=reference).
    out_of_frame: bool = True  # out of the frame = occluded
    query_batch: int = 256  # query points per inference batch
    # Occlusion from the tool masks, added to the depth-order test (tapkit.engine.occlusion):
    # "off" (the reference), "tissue" (tissue points landing on a tool are hidden by it) or
    # "all" (also tool points landing off every tool). Needs a mask provider.
    mask_occlusion: str = "off"
    mask_occlusion_px: int = 2  # margin: tissue inside the mask eroded by it, tools outside dilated
    # Lift each query from its own depth layer: tool queries (on a tool mask in their frame)
    # from the ray's samples in front of render.layer_split, tissue queries from those behind it
    # (tapkit.engine.inference.track_points). For runs trained with the layer prior
    # (loss.layers); needs a mask provider.
    layered_lift: bool = False
    # Windowed optimisation (tapkit.trackers.windows): fit a clip longer than this many frames
    # as overlapping windows of it, one model each, stitched at the overlaps' middles; time
    # linear and memory flat in the clip's length.
    window: int | None = None  # frames per window; null: the whole clip in one fit
    window_overlap: int = 8  # frames consecutive windows share (the hand-offs are there)
    # train.steps: null, per window: "owned" gives each window train.steps_per_frame x the
    # frames it owns (seam to seam: the clip's steps shared out, so a windowed clip costs what
    # the whole-clip fit does); "window" resolves each as a clip of its W frames (15 x W: about
    # W / (W - overlap) times the steps). An explicit train.steps is per window.
    window_steps: str = "owned"  # "owned" or "window"


@dataclass
class ToolChainConfig(ComponentConfig):
    """Instruments carried by their estimated 2-D motion (tapkit.tools.motion), tissue by the
    flow chain on tissue-only flow, occlusion from the tool masks' depth order (issue 13)."""

    name: str = "tool_chain"
    # The tool-motion estimate, with the drift correction by the instruments' texture and
    # without articulating parts (tapkit.tools.parts, motion.parts=true): with the correction
    # the parts' accumulated residual flow brings the drift back -- tools AJ 43.4 without parts
    # and 38.5 with them on the bench's 9 clips, 44.1 and 39.4 on 10 held-out clips (without
    # the correction, with parts: 37.9 and 35.7; docs/results.md).
    motion: ToolMotionConfig = field(default_factory=ToolMotionConfig)
    # Tool points refined onto their query-frame disc near where their instrument carries them
    # (tapkit.tools.appearance.refine_points): the articulation without a chain.
    point_refine: bool = True  # off: tool points keep the carried positions
    point_radius_px: int = 5  # the disc compared
    point_min_std: float = 0.03  # a disc flatter than this (grey std, in [0, 1]) is not refined
    point_accept: float = 0.9  # the refined disc must correlate this well (ZNCC) ...
    point_max_px: float = 4.0  # ... within this of the carried position
    point_iterations: int = 10  # Lucas-Kanade iterations per point and frame
    query_radius_px: int = 2  # a query this close to an instance's mask is on that instrument
    tool_occlusion_px: int = 2  # a tool point off its instance's mask grown by this is hidden (-1: off)
    tissue_occlusion_px: int = 1  # a tissue point on the tool mask shrunk by this is hidden
    fill_dilate_px: int = 3  # tissue flow: flow within this of a tool is replaced ...
    fill_sigma_px: float = 12.0  # ... by a Gaussian average of the tissue flow around it
    cycle_threshold: float = 3.0  # tissue flow chain: as flow_chain.cycle_threshold
    relative_threshold: float = 0.05  # as flow_chain.relative_threshold
    reacquire: bool = True  # as flow_chain.reacquire
    batch_pairs: int = 8  # frame pairs per flow-supervisor call
    # Tissue queries: mft (MFT over log-spaced flows, options in mft below; O(T x deltas) flows)
    # or flow_chain (adjacent flows; the four options above). mft: tissue AJ 80.8 -> 93.0 on
    # seeds 0-4, 77.7 -> 95.5 on fresh seeds 5-9, medium + hard (docs/results.md).
    tissue: str = "mft"  # the tissue tracker: mft or flow_chain
    mft: MFTConfig = field(default_factory=MFTConfig)  # MFT's options, used with tissue=mft

    def flow_chain_config(self) -> FlowChainConfig:
        """The flow-chain options the tissue queries run with."""
        return FlowChainConfig(
            cycle_threshold=self.cycle_threshold, relative_threshold=self.relative_threshold,
            reacquire=self.reacquire, batch_pairs=self.batch_pairs,
        )
