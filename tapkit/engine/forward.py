"""The forward pass of one training step (docs/reference.md §2.4, "Training correspondence").

One pass for the whole batch: B x N rays of K samples in frame i are mapped to the canonical
volume once, queried for colour and density once, and mapped to frame j once. Each network
call sees [B, N * K, 3]: all the per-sample work is a handful of large 2-D GEMMs, and the
per-frame work is done once per pair. Nothing here synchronises with the host.
"""

from __future__ import annotations

import torch

from tapkit.components.deformation import DeformationModel
from tapkit.engine import render as R
from tapkit.engine.batch import PairBatch, PairOutputs
from tapkit.engine.config import RenderConfig


def forward_pairs(
    model: DeformationModel,
    batch: PairBatch,
    render: RenderConfig,
    stratified: bool,
    generator: torch.Generator | None = None,
    layer: torch.Tensor | None = None,
    layer_split: float | None = None,
) -> PairOutputs:
    """Map every point of the batch from frame i to frame j and render frame i's colour.

    Steps (as the reference's ``compute_all_losses``):

    1. K depths per ray (stratified within their bins when training), lifted to samples
       x_i,k of frame i.
    2. c_k = T_i(x_i,k); colour and density at c_k; compositing weights w_k along frame i's
       ray.
    3. x_j,k = T_j^-1(c_k). Samples whose mapped depth leaves [min_depth, max_depth] get
       weight 0 for the correspondence (not renormalised, as the reference).
    4. x_j = sum_k w_k x_j,k and x_i = sum_k w_k x_i,k (divided by sum(w) if
       ``render.renormalize``); xy_j = project(x_j); in_range = xy_j inside the frame.
    5. rgb = sum_k w_k c(c_k) with the unmasked weights (the reference renders colour before
       the depth-range masking).

    Compositing runs in fp32 under autocast: the bijection returns fp32 coordinates and the
    field fp32 densities, whatever the GEMMs ran in.

    Args:
        model: the deformation model.
        batch: the pairs (``height``/``width`` give the normalisation).
        render: sample count, depth range, alpha and compositing options.
        stratified: jitter the depths (training); False gives the nominal depths.
        generator: random generator of the jitter, on the batch's device (None: global RNG).
        layer: optional int [B, N], each point's depth layer for the correspondence (1 tool,
            -1 tissue, 0 the whole ray): the ray's weights on that layer, rescaled to the
            ray's total (:func:`~tapkit.engine.render.restrict_to_layer`), so a tissue
            point's flow trains the tissue layer's motion, not the tool's that its ray may
            cross. The colour is still rendered from the whole ray.
        layer_split: the depth between the layers (needed with ``layer``).

    Returns:
        :class:`PairOutputs`; ``weights`` are the depth-range-masked weights used for the
        correspondence (and by the distortion loss, as the reference).
    """
    xy_i = batch.xy_i
    num_pairs, num_points = xy_i.shape[:2]
    k = render.samples_per_ray
    height, width = batch.height, batch.width
    dtype = xy_i.dtype if xy_i.dtype in (torch.float32, torch.float64) else torch.float32

    depths = R.ray_depths(
        (num_pairs, num_points),
        k,
        render.min_depth,
        render.max_depth,
        stratified,
        generator=generator,
        device=xy_i.device,
        dtype=dtype,
    )
    samples_i = R.lift(xy_i.to(dtype), depths, height, width)  # [B, N, K, 3]
    flat_i = samples_i.reshape(num_pairs, num_points * k, 3)

    canonical = model.to_canonical(flat_i, batch.frames_i)
    colour, sigma = model.canonical_field(canonical)

    canonical = canonical.reshape(num_pairs, num_points, k, 3)
    colour = colour.reshape(num_pairs, num_points, k, 3)
    sigma = sigma.reshape(num_pairs, num_points, k)

    weights = R.render_weights(
        sigma, render.alpha_uses_interval, k, render.min_depth, render.max_depth
    )
    rgb = R.composite(weights, colour.to(weights.dtype))

    if layer is not None and layer_split is None:
        raise ValueError("forward_pairs: layer needs layer_split")
    top = render.correspondence_samples
    if top is not None and 0 < int(top) < k:
        return _top_sample_correspondence(
            model, batch, render, int(top), depths, samples_i, canonical, weights, rgb,
            None if layer is None else R.layer_samples(depths, layer, layer_split),
        )

    samples_j = model.from_canonical(
        canonical.reshape(num_pairs, num_points * k, 3), batch.frames_j
    ).reshape(num_pairs, num_points, k, 3)
    depth_j = samples_j[..., 2]
    in_depth = (depth_j >= render.min_depth) & (depth_j <= render.max_depth)
    weights = weights * in_depth.to(weights.dtype)
    corr = weights
    if layer is not None:
        # The ray's weights on the point's own layer, rescaled to the ray's total. (Not the
        # layer rendered on its own, as inference does: measured this way, docs/methods.md.)
        corr = R.restrict_to_layer(weights, R.layer_samples(depths, layer, layer_split))
    return _outputs(batch, render, corr, samples_i, samples_j, depths, weights, canonical, rgb)


