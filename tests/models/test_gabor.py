"""GaborNet: the reference's layout, initialisation and parameter counts, and its autocast
behaviour."""

from __future__ import annotations

import math

import torch

from tapkit.models.gabor import GaborNet

torch.set_num_threads(2)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _naive_forward(net: GaborNet, x: torch.Tensor) -> torch.Tensor:
    """The reference's MFNBase.forward with its GaborLayer, written out."""

    def gabor(layer, x):
        d = (x**2).sum(-1)[..., None] + (layer.mu**2).sum(-1)[None, :] - 2 * x @ layer.mu.T
        return torch.sin(layer.linear(x)) * torch.exp(-0.5 * d * layer.gamma[None, :])

    out = gabor(net.filters[0], x)
    for i in range(1, len(net.filters)):
        out = gabor(net.filters[i], x) * net.linear[i - 1](out)
    return net.output_linear(out)


class TestGaborNet:
    def test_reference_parameter_counts(self):
        # REFERENCE 2.1 and 2.3 (both verified against the released code).
        assert _count(GaborNet(1, 256, 128, n_layers=2, alpha=4.5)) == 167_552
        assert _count(GaborNet(3, 512, 4, n_layers=3, alpha=3.0)) == 806_404

    def test_structure(self):
        net = GaborNet(3, 16, 4, n_layers=3)
        assert len(net.filters) == 4 and len(net.linear) == 3

    def test_initialisation(self):
        torch.manual_seed(0)
        hidden, n_layers, in_size = 64, 2, 3
        net = GaborNet(in_size, hidden, 5, n_layers=n_layers, alpha=4.5)
        bound = math.sqrt(1.0 / hidden)
        for layer in net.linear:
            assert layer.weight.abs().max() <= bound
        scale = 256.0 / math.sqrt(n_layers + 1)
        for f in net.filters:
            assert (f.mu >= -1).all() and (f.mu <= 1).all()
            assert (f.gamma > 0).all()
            assert (f.linear.bias.abs() <= math.pi).all()
            # Default Linear init is U(+-1/sqrt(in)), then times scale * sqrt(gamma).
            limit = scale * f.gamma.detach().sqrt()[:, None] / math.sqrt(in_size)
            assert (f.linear.weight.detach().abs() <= limit + 1e-5).all()
        # gamma ~ Gamma(alpha / (n_layers + 1), 1): mean 1.5 here.
        torch.manual_seed(1)
        big = GaborNet(1, 4000, 1, n_layers=2, alpha=4.5)
        assert abs(big.filters[0].gamma.mean().item() - 1.5) < 0.1

    def test_matches_reference_formula(self):
        torch.manual_seed(0)
        net = GaborNet(3, 32, 4, n_layers=3, alpha=3.0).double()
        x = torch.rand(2, 7, 3, dtype=torch.float64) * 2 - 1
        expected = _naive_forward(net, x.reshape(-1, 3)).reshape(2, 7, 4)
        torch.testing.assert_close(net(x), expected, rtol=1e-9, atol=1e-9)

    def test_gradients(self):
        net = GaborNet(1, 16, 8, n_layers=2).double()
        x = torch.rand(5, 1, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(net, (x,))

    def test_filters_stay_fp32_under_autocast(self):
        # Filter phases reach hundreds of radians: in bf16 the output would be noise.
        torch.manual_seed(0)
        net = GaborNet(3, 64, 4, n_layers=3, alpha=3.0)
        x = torch.rand(256, 3) * 2 - 1
        full = net(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = net(x).float()
        assert torch.isfinite(low).all()
        err = (low - full).abs().max() / full.abs().max()
        assert err < 0.05


class TestFewFeatureLinear:
    """The filters' linear map with its reordered weight-gradient GEMM."""

    def test_gradcheck(self):
        from tapkit.models.gabor import _FewFeatureLinear

        g = torch.Generator().manual_seed(0)
        x = torch.rand(11, 3, dtype=torch.float64, generator=g, requires_grad=True)
        w = torch.rand(5, 3, dtype=torch.float64, generator=g, requires_grad=True)
        b = torch.rand(5, dtype=torch.float64, generator=g, requires_grad=True)
        assert torch.autograd.gradcheck(_FewFeatureLinear.apply, (x, w, b))

    def test_same_values_and_gradients_as_linear_in_float32(self):
        from tapkit.models.gabor import _FewFeatureLinear

        g = torch.Generator().manual_seed(1)
        x = torch.randn(4096, 3, generator=g)
        w = torch.randn(64, 3, generator=g)
        b = torch.randn(64, generator=g)
        grad = torch.randn(4096, 64, generator=g)
        results = []
        for fn in (torch.nn.functional.linear, _FewFeatureLinear.apply):
            leaves = [t.clone().requires_grad_() for t in (x, w, b)]
            out = fn(*leaves)
            out.backward(grad)
            results.append([out, *(t.grad for t in leaves)])
        for ours, theirs in zip(*results):
            torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-4)

    def test_the_network_uses_it_and_still_matches_the_reference_gradient(self):
        torch.manual_seed(0)
        net = GaborNet(3, 16, 4, n_layers=2).double()
        x = (torch.rand(9, 3, dtype=torch.float64) * 2 - 1).requires_grad_()
        ours = torch.autograd.grad(net(x).square().sum(), [x, *net.parameters()])
        theirs = torch.autograd.grad(_naive_forward(net, x).square().sum(),
                                     [x, *net.parameters()])
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
