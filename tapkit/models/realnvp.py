"""OmniMotion's deformation model: Real-NVP bijections local <-> canonical, one per frame,
and the canonical colour/density field (docs/reference.md §2.1-2.3).

Structure (parameter for parameter the reference's ``NVPSimplified`` + two ``GaborNet``):

- ``code_net``: GaborNet of the time t_i = (i + 1) / F -> latent code [code_dim].
- ``bijection``: an optional (t, z)-conditioned 2-D affine of (x, y), then affine couplings.
  Coupling k keeps two coordinates and maps the third, u' = (u - t_k) exp(-s_k); s_k and t_k
  come from an MLP of [projected code_k, LeakyReLU(Linear(PE(kept)))], where code_k is the
  coupling's own projection of the frame code.
- ``field``: GaborNet of the (contracted) canonical point -> sigmoid rgb, softplus(o - 1) density.

Efficiency (the maths is the reference's; only the evaluation order differs):

- Everything that depends on the frame alone is computed once per frame row, never per
  point: the time code, each coupling's code projection, and that projection's share of the
  first s,t layer, ``W_code @ code_k + b``, which becomes a per-row bias. The reference
  concatenates the broadcast code to every sample instead, which costs code_dim x hidden
  multiply-adds per sample per coupling (14% of the bijection at reference sizes). The same
  goes for the time input of the affine MLP. When a batch has more rows than the video has
  frames (inference), the per-frame terms are computed for every frame once and gathered.
- Per-sample work is a chain of 2-D GEMMs on [B * P, C] activations.

Mixed precision: under autocast the MLPs run in bf16/fp16, but the coordinates, the
predicted log-scales and shifts, the clamp and exp, the affine matrix and its inverse stay in
the coordinates' dtype (fp32), so the coupling updates, and hence the round trip, keep full
precision; only s and t themselves carry the autocast rounding. The frame terms (tiny) are
computed in full precision too.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from tapkit.components.deformation import DeformationModel
from tapkit.models.config import RealNVPConfig
from tapkit.models.gabor import GaborNet

_AXES = {"x": 0, "y": 1, "z": 2}
_LEAKY_SLOPE = 0.01  # nn.LeakyReLU's default, as the reference


class _LeakyReLU(torch.autograd.Function):
    """``F.leaky_relu(x, slope)`` (slope > 0) with a faster CPU backward.

    ATen's ``leaky_relu_backward`` takes 26 ms for a [65,536, 256] float32 gradient on the
    2-core CPU machine, 4x an elementwise multiply, and the couplings call it about 90 times
    per paper-sized step (2.1 s of a 13 s step). The same gradient as ``threshold_backward``
    (grad where y > 0, else 0) then ``lerp(grad, that, 1 - slope)`` takes 12 ms: where y > 0
    it returns grad exactly, elsewhere grad * (1 - (1 - slope)), equal to grad * slope up to
    the rounding of 1 - slope (relative 1e-6 in fp32). y > 0 exactly where x > 0 because
    slope > 0, so the output is saved instead of the input. Double backward is not supported (nothing needs it).

    Shapes: any -> the same.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, slope: float) -> torch.Tensor:
        y = F.leaky_relu(x, slope)
        ctx.slope = slope
        ctx.save_for_backward(y)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        (y,) = ctx.saved_tensors
        passed = torch.ops.aten.threshold_backward(grad, y, 0.0)
        return torch.lerp(grad, passed, 1.0 - ctx.slope), None


def leaky_relu(x: torch.Tensor, slope: float = _LEAKY_SLOPE) -> torch.Tensor:
    """``F.leaky_relu``; on the CPU with the faster backward of :class:`_LeakyReLU` (on a GPU
    ATen's fused backward is the faster one)."""
    if x.device.type == "cpu" and x.requires_grad and torch.is_grad_enabled():
        return _LeakyReLU.apply(x, slope)
    return F.leaky_relu(x, slope)


def _full_precision(x: torch.Tensor) -> torch.Tensor:
    """``x`` in at least fp32 (fp64 stays fp64: the contract's round trip runs in double)."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def contract(x: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360 contraction: identity inside the unit ball, ``(2 - 1/|x|) x/|x|`` outside.

    Args:
        x: float [..., 3].

    Returns:
        float [..., 3], inside the ball of radius 2.
    """
    norm = x.norm(dim=-1, keepdim=True)
    # clamp keeps the discarded branch finite (and its gradient zero) at |x| = 0.
    safe = norm.clamp_min(1.0)
    return torch.where(norm <= 1.0, x, (2.0 - 1.0 / safe) * (x / safe))


