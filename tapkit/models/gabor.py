"""GaborNet: the multiplicative filter network (Fathony et al. 2021) of OmniMotion.

OmniMotion uses it twice (docs/reference.md §2.1 and §2.3): as the per-frame latent-code
network of time, and as the canonical colour/density field. The layout and the
initialisation here are the reference's ``networks/mfn.py`` (``GaborLayer``, ``MFNBase``,
``GaborNet``); parameter counts match it exactly.

Mixed precision: the Gabor filters are evaluated in the parameters' precision (fp32) even
under autocast. Their pre-activations ``W x + b`` reach hundreds of radians at init
(``weight_scale = 256 / sqrt(n_layers + 1)``), and bf16's 8-bit mantissa would turn
``sin(W x + b)`` into noise. The filters are cheap (inner dimension = input size, 1 or 3);
the hidden ``Linear`` layers, which carry all the GEMM work, run in the autocast dtype.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class _FewFeatureLinear(torch.autograd.Function):
    """``F.linear(x, weight, bias)`` for an input with a handful of features (the filters'
    1-D times and 3-D points), with a backward that orders the weight gradient's GEMM well.

    Autograd's own ``Linear`` backward forms the weight gradient as ``grad^T @ x``, an
    [C, M] x [M, D] product whose output is only D = 3 wide: on the CPU that runs at about
    1 GFLOP/s (303 ms for the colour field's 1,024 x 65,536 x 3 at the paper's sizes, 2
    cores). ``(x^T @ grad)^T`` is the same sum as a [D, M] x [M, C] product: 42 ms. Values
    agree to float rounding (the sums run in another order). Used once per filter bank, i.e.
    four times per colour-field call; double backward is not supported (nothing needs it).

    Shapes: x [M, D], weight [C, D], bias [C] -> [M, C].
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return F.linear(x, weight, bias)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        grad_x = grad @ weight if ctx.needs_input_grad[0] else None
        grad_weight = (x.t() @ grad).t() if ctx.needs_input_grad[1] else None
        grad_bias = grad.sum(0) if ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


class GaborFilter(nn.Module):
    """One Gabor filter bank: ``sin(W x + b) * exp(-gamma / 2 * ||x - mu||^2)``.

    Args:
        in_features: input size D.
        out_features: number of filters C.
        weight_scale: multiplies PyTorch's default ``Linear`` init of W (with sqrt(gamma)).
        alpha: shape of the Gamma prior of gamma.
        beta: rate of the Gamma prior of gamma.
    """

    def __init__(
        self, in_features: int, out_features: int, weight_scale: float, alpha: float, beta: float
    ) -> None:
        super().__init__()
        self.linear = nn.Linear(in_features, out_features)
        self.mu = nn.Parameter(2 * torch.rand(out_features, in_features) - 1)
        self.gamma = nn.Parameter(
            torch.distributions.Gamma(alpha, beta).sample((out_features,))
        )
        with torch.no_grad():
            self.linear.weight.mul_(weight_scale * self.gamma.sqrt()[:, None])
            self.linear.bias.uniform_(-math.pi, math.pi)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Filter responses.

        Args:
            x: float [M, D], in the parameters' dtype (autocast must be off).

        Returns:
            float [M, C].
        """
        w, mu = self.linear.weight, self.mu
        # One GEMM gives both W x + b and the cross term of ||x - mu||^2 = |x|^2 + |mu|^2
        # - 2 x.mu: the inner dimension is tiny, so the two products share one pass over x.
        both = _FewFeatureLinear.apply(
            x, torch.cat([w, -2.0 * mu]), torch.cat([self.linear.bias, mu.square().sum(-1)])
        )
        phase, cross = both.split(w.shape[0], dim=-1)
        sq_dist = cross + x.square().sum(-1, keepdim=True)
        return torch.sin(phase) * torch.exp(sq_dist * (-0.5 * self.gamma))


class GaborNet(nn.Module):
    """Multiplicative filter network: ``h_0 = g_0(x)``, ``h_k = g_k(x) * L_k(h_{k-1})``,
    output ``L_out(h_n)``.

    Args:
        in_size: input size D.
        hidden_size: filters per bank and width of the hidden linear layers.
        out_size: output size.
        n_layers: hidden linear layers (there are ``n_layers + 1`` filter banks).
        input_scale: the filters' weight scale is ``input_scale / sqrt(n_layers + 1)``.
        weight_scale: hidden layers are initialised U(+-sqrt(weight_scale / hidden_size)).
        alpha: the filters' Gamma shape is ``alpha / (n_layers + 1)``.
        beta: the Gamma rate.

    Shapes: ``forward(x [..., D]) -> [..., out_size]``.
    """

    def __init__(
        self,
        in_size: int,
        hidden_size: int,
        out_size: int,
        n_layers: int = 3,
        input_scale: float = 256.0,
        weight_scale: float = 1.0,
        alpha: float = 6.0,
        beta: float = 1.0,
    ) -> None:
        super().__init__()
        self.in_size = in_size
        self.out_size = out_size
        self.linear = nn.ModuleList(nn.Linear(hidden_size, hidden_size) for _ in range(n_layers))
        self.output_linear = nn.Linear(hidden_size, out_size)
        bound = math.sqrt(weight_scale / hidden_size)
        with torch.no_grad():
            for layer in self.linear:
                layer.weight.uniform_(-bound, bound)
        filter_scale = input_scale / math.sqrt(n_layers + 1)
        self.filters = nn.ModuleList(
            GaborFilter(in_size, hidden_size, filter_scale, alpha / (n_layers + 1), beta)
            for _ in range(n_layers + 1)
        )

    def _filter(self, k: int, x: torch.Tensor) -> torch.Tensor:
        # Full precision whatever the autocast state (module docstring).
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self.filters[k](x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Evaluate the network.

        Args:
            x: float [..., D].

        Returns:
            [..., out_size], in the autocast dtype under autocast, else the parameters' dtype.
        """
        lead = x.shape[:-1]
        x = x.reshape(-1, self.in_size).to(self.output_linear.weight.dtype)
        h = self._filter(0, x)
        for k, layer in enumerate(self.linear, start=1):
            z = layer(h)
            h = self._filter(k, x).to(z.dtype) * z
        return self.output_linear(h).reshape(*lead, self.out_size)
