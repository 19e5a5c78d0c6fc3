"""The orthographic renderer of OmniMotion (docs/reference.md §2.4).

Points are pseudo-3-D (x_n, y_n, z): normalised pixel coordinates, x_n = 2 x / (W - 1) - 1
and y_n = 2 y / (H - 1) - 1 (so pixel centres 0 and W - 1 map to -1 and 1), and a pseudo-depth
z in [min_depth, max_depth]. A pixel's ray is the line of constant (x_n, y_n); projection
drops z.

Compositing follows the reference: alpha_k = 1 - exp(-sigma_k) (no interval length unless
``alpha_uses_interval``), T_k = prod_{j<k} (1 - alpha_j + 1e-10), w_k = alpha_k T_k, and no
renormalisation by sum(w) unless asked. Everything here is elementwise or a cumulative
product along the last axis: no host synchronisation. Callers keep weights in fp32 (the
cumulative product of 32 factors loses too much in bf16).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: The reference's guard inside the transmittance product.
TRANSMITTANCE_EPS = 1e-10


def normalize_coords(xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixels -> normalised coordinates.

    Args:
        xy: float [..., 2], (x, y) pixels.
        height: H.
        width: W.

    Returns:
        float [..., 2], ``2 xy / (size - 1) - 1``.
    """
    # Per-column Python scalars: a small tensor of scales would be a host-to-device copy.
    return torch.stack(
        [xy[..., 0] * (2.0 / (width - 1)) - 1.0, xy[..., 1] * (2.0 / (height - 1)) - 1.0], -1
    )