class FixedPositionalEncoding(nn.Module):
    """[a, b, sin(pi 2^f a), cos(pi 2^f a) (f < L), sin(pi 2^f b), cos(pi 2^f b) (f < L)],
    the reference's order, for the two kept coordinates.

    Args:
        frequencies: L.
    """

    def __init__(self, frequencies: int) -> None:
        super().__init__()
        self.frequencies = frequencies
        # A buffer, so .to(device) and .double() move it (the reference pinned it to CUDA).
        # Powers of two are exact in every dtype; pi is applied in the input's precision.
        powers = 2.0 ** torch.arange(frequencies, dtype=torch.float32)
        self.register_buffer("powers", powers, persistent=False)

    @property
    def out_features(self) -> int:
        return 2 + 4 * self.frequencies

    def forward(self, kept: torch.Tensor) -> torch.Tensor:
        """kept float [..., 2] -> float [..., 2 + 4 L]."""
        phase = (kept * math.pi)[..., None] * self.powers.to(kept.dtype)  # [..., 2, L]
        encoded = torch.cat([phase.sin(), phase.cos()], dim=-1).flatten(-2)  # [..., 4 L]
        return torch.cat([kept, encoded], dim=-1)


class Coupling(nn.Module):
    """One affine coupling: keeps two coordinates, scales and shifts the third.

    Args:
        transformed: index (0 = x, 1 = y, 2 = z) of the coordinate it maps.
        config: the model config (widths, frequencies, clamp).
    """

    def __init__(self, transformed: int, config: RealNVPConfig) -> None:
        super().__init__()
        self.transformed = transformed
        self.kept = tuple(i for i in range(3) if i != transformed)
        self.s_clamp = config.s_clamp
        self.code_dim = config.code_dim
        self.pe = FixedPositionalEncoding(config.pe_freqs)
        self.pe_proj = nn.Linear(self.pe.out_features, config.pe_proj_dim)
        self.code_projector = nn.Sequential(
            nn.Linear(config.code_dim, config.code_dim),
            nn.LeakyReLU(_LEAKY_SLOPE),
            nn.Linear(config.code_dim, config.code_dim),
        )
        hidden = config.coupling_hidden
        # First s,t layer over [code_k, projected PE], as the reference's single Linear(384,
        # 256): its code columns are applied per row (row_bias), its PE columns per sample.
        self.st_in = nn.Linear(config.code_dim + config.pe_proj_dim, hidden)
        self.st_hidden = nn.ModuleList(
            nn.Linear(hidden, hidden) for _ in range(config.coupling_layers - 1)
        )
        self.st_out = nn.Linear(hidden, 2)

    def row_bias(self, code: torch.Tensor) -> torch.Tensor:
        """The frame's share of the first s,t layer.

        Args:
            code: float [R, code_dim], frame codes.

        Returns:
            float [R, coupling_hidden]: ``W_code @ projector(code) + b``.
        """
        projected = self.code_projector(code)
        return F.linear(projected, self.st_in.weight[:, : self.code_dim], self.st_in.bias)

    def scale_shift(
        self, coords: list[torch.Tensor], row_bias: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """s (clamped) and t of every point.

        Args:
            coords: three float [B, P] coordinate columns.
            row_bias: float [B, coupling_hidden].

        Returns:
            s, t: float [B, P] each, in the coordinates' dtype.
        """
        kept = torch.stack([coords[i] for i in self.kept], dim=-1)  # [B, P, 2]
        # Out-of-place activations on purpose: F.linear of a 3-D input with a bias returns a
        # view, and an in-place op on it makes autograd clone and copy every gradient.
        h = leaky_relu(self.pe_proj(self.pe(kept)))
        h = F.linear(h, self.st_in.weight[:, self.code_dim :])
        h = leaky_relu(h + row_bias.to(h.dtype)[:, None, :])
        for layer in self.st_hidden:
            h = leaky_relu(layer(h))
        st = self.st_out(h).to(coords[0].dtype)
        s = st[..., 0].clamp(-self.s_clamp, self.s_clamp)
        return s, st[..., 1]

    def forward(self, coords: list[torch.Tensor], row_bias: torch.Tensor) -> list[torch.Tensor]:
        """Local -> canonical direction: u' = (u - t) exp(-s)."""
        s, t = self.scale_shift(coords, row_bias)
        out = list(coords)
        out[self.transformed] = (coords[self.transformed] - t) * torch.exp(-s)
        return out

    def inverse(self, coords: list[torch.Tensor], row_bias: torch.Tensor) -> list[torch.Tensor]:
        """Canonical -> local direction: u = u' exp(s) + t."""
        s, t = self.scale_shift(coords, row_bias)
        out = list(coords)
        out[self.transformed] = coords[self.transformed] * torch.exp(s) + t
        return out


class DepthTimeAffine(nn.Module):
    """(x, y) <- diag(e^th1, e^th3) R(th0) (x, y) + (th2, th4), with th = MLP(PE(z), t, z).

    The MLP has ``layers`` Linear layers with ReLU between them; its input is the positional
    encoding of z only, [sin(pi 2^f z), cos(pi 2^f z) for f < L], then t and z (the
    reference's ``pe_relu.MLP(use_pe=True, pe_dims=[1])``). z is unchanged, so the same
    (t, z) conditions both directions and the inverse is exact.

    Args:
        config: the model config (``affine_layers``, ``affine_hidden``, ``pe_freqs``).
    """

    def __init__(self, config: RealNVPConfig) -> None:
        super().__init__()
        if config.affine_layers < 1:
            raise ValueError(f"affine_layers must be >= 1, got {config.affine_layers}")
        powers = 2.0 ** torch.arange(config.pe_freqs, dtype=torch.float32)
        self.register_buffer("powers", powers, persistent=False)
        in_features = 2 * config.pe_freqs + 2
        self.time_column = in_features - 2  # index of t in [PE(z), t, z]
        widths = [in_features] + [config.affine_hidden] * (config.affine_layers - 1) + [5]
        self.layers = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:])
        )

    def row_bias(self, t: torch.Tensor) -> torch.Tensor:
        """The time's share of the first layer: float [R, 1] -> [R, width of layer 0]."""
        first = self.layers[0]
        return t * first.weight[:, self.time_column] + first.bias

    def theta(self, z: torch.Tensor, row_bias: torch.Tensor) -> torch.Tensor:
        """The five affine parameters of every point.

        Args:
            z: float [B, P], local depth.
            row_bias: float [B, C0] from :meth:`row_bias`.

        Returns:
            float [B, P, 5], in z's dtype.
        """
        phase = (z * math.pi)[..., None] * self.powers.to(z.dtype)  # [B, P, L]
        # Interleaved sin, cos per frequency, as the reference's positionalEncoding_vec.
        encoded = torch.stack([phase.sin(), phase.cos()], dim=-1).flatten(-2)
        features = torch.cat([encoded, z[..., None]], dim=-1)  # t enters through row_bias
        first = self.layers[0]
        weight = torch.cat(
            [first.weight[:, : self.time_column], first.weight[:, self.time_column + 1 :]], 1
        )
        h = F.linear(features, weight)
        h = h + row_bias.to(h.dtype)[:, None, :]
        for layer in self.layers[1:]:
            h = layer(F.relu(h))
        return h.to(z.dtype)

    @staticmethod
    def transform(x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, inverse: bool = False):
        """Apply the affine (or its analytic inverse) to the columns x, y [B, P]."""
        angle, log_s1, tx, log_s2, ty = theta.unbind(-1)
        cos, sin = angle.cos(), angle.sin()
        if not inverse:
            s1, s2 = log_s1.exp(), log_s2.exp()
            return s1 * (cos * x - sin * y) + tx, s2 * (sin * x + cos * y) + ty
        # M = diag(s1, s2) R, so M^-1 = R^T diag(1/s1, 1/s2).
        u, v = (x - tx) * torch.exp(-log_s1), (y - ty) * torch.exp(-log_s2)
        return cos * u + sin * v, -sin * u + cos * v


