"""Point tracking with a trained deformation model (docs/reference.md §2.4, "Inference
correspondence" and "Occlusion score").

For a query pixel p in frame i, its ray's K deterministic samples are mapped to canonical
(T_i) and weighted by frame i's densities (no depth-range masking). The correspondence in
frame j is T_j^-1 of the max-weight sample (``max_weight_inference``, the reference's
``use_max_loc``), or of every sample composited with those weights. Its occlusion score casts
frame j's ray through the prediction p_j, and sums the weights of the samples in front of
the predicted depth z_j by more than eps = 1.1 (max - min) / K; a score above 0.99 means
occluded in the reference.

Cheaper than the reference and exactly equal to it: the query ray is mapped to canonical once
per query, not once per target frame; with the max-weight rule only the chosen sample is
mapped to each target frame (the bijection is pointwise), not all K; and all target frames of
a query chunk go through the network together, one batch row per frame (so each frame's code
terms are computed once per chunk).
"""

from __future__ import annotations

import torch

from tapkit.components.deformation import DeformationModel
from tapkit.engine import render as R
from tapkit.engine.config import RenderConfig

#: The reference's occlusion threshold (``occlusion_th``).
OCCLUSION_THRESHOLD = 0.99


def occlusion_epsilon(render: RenderConfig) -> float:
    """The occlusion test's depth margin: ``render.occlusion_epsilon`` when set, else the
    reference's rule 1.1 (max_depth - min_depth) / K."""
    eps = getattr(render, "occlusion_epsilon", None)
    if eps is None:
        eps = 1.1 * (render.max_depth - render.min_depth) / render.samples_per_ray
    return float(eps)


def _weights(model: DeformationModel, canonical: torch.Tensor, render: RenderConfig,
             keep: torch.Tensor | None = None, sigma: torch.Tensor | None = None):
    """Compositing weights of the rays of ``canonical`` [..., K, 3]; with ``keep`` (bool
    [..., K]) the density outside it is 0, so the kept samples are rendered on their own.
    ``sigma`` [..., K]: the field's densities there, when already computed."""
    if sigma is None:
        _, sigma = model.canonical_field(canonical)
    if keep is not None:
        sigma = torch.where(keep, sigma, 0.0)
    return R.render_weights(
        sigma, render.alpha_uses_interval, render.samples_per_ray, render.min_depth,
        render.max_depth,
    )


def _device_of(model: DeformationModel) -> torch.device:
    for tensor in model.parameters():
        return tensor.device
    for tensor in model.buffers():
        return tensor.device
    return torch.device("cpu")


