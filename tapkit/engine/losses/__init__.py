"""The loss terms of test-time optimisation (docs/reference.md §3): their math, one module
per family, and the registered term objects (:mod:`.terms`) the engine sums.

Every function takes dense tensors and boolean selection masks instead of boolean-indexed
lists: the reference's ``x[mask]`` has a data-dependent shape, which on a GPU means a host
synchronisation per term per step. The selections here are ``torch.where``s, and the one
term that needs the compacted list (the "gradient" losses) orders it with a stable sort.

Reference semantics kept on purpose (switches where tapkit's default differs):

- The robust L1 drops the single largest residual and its ties (``quantile=1``,
  ``drop_max=True``); an empty selection gives 0, not the reference's NaN.
- The "gradient" losses difference consecutive entries of the flattened, masked point list,
  i.e. random point pairs, not a spatial gradient.
- The distortion loss uses the edges [z_0, ..., z_{K-1}, z_{K-1}] (a zero-width last bin).
- The scene-flow term reuses the main pass's canonical samples instead of recomputing T_i
  (the reference's recomputation is about 15% of a step).

Mask losses: :func:`mask_loss_reference` is the reference's one-sided bilinear MSE (no
gradient away from mask edges, docs/reference.md §7.4); :func:`mask_loss_distance` (tapkit's default)
samples a signed distance field made by :func:`tool_distance_field`, whose gradient is
useful everywhere and which also keeps tissue points off the tools.
"""

from tapkit.engine.losses.data import (
    flow_loss,
    flow_mask,
    match_mask,
    photometric,
    query_in_frame,
)
from tapkit.engine.losses.geometry import (
    depth_range_loss,
    distortion_loss,
    scene_flow_smoothness,
    sphere_loss,
)
from tapkit.engine.losses.robust import gradient_loss, masked_l1
from tapkit.engine.losses.tools import (
    REFERENCE_TOOL_THRESHOLD,
    exact_distance,
    layer_loss,
    mask_loss_distance,
    mask_loss_reference,
    tool_distance_field,
)
from tapkit.engine.schedule import weight_at

__all__ = [
    "REFERENCE_TOOL_THRESHOLD", "depth_range_loss", "distortion_loss", "exact_distance",
    "flow_loss", "flow_mask", "gradient_loss", "layer_loss", "mask_loss_distance",
    "mask_loss_reference", "masked_l1", "match_mask", "photometric", "query_in_frame",
    "scene_flow_smoothness", "sphere_loss", "tool_distance_field", "weight_at",
]