class Bijection(nn.Module):
    """The per-frame map local <-> canonical: optional affine, then the couplings.

    Args:
        config: the model config.
    """

    def __init__(self, config: RealNVPConfig) -> None:
        super().__init__()
        order = config.coupling_order
        if len(order) != config.num_couplings or any(c not in _AXES for c in order):
            raise ValueError(
                f"coupling_order must name one of x, y, z per coupling "
                f"({config.num_couplings}), got {order!r}"
            )
        self.couplings = nn.ModuleList(Coupling(_AXES[c], config) for c in order)
        self.affine = DepthTimeAffine(config) if config.affine else None

    def frame_terms(self, t: torch.Tensor, code: torch.Tensor) -> list[torch.Tensor]:
        """Per-row biases: one per coupling, then the affine's (if any).

        Args:
            t: float [R, 1], times.
            code: float [R, code_dim], codes.
        """
        terms = [c.row_bias(code) for c in self.couplings]
        if self.affine is not None:
            terms.append(self.affine.row_bias(t))
        return terms

    def forward(self, x: torch.Tensor, terms: list[torch.Tensor]) -> torch.Tensor:
        """Local -> canonical. x float [B, P, 3] -> [B, P, 3]."""
        coords = list(x.unbind(-1))
        if self.affine is not None:
            theta = self.affine.theta(coords[2], terms[-1])
            coords[0], coords[1] = self.affine.transform(coords[0], coords[1], theta)
        for coupling, bias in zip(self.couplings, terms):
            coords = coupling(coords, bias)
        return torch.stack(coords, dim=-1)

    def inverse(self, x: torch.Tensor, terms: list[torch.Tensor]) -> torch.Tensor:
        """Canonical -> local. x float [B, P, 3] -> [B, P, 3]."""
        coords = list(x.unbind(-1))
        for coupling, bias in zip(reversed(self.couplings), reversed(terms[: len(self.couplings)])):
            coords = coupling.inverse(coords, bias)
        if self.affine is not None:
            theta = self.affine.theta(coords[2], terms[-1])
            coords[0], coords[1] = self.affine.transform(coords[0], coords[1], theta, inverse=True)
        return torch.stack(coords, dim=-1)