@torch.no_grad()
def track_points(
    model: DeformationModel,
    query_xy: torch.Tensor,
    query_t: torch.Tensor,
    num_frames: int,
    height: int,
    width: int,
    render: RenderConfig,
    occlusion_threshold: float = OCCLUSION_THRESHOLD,
    batch_size: int = 256,
    samples_per_chunk: int = 1 << 17,
    query_layer: torch.Tensor | None = None,
    layer_split: float | None = None,
    progress: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Track query points through every frame.

    Args:
        model: the trained deformation model (its device is used; it is not moved).
        query_xy: float [N, 2], (x, y) pixels in the query frames.
        query_t: long [N], each query's frame.
        num_frames: T, the frames to predict.
        height: H of the frames.
        width: W.
        render: samples per ray, depth range, alpha and inference options.
        occlusion_threshold: the score above which a point counts as occluded. The scores
            are returned raw, so this does not change the outputs; it is the value callers
            should threshold them with (the reference's 0.99), kept here so that every
            caller of the tracker shares one default and can check it (must be in (0, 1]).
        batch_size: query points per chunk.
        samples_per_chunk: bound on the samples one network call sees (memory); the target
            frames of a chunk are split to respect it.
        query_layer: optional int [N]: 1 lifts the query from the tool layer (its ray's
            samples at depth <= ``layer_split``), -1 from the tissue layer (depth >=
            ``layer_split``), 0 from the whole ray. With the tool layer prior
            (``loss.layers``) a tissue pixel's ray can still hold tool density in front (the
            canonical volume is shared by all frames); lifting it from there makes it move
            with the instrument. The layer is rendered on its own (densities of the other
            layer set to 0) and the point is its max-weight sample (or its samples
            composited). The occlusion score then counts only the point's own layer in front
            of it: tissue under an instrument is left to the masks
            (``tracker.mask_occlusion``), tool behind tool to the depth order.
        layer_split: the depth between the layers (needed with ``query_layer``).
        progress: report the query chunks done, with an ETA (:class:`tapkit.progress.Progress`).

    Returns:
        xy float32 [N, T, 2] (the query frame maps exactly to the query itself), and
        occlusion_score float32 [N, T] (higher = more likely hidden).
    """
    if not 0.0 < occlusion_threshold <= 1.0:
        raise ValueError(f"occlusion_threshold must be in (0, 1], got {occlusion_threshold}")
    device = _device_of(model)
    query_xy = torch.as_tensor(query_xy, dtype=torch.float32, device=device).reshape(-1, 2)
    query_t = torch.as_tensor(query_t, dtype=torch.long, device=device).reshape(-1)
    n_total, k = query_xy.shape[0], render.samples_per_ray
    eps = occlusion_epsilon(render)
    depths = R.nominal_depths(k, render.min_depth, render.max_depth, device)
    xy_out = torch.empty(n_total, num_frames, 2, device=device)
    score_out = torch.empty(n_total, num_frames, device=device)
    max_loc = render.max_weight_inference
    if query_layer is not None:
        if layer_split is None:
            raise ValueError("query_layer needs layer_split (the depth between the layers)")
        query_layer = torch.as_tensor(query_layer, device=device).reshape(-1).long()
        if query_layer.shape[0] != n_total:
            raise ValueError(f"query_layer has {query_layer.shape[0]} entries for {n_total} queries")

    from tapkit.progress import Progress

    bar = Progress(n_total, "track", "point", progress)
    for start in range(0, n_total, batch_size):
        xy_q = query_xy[start : start + batch_size]
        t_q = query_t[start : start + batch_size]
        n = xy_q.shape[0]
        samples_q = R.lift(xy_q, depths.expand(n, k), height, width)  # [n, K, 3]
        canonical = model.to_canonical(samples_q, t_q)
        layer = None if query_layer is None else query_layer[start : start + batch_size]
        if layer is None:
            weights_q = _weights(model, canonical, render)  # [n, K]
        else:
            # The query's own layer rendered on its own, carrying the whole ray's weight.
            keep_q = R.layer_samples(depths, layer, layer_split)  # [n, K]
            _, sigma_q = model.canonical_field(canonical)
            total = _weights(model, canonical, render, sigma=sigma_q).sum(dim=-1, keepdim=True)
            alone = _weights(model, canonical, render, keep_q, sigma=sigma_q)
            weights_q = R.restrict_to_layer(alone, keep_q, total)
        if max_loc:
            best = weights_q.argmax(dim=-1)
            source = canonical.gather(1, best[:, None, None].expand(n, 1, 3))[:, 0]  # [n, 3]
            per_frame_points = n
        else:
            source = canonical.reshape(n * k, 3)
            per_frame_points = n * k
        # Each target frame costs one mapping of `source` plus K samples per point of the
        # occlusion ray (to canonical and through the field).
        frames_per_chunk = max(1, samples_per_chunk // (per_frame_points + n * k))

        for j0 in range(0, num_frames, frames_per_chunk):
            frames = torch.arange(j0, min(num_frames, j0 + frames_per_chunk), device=device)
            f = frames.shape[0]
            mapped = model.from_canonical(source.expand(f, *source.shape), frames)
            if max_loc:
                x_j = mapped  # [f, n, 3]
            else:
                x_j = R.composite(
                    weights_q, mapped.reshape(f, n, k, 3), renormalize=render.renormalize
                )
            xy_j, z_j = R.project(x_j, height, width)  # [f, n, 2], [f, n]

            ray_j = R.lift(xy_j, depths.expand(f, n, k), height, width).reshape(f, n * k, 3)
            # Composite along each point's own K samples: the [f, n*K] row holds n rays.
            canonical_j = model.to_canonical(ray_j, frames).reshape(f, n, k, 3)
            # With layers, only the point's own layer can hide it (a tissue point under a tool
            # is for the masks to hide: tracker.mask_occlusion).
            keep_j = None if layer is None else R.layer_samples(depths, layer, layer_split)
            weights_j = _weights(model, canonical_j, render,
                                 None if keep_j is None else keep_j.expand(f, n, k))  # [f, n, K]
            in_front = depths < (z_j[..., None] - eps)
            score = (weights_j * in_front).sum(dim=-1)  # [f, n]

            xy_out[start : start + n, j0 : j0 + f] = xy_j.transpose(0, 1)
            score_out[start : start + n, j0 : j0 + f] = score.transpose(0, 1)
        bar.update(n)

    bar.close()
    # The query frame: the bijection's round trip is exact only to ~1e-6; state it exactly.
    rows = torch.arange(n_total, device=device)
    inside = query_t < num_frames
    xy_out[rows[inside], query_t[inside]] = query_xy[inside]
    return xy_out.float(), score_out.float()