def _outputs(
    batch: PairBatch,
    render: RenderConfig,
    corr: torch.Tensor,
    samples_i: torch.Tensor,
    samples_j: torch.Tensor,
    depths: torch.Tensor,
    weights: torch.Tensor,
    canonical: torch.Tensor,
    rgb: torch.Tensor,
    corr_index: torch.Tensor | None = None,
) -> PairOutputs:
    """Step 4 of :func:`forward_pairs`: composite the mapped samples with the
    correspondence weights ``corr`` [B, N, M] (M = K, or the chosen samples), project."""
    x_j = R.composite(corr, samples_j, renormalize=render.renormalize)
    x_i = R.composite(corr, samples_i, renormalize=render.renormalize)
    xy_j, _ = R.project(x_j, batch.height, batch.width)
    return PairOutputs(
        xy_j=xy_j,
        x_i=x_i,
        x_j=x_j,
        in_range=R.in_frame(xy_j, batch.height, batch.width),
        depths=depths,
        weights=weights,
        samples_j=samples_j,
        canonical=canonical,
        rgb=rgb,
        corr_index=corr_index,
    )


def _top_sample_correspondence(
    model: DeformationModel,
    batch: PairBatch,
    render: RenderConfig,
    top: int,
    depths: torch.Tensor,
    samples_i: torch.Tensor,
    canonical: torch.Tensor,
    weights: torch.Tensor,
    rgb: torch.Tensor,
    keep: torch.Tensor | None,
) -> PairOutputs:
    """Steps 3-4 of :func:`forward_pairs` on each ray's ``top`` highest-weight samples.

    Once the density has peaked, nearly all of a ray's weight sits on a few samples; the
    others move the composited point by a fraction of their tiny weight. So only the M
    samples with the largest correspondence weight (the point's own layer's, with
    ``keep``) are mapped to frame j, and they are rescaled to carry the ray's whole
    correspondence weight, as :func:`~tapkit.engine.render.restrict_to_layer` does for a
    layer: ``x_j = sum_top w_k x_j,k * sum_all w / sum_top w``. The sample choice is
    detached; the weights keep their gradient, the rescaling included, so every sample's
    density still learns from the flow. Where M samples do not hold the weight (early in
    training, a diffuse ray) this is an approximation: ``render.correspondence_samples``
    null keeps the exact sum.

    Shapes as in :func:`forward_pairs`: depths / weights [B, N, K], samples_i and canonical
    [B, N, K, 3], keep bool [B, N, K] or None. The returned ``samples_j`` is [B, N, M, 3]
    (the mapped samples only), ``corr_index`` [B, N, M] says which they are.
    """
    num_pairs, num_points, _ = weights.shape
    corr = weights if keep is None else R.restrict_to_layer(weights, keep)
    index = corr.detach().topk(top, dim=-1).indices.sort(dim=-1).values  # depth order
    samples_j = model.from_canonical(
        R.gather_samples(canonical, index).reshape(num_pairs, num_points * top, 3),
        batch.frames_j,
    ).reshape(num_pairs, num_points, top, 3)
    depth_j = samples_j[..., 2]
    in_depth = ((depth_j >= render.min_depth) & (depth_j <= render.max_depth)).to(corr.dtype)
    chosen = corr.gather(2, index)
    scale = corr.sum(dim=-1, keepdim=True) / chosen.sum(dim=-1, keepdim=True).clamp_min(1e-10)
    corr_top = chosen * in_depth * scale
    # The distortion loss sees every sample's weight; the ones mapped out of the depth range
    # get 0 there, as in the full pass (the others are not known to leave it).
    masked = weights.scatter(2, index, weights.gather(2, index) * in_depth)
    return _outputs(batch, render, corr_top, R.gather_samples(samples_i, index), samples_j,
                    depths, masked, canonical, rgb, corr_index=index)