class RealNVPDeformation(DeformationModel):
    """OmniMotion / SurgMotion deformation model (component ``deformation=realnvp``).

    Args:
        config: :class:`RealNVPConfig`.
        num_frames: F, the number of frames of the video (the time code of frame i is
            (i + 1) / F, as the reference).

    Attributes:
        code_net: GaborNet, time [.., 1] -> code [.., code_dim] (reference ``feature_mlp``).
        bijection: :class:`Bijection` (reference ``deform_mlp``).
        field: GaborNet, canonical point [.., 3] -> 4 logits (reference ``color_mlp``).
    """

    def __init__(self, config: RealNVPConfig, num_frames: int) -> None:
        config = config.sized()  # widths left unset (a config made in code): the paper's
        super().__init__(config, num_frames)
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        self.code_net = GaborNet(
            1,
            config.code_hidden,
            config.code_dim,
            n_layers=config.code_layers,
            input_scale=config.gabor_input_scale,
            alpha=config.code_alpha,
        )
        self.bijection = Bijection(config)
        self.field = GaborNet(
            3,
            config.field_hidden,
            4,
            n_layers=config.field_layers,
            input_scale=config.gabor_input_scale,
            alpha=config.field_alpha,
        )

    # -- per-frame terms -----------------------------------------------------------------

    def frame_terms(self, frames: torch.Tensor, dtype: torch.dtype) -> list[torch.Tensor]:
        """Every per-frame quantity the bijection needs, for each batch row.

        Computed once per row, or, when there are more rows than frames, once per frame and
        gathered (a decision on shapes only: no host synchronisation).

        Args:
            frames: long [B].
            dtype: the coordinates' dtype.

        Returns:
            float [B, C] tensors, one per coupling, then the affine's.
        """
        gather = frames.numel() > self.num_frames
        rows = torch.arange(self.num_frames, device=frames.device) if gather else frames
        t = ((rows.to(dtype) + 1.0) / self.num_frames)[:, None]
        with torch.autocast(device_type=t.device.type, enabled=False):
            code = self.code_net(t).to(dtype)
            terms = self.bijection.frame_terms(t, code)
        if gather:
            terms = [term.index_select(0, frames) for term in terms]
        return terms

    def codes(self, frames: torch.Tensor) -> torch.Tensor:
        """The latent code of each frame: long [B] -> float [B, code_dim]."""
        t = ((frames.to(self.code_net.output_linear.weight.dtype) + 1.0) / self.num_frames)
        return self.code_net(t[:, None])

    # -- the DeformationModel interface ---------------------------------------------------

    def to_canonical(self, x: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Map local points of frame ``frames[b]`` to the canonical volume.

        Args:
            x: float [B, P, 3], (x_n, y_n, z) in each frame's local space.
            frames: long [B].

        Returns:
            float [B, P, 3] (fp32 or fp64, also under autocast).
        """
        x = _full_precision(x)
        return self.bijection(x, self.frame_terms(frames, x.dtype))

    def from_canonical(self, x: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """The exact inverse of :meth:`to_canonical`: float [B, P, 3] -> [B, P, 3]."""
        x = _full_precision(x)
        return self.bijection.inverse(x, self.frame_terms(frames, x.dtype))

    def canonical_field(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Colour and density at canonical points.

        Args:
            x: float [..., 3], raw canonical points (contracted here if configured).

        Returns:
            rgb float [..., 3] in [0, 1] and density float [...] >= 0, in full precision.
        """
        if self.config.contraction:
            x = contract(_full_precision(x))
        out = _full_precision(self.field(x))
        return torch.sigmoid(out[..., :3]), F.softplus(out[..., 3] - 1.0)

    # -- bookkeeping -----------------------------------------------------------------------

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by the reference's optimiser groups: ``code`` (lr 1e-3), ``deform``
        (1e-4) and ``field`` (3e-4)."""
        return {
            "code": list(self.code_net.parameters()),
            "deform": list(self.bijection.parameters()),
            "field": list(self.field.parameters()),
        }

    def describe(self) -> dict[str, Any]:
        count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
        return {
            "name": self.config.name,
            "parameters": count(self),
            "code_parameters": count(self.code_net),
            "bijection_parameters": count(self.bijection),
            "field_parameters": count(self.field),
            "affine_layers": self.config.affine_layers if self.config.affine else 0,
            "num_frames": self.num_frames,
        }