def denormalize_coords(xy_n: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Normalised coordinates -> pixels; the inverse of :func:`normalize_coords`."""
    return torch.stack(
        [(xy_n[..., 0] + 1.0) * ((width - 1) / 2.0), (xy_n[..., 1] + 1.0) * ((height - 1) / 2.0)],
        -1,
    )


def sample_bilinear(maps: torch.Tensor, xy: torch.Tensor,
                    padding_mode: str = "border") -> torch.Tensor:
    """Bilinear values of per-row maps at pixels: the engine's one bilinear sampler.

    Pixel centres are at integer (x, y) (``align_corners=True``, as the reference); outside
    the map ``padding_mode`` decides (``"border"``: the nearest edge value, ``"zeros"``).
    Runs in fp32 whatever autocast says.

    Args:
        maps: [B, H, W] or [B, H, W, C], any dtype (uint8 images, bool masks, float fields).
        xy: float [B, N, 2] (x, y) pixels of each row's map.
        padding_mode: ``grid_sample``'s.

    Returns:
        float32 [B, N] (or [B, N, C]).
    """
    height, width = maps.shape[1:3]
    channels = maps.ndim == 4
    image = maps.to(torch.float32)
    image = image.permute(0, 3, 1, 2) if channels else image[:, None]  # [B, C, H, W]
    grid = normalize_coords(xy.to(torch.float32), height, width)[:, None]  # [B, 1, N, 2]
    with torch.autocast(device_type=xy.device.type, enabled=False):
        out = F.grid_sample(image, grid, mode="bilinear", padding_mode=padding_mode,
                            align_corners=True)[:, :, 0]  # [B, C, N]
    return out.permute(0, 2, 1) if channels else out[:, 0]


def nominal_depths(
    num_samples: int,
    min_depth: float,
    max_depth: float,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """The deterministic sample depths, ``linspace(min_depth, max_depth, K)``: float [K]."""
    return torch.linspace(min_depth, max_depth, num_samples, device=device, dtype=dtype)


def sample_bins(depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The stratification bins of the nominal depths (:func:`nominal_depths`, float [K]):
    bounded by the midpoints between them, the first and last clamped to the range ends.

    Returns:
        lower, upper: float [K] each.
    """
    mids = 0.5 * (depths[1:] + depths[:-1])
    lower = torch.cat([depths[:1], mids])
    upper = torch.cat([mids, depths[-1:]])
    return lower, upper


def ray_depths(
    shape: tuple[int, ...],
    num_samples: int,
    min_depth: float,
    max_depth: float,
    stratified: bool,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Sample depths along rays.

    Deterministic: the nominal depths. Stratified (training): each depth uniform in its bin
    (:func:`sample_bins`), independently per ray, as the reference's ``det=False``. Both are
    sorted along the ray.

    Args:
        shape: the leading shape of the rays, e.g. (B, N).
        num_samples: K.
        min_depth: near end of the range.
        max_depth: far end.
        stratified: jitter within the bins.
        generator: the random generator of the jitter (on ``device``); None = global RNG.
        device: where to create the depths.
        dtype: their dtype.

    Returns:
        float [*shape, K].
    """
    depths = nominal_depths(num_samples, min_depth, max_depth, device, dtype)
    if not stratified:
        return depths.expand(*shape, num_samples)
    lower, upper = sample_bins(depths)
    u = torch.rand(*shape, num_samples, generator=generator, device=device, dtype=dtype)
    return lower + (upper - lower) * u


def interval_widths(depths: torch.Tensor) -> torch.Tensor:
    """The width of each nominal depth's stratification bin: float [K], summing to the range.

    This is delta in ``alpha = 1 - exp(-sigma delta)`` when ``alpha_uses_interval``: one
    width per sample that serves deterministic and stratified depths alike, and does not
    vanish at the last sample as the gap to the next sample would.
    """
    lower, upper = sample_bins(depths)
    return upper - lower


def lift(xy: torch.Tensor, depths: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The 3-D samples on the rays of pixels.

    Args:
        xy: float [..., 2], (x, y) pixels.
        depths: float [..., K], depths of each ray.
        height: H.
        width: W.

    Returns:
        float [..., K, 3], (x_n, y_n, z).
    """
    xy_n = normalize_coords(xy, height, width)[..., None, :].expand(*depths.shape, 2)
    return torch.cat([xy_n, depths[..., None].to(xy_n.dtype)], dim=-1)


def project(x: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthographic projection.

    Args:
        x: float [..., 3], (x_n, y_n, z).
        height: H.
        width: W.

    Returns:
        xy float [..., 2] pixels, and depth float [...].
    """
    return denormalize_coords(x[..., :2], height, width), x[..., 2]


def in_frame(xy: torch.Tensor, height: int, width: int, padding: float = 0.0) -> torch.Tensor:
    """bool [...]: (x, y) lies inside [-padding, W - 1 + padding] x [-padding, H - 1 + padding]
    (the reference's ``get_in_range_mask``; its ``max_padding`` is 0)."""
    x, y = xy[..., 0], xy[..., 1]
    return (x >= -padding) & (x <= width - 1 + padding) & (y >= -padding) & (y <= height - 1 + padding)


def density_to_alpha(sigma: torch.Tensor, deltas: torch.Tensor | None = None) -> torch.Tensor:
    """Opacity of each sample.

    Args:
        sigma: float [..., K], densities >= 0.
        deltas: optional float [K] or [..., K] interval lengths; None = the reference's
            ``1 - exp(-sigma)`` (opacity then depends on K).

    Returns:
        float [..., K] in [0, 1).
    """
    if deltas is not None:
        sigma = sigma * deltas
    return -torch.expm1(-sigma)


def transmittance(alpha: torch.Tensor) -> torch.Tensor:
    """T_k = prod_{j<k} (1 - alpha_j + 1e-10), T_0 = 1: float [..., K] -> [..., K]."""
    factors = 1.0 - alpha + TRANSMITTANCE_EPS
    # Exclusive product: shift the inclusive one right by one sample.
    inclusive = torch.cumprod(factors[..., :-1], dim=-1)
    return torch.cat([torch.ones_like(alpha[..., :1]), inclusive], dim=-1)


def compositing_weights(alpha: torch.Tensor) -> torch.Tensor:
    """w_k = alpha_k T_k: float [..., K] -> [..., K]."""
    return alpha * transmittance(alpha)


def composite(
    weights: torch.Tensor, values: torch.Tensor, renormalize: bool = False, eps: float = 1e-10
) -> torch.Tensor:
    """Weighted sum along the ray.

    Args:
        weights: float [..., K].
        values: float [..., K, C].
        renormalize: divide by sum(w) (+ eps); the reference does not, which pulls
            composited points towards the origin where the ray is not opaque.
        eps: guard of the division.

    Returns:
        float [..., C].
    """
    out = (weights[..., None] * values).sum(dim=-2)
    if renormalize:
        out = out / (weights.sum(dim=-1, keepdim=True) + eps)
    return out


def render_weights(
    sigma: torch.Tensor,
    alpha_uses_interval: bool,
    num_samples: int,
    min_depth: float,
    max_depth: float,
) -> torch.Tensor:
    """Density -> compositing weights, per a :class:`~tapkit.engine.config.RenderConfig`'s
    alpha option; always in fp32 (or fp64).

    Args:
        sigma: float [..., K].
        alpha_uses_interval: multiply sigma by :func:`interval_widths`.
        num_samples: K.
        min_depth: near end.
        max_depth: far end.

    Returns:
        float [..., K].
    """
    sigma = sigma if sigma.dtype in (torch.float32, torch.float64) else sigma.float()
    deltas = (
        interval_widths(nominal_depths(num_samples, min_depth, max_depth, sigma.device,
                                       sigma.dtype))
        if alpha_uses_interval
        else None
    )
    return compositing_weights(density_to_alpha(sigma, deltas))


def layer_samples(depths: torch.Tensor, layer: torch.Tensor, split: float) -> torch.Tensor:
    """bool [..., K]: the samples of each ray's own depth layer (tapkit's tool layers).

    A ray labelled 1 (a tool point) keeps its samples at depth <= ``split``, one labelled -1
    (tissue) those at depth >= ``split``, one labelled 0 all of them.

    Args:
        depths: float [..., K] (or broadcastable, e.g. [K]) sample depths.
        layer: int [...] per ray: 1 tool, -1 tissue, 0 unrestricted.
        split: the depth between the layers.
    """
    layer = layer[..., None]
    return torch.where(layer == 1, depths <= split,
                       torch.where(layer == -1, depths >= split, torch.ones_like(depths > 0)))


def restrict_to_layer(
    weights: torch.Tensor, keep: torch.Tensor, total: torch.Tensor | None = None
) -> torch.Tensor:
    """Compositing weights of a ray's own layer, rescaled to carry the whole ray's share.

    ``weights`` are best those of the layer rendered on its own (densities outside ``keep``
    set to 0 before compositing, so a surface of the other layer in front does not hide it).
    The kept weights get a tiny uniform 1e-6 first, so that a layer without any density still
    has a well-defined max-weight sample (its highest-weight one, else its first) and a finite
    composite; then they are rescaled to ``total``.

    Args:
        weights: float [..., K].
        keep: bool [..., K] (:func:`layer_samples`).
        total: float [..., 1], the total each ray should carry (default: ``weights``' own).

    Returns:
        float [..., K], zero outside ``keep``.
    """
    if total is None:
        total = weights.sum(dim=-1, keepdim=True)
    kept = torch.where(keep, weights + 1e-6, 0.0)
    return kept * (total / kept.sum(dim=-1, keepdim=True))


def gather_samples(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Some samples of each ray: values [B, N, K, C] at index long [B, N, M] along K.

    Returns:
        [B, N, M, C].
    """
    return values.gather(2, index[..., None].expand(*index.shape, values.shape[-1]))
