"""Config of the tool-motion estimate (light: no cv2, no torch; the plugin module imports it)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ToolMotionConfig:
    """Per-instrument 2-D motion from tool masks and flow (:mod:`tapkit.tools.motion`).

    Pixel values are for the working frames; the defaults suit 320 px wide clips and scale
    with ``min_area_fraction`` / the frame where noted.
    """

    min_area_fraction: float = 0.002  # mask components smaller than this share of the frame are noise
    erode_px: int = 2  # flow is sampled this far inside the mask (edge flow mixes tissue in)
    flow_stride: int = 2  # sample flow every this many pixels inside the mask
    ransac_px: float = 1.5  # RANSAC inlier threshold of the flow similarity fit, px
    flow_min_inliers: float = 0.5  # flow fit trusted as is only with this inlier share ...
    flow_chamfer_slack: float = 0.5  # ... and an outline cost within this many px of the best
    outline_points: int = 300  # outline points used by the silhouette alignment
    chamfer_truncate: float = 8.0  # px: outline distances above this are outliers
    coarse_truncate: float = 32.0  # px: the first alignment pass's truncation (fast motion)
    border_px: int = 3  # outline within this of the frame border is the frame's, not the tool's
    refine_iterations: int = 15  # Gauss-Newton iterations of the silhouette alignment
    keyframe_every: int = 0  # re-align directly against the key frame every this many frames (0: off)
    # Drift correction by the instrument's own texture (tapkit.tools.appearance; needs frames).
    photometric: bool = True  # refine each frame's chained transform against a key frame's texture
    photo_texture_min: float = 1e-3  # template pixels: structure-tensor min eigenvalue at least this
    photo_points: int = 1500  # at most this many template pixels, spread evenly
    photo_accept: float = 0.85  # a refinement is kept when the aligned texture correlates this well
    photo_rekey: float = 0.92  # below this the shaft is searched, and an accepted frame becomes the key
    photo_max_px: float = 24.0  # nor when it moves the template points by more than this on average
    photo_search_px: float = 18.0  # alignments start from shifts along the shaft up to this ...
    photo_search_step: float = 6.0  # ... this far apart (one alignment reaches a few px)
    photo_shift_margin: float = 0.02  # a shifted start must correlate this much better to win
    photo_min_points: int = 100  # a key frame needs this many textured pixels (not a sliver)
    photo_iterations: int = 10  # Gauss-Newton iterations per level
    match_overlap: float = 0.2  # share of an instance's predicted mask a component must cover
    max_jump_fraction: float = 0.35  # farthest centroid jump (share of max(W, H)) for an identity
    resplit_shared: bool = True  # a component instruments share is split again by each one's own step
    claim_backwards: bool = True  # an instance takes the smaller mask pieces it grows from (entering slivers)
    claim_min_area_px: int = 10  # ... of at least this many pixels
    claim_overlap: float = 0.3  # ... whose share covered by the instance's mask moved back is at least this
    # Articulating parts (tapkit.tools.parts): a point also follows its part's residual flow.
    # Only carrying points reads these (tool_chain); the loss term's targets do not.
    parts: bool = False  # off: a point moves with its instance's similarity alone
    part_radius_px: int = 6  # a point's part: the instance's (eroded) pixels this close to it
    part_min_samples: int = 15  # cycle-consistent flow samples a part needs to be trusted
    part_max_spread_px: float = 1.0  # residual flow of one rigid part agrees within this, px
    part_max_step_px: float = 3.0  # larger residuals are flow errors: joints turn slowly per frame
    part_needs_flow_step: bool = True  # only where the instance's own step came from the flow
