"""RealNVPDeformation: the deformation contract, exact inversion, faithfulness to the
reference's NVPSimplified (parameter counts, coupling and affine formulas), frame handling
and mixed precision."""

from __future__ import annotations

import math

import pytest
import torch

from tapkit.models.config import RealNVPConfig
from tapkit.models.realnvp import RealNVPDeformation, contract
from tapkit.testing import DeformationContract

torch.set_num_threads(2)

TINY = dict(
    coupling_hidden=32, pe_proj_dim=32, code_dim=16, code_hidden=32, field_hidden=32,
    affine_hidden=32,
)


def tiny(num_frames: int = 5, seed: int = 0, **overrides) -> RealNVPDeformation:
    torch.manual_seed(seed)
    return RealNVPDeformation(RealNVPConfig(**{**TINY, **overrides}), num_frames=num_frames)


def _points(batch: int = 3, points: int = 40, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(batch, points, 3, generator=g) * 2 - 1
    x[..., 2] += 1.0
    return x


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


class TestRealNVPContract(DeformationContract):
    def make_component(self):
        return tiny(self.num_frames)


class TestRealNVPContractNoAffine(DeformationContract):
    def make_component(self):
        return tiny(self.num_frames, affine=False)


class TestRealNVPContractReferenceAffine(DeformationContract):
    def make_component(self):
        return tiny(self.num_frames, affine_layers=8)


class TestParameterCounts:
    def test_reference_sizes_with_the_eight_layer_affine(self):
        model = RealNVPDeformation(RealNVPConfig(affine_layers=8), num_frames=10)
        info = model.describe()
        assert info["bijection_parameters"] == 2_010_129
        assert info["field_parameters"] == 806_404
        assert info["code_parameters"] == 167_552
        assert _count(model.bijection.affine) == 398_853
        assert info["parameters"] == 2_010_129 + 806_404 + 167_552

    def test_default_is_the_intended_two_layer_affine(self):
        model = RealNVPDeformation(RealNVPConfig(), num_frames=10)
        # 10 -> 256 -> 5 instead of 10 -> 256 (x7) -> 5.
        assert _count(model.bijection.affine) == 10 * 256 + 256 + 256 * 5 + 5
        assert model.describe()["bijection_parameters"] == 2_010_129 - 398_853 + 4_101

    def test_one_coupling_at_reference_sizes(self):
        model = RealNVPDeformation(RealNVPConfig(), num_frames=10)
        c = model.bijection.couplings[0]
        assert _count(c.pe_proj) == 18 * 256 + 256
        assert _count(c.code_projector) == 2 * (128 * 128 + 128)
        assert c.st_in.weight.shape == (256, 384)
        assert _count(c) == 268_546

    def test_order_of_transformed_coordinates(self):
        model = RealNVPDeformation(RealNVPConfig(), num_frames=3)
        assert [c.transformed for c in model.bijection.couplings] == [1, 0, 2, 1, 0, 2]
        with pytest.raises(ValueError, match="coupling_order"):
            RealNVPDeformation(RealNVPConfig(coupling_order="xyz"), num_frames=3)


class TestBijection:
    def test_round_trip_float32(self):
        model = tiny(num_frames=7)
        x = _points(4, 200)
        frames = torch.tensor([0, 3, 6, 3])
        with torch.no_grad():
            canonical = model.to_canonical(x, frames)
            back = model.from_canonical(canonical, frames)
        assert canonical.dtype == torch.float32
        assert (canonical - x).abs().max() > 1e-2  # not trivially the identity
        assert (back - x).abs().max() < 1e-5

    def test_round_trip_with_large_scales(self):
        # Push s towards the clamp so that exp(+-s) amplifies any inexactness.
        model = tiny(num_frames=4)
        with torch.no_grad():
            for c in model.bijection.couplings:
                c.st_out.weight.mul_(6.0)
                c.st_out.bias[0] = 1.5
        x = _points(2, 100)
        frames = torch.tensor([1, 2])
        with torch.no_grad():
            back = model.from_canonical(model.to_canonical(x, frames), frames)
        assert (back - x).abs().max() < 1e-5

    def test_frames_matter(self):
        model = tiny(num_frames=5)
        x = _points(1, 30).expand(2, 30, 3)
        with torch.no_grad():
            out = model.to_canonical(x, torch.tensor([0, 4]))
        assert (out[0] - out[1]).abs().max() > 1e-4

    def test_rows_are_independent_and_gathered_frames_agree(self):
        # More rows than frames takes the gather path (one evaluation per frame).
        model = tiny(num_frames=3)
        x = _points(5, 20)
        frames = torch.tensor([2, 0, 1, 2, 0])
        with torch.no_grad():
            together = model.to_canonical(x, frames)
            single = torch.cat(
                [model.to_canonical(x[b : b + 1], frames[b : b + 1]) for b in range(5)]
            )
        torch.testing.assert_close(together, single, rtol=1e-6, atol=1e-6)

    def test_zeroed_last_layers_give_the_identity(self):
        model = tiny(num_frames=4)
        with torch.no_grad():
            for c in model.bijection.couplings:
                c.st_out.weight.zero_()
                c.st_out.bias.zero_()
            model.bijection.affine.layers[-1].weight.zero_()
            model.bijection.affine.layers[-1].bias.zero_()
        x = _points(2, 10)
        frames = torch.tensor([0, 3])
        with torch.no_grad():
            torch.testing.assert_close(model.to_canonical(x, frames), x, rtol=0, atol=1e-6)

    def test_gradients_reach_every_network(self):
        model = tiny(num_frames=4)
        x = _points(2, 20)
        frames = torch.tensor([0, 2])
        canonical = model.to_canonical(x, frames)
        rgb, sigma = model.canonical_field(canonical)
        (model.from_canonical(canonical, frames.flip(0)).sum() + rgb.sum() + sigma.sum()).backward()
        for group, params in model.parameter_groups().items():
            assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params), group

    def test_parameter_groups_cover_the_model(self):
        model = tiny()
        groups = model.parameter_groups()
        assert set(groups) == {"code", "deform", "field"}
        assert sum(len(v) for v in groups.values()) == len(list(model.parameters()))


class TestFaithfulness:
    """The split evaluation equals the reference's concatenated formulation."""

    def test_coupling_equals_reference_concatenation(self):
        model = tiny(num_frames=5).double()
        coupling = model.bijection.couplings[0]  # transforms y, keeps (x, z)
        x = _points(2, 9).double()
        frames = torch.tensor([1, 4])
        code = model.codes(frames)  # [2, code_dim]

        # The reference: PE of the kept coordinates in its layout, then cat([F, proj]).
        a, b = x[..., 0], x[..., 2]
        sigma = math.pi * 2.0 ** torch.arange(4, dtype=torch.float64)
        enc = torch.cat(
            [torch.sin(x[..., [0, 2], None] * sigma), torch.cos(x[..., [0, 2], None] * sigma)], -1
        ).reshape(2, 9, -1)
        pe = torch.cat([torch.stack([a, b], -1), enc], -1)
        proj = torch.nn.functional.leaky_relu(coupling.pe_proj(pe), 0.01)
        feat = coupling.code_projector(code)[:, None].expand(2, 9, -1)
        h = torch.cat([feat, proj], -1)
        h = torch.nn.functional.leaky_relu(coupling.st_in(h), 0.01)
        for layer in coupling.st_hidden:
            h = torch.nn.functional.leaky_relu(layer(h), 0.01)
        s, t = coupling.st_out(h).unbind(-1)
        s = s.clamp(-8, 8)
        expected_y = (x[..., 1] - t) * torch.exp(-s)

        bias = coupling.row_bias(code)
        out = coupling(list(x.unbind(-1)), bias)
        torch.testing.assert_close(out[1], expected_y, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(out[0], x[..., 0])
        torch.testing.assert_close(out[2], x[..., 2])

    def test_affine_equals_reference_homography(self):
        model = tiny(num_frames=5, affine_layers=3).double()
        affine = model.bijection.affine
        x = _points(2, 6).double()
        frames = torch.tensor([0, 3])
        t = ((frames.double() + 1) / 5)[:, None]
        z = x[..., 2]
        # The reference's input: [sin(pi z), cos(pi z), sin(2 pi z), cos(2 pi z), ..., t, z].
        freqs = math.pi * 2.0 ** torch.arange(4, dtype=torch.float64)
        pe = torch.stack([torch.sin(z[..., None] * freqs), torch.cos(z[..., None] * freqs)], -1)
        net_in = torch.cat([pe.flatten(-2), t[:, None].expand(2, 6, 1), z[..., None]], -1)
        h = net_in
        for i, layer in enumerate(affine.layers):
            h = layer(h if i == 0 else torch.relu(h))
        theta = h
        a = torch.cos(theta[..., 0]) * torch.exp(theta[..., 1])
        b = -torch.sin(theta[..., 0]) * torch.exp(theta[..., 1])
        c = torch.sin(theta[..., 0]) * torch.exp(theta[..., 3])
        d = torch.cos(theta[..., 0]) * torch.exp(theta[..., 3])
        ex = a * x[..., 0] + b * x[..., 1] + theta[..., 2]
        ey = c * x[..., 0] + d * x[..., 1] + theta[..., 4]

        got = affine.theta(z, affine.row_bias(t))
        torch.testing.assert_close(got, theta, rtol=1e-10, atol=1e-10)
        gx, gy = affine.transform(x[..., 0], x[..., 1], got)
        torch.testing.assert_close(gx, ex)
        torch.testing.assert_close(gy, ey)
        bx, by = affine.transform(gx, gy, got, inverse=True)
        torch.testing.assert_close(bx, x[..., 0])
        torch.testing.assert_close(by, x[..., 1])

    def test_time_code_is_i_plus_one_over_f(self):
        model = tiny(num_frames=4).double()
        frames = torch.tensor([0, 3])
        expected = model.code_net(torch.tensor([[0.25], [1.0]], dtype=torch.float64))
        torch.testing.assert_close(model.codes(frames), expected)

    def test_canonical_field_heads(self):
        model = tiny().double()
        x = _points(1, 12).double() * 0.5  # inside the unit ball: contraction is the identity
        logits = model.field(x)
        rgb, sigma = model.canonical_field(x)
        torch.testing.assert_close(rgb, torch.sigmoid(logits[..., :3]))
        torch.testing.assert_close(sigma, torch.nn.functional.softplus(logits[..., 3] - 1))


class TestContraction:
    def test_values(self):
        x = torch.tensor([[0.3, 0.4, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
        out = contract(x)
        torch.testing.assert_close(out[0], x[0])
        torch.testing.assert_close(out[1], (2 - 1 / 5) * x[1] / 5)
        torch.testing.assert_close(out[2], x[2])

    def test_bounded_continuous_and_finite_gradient(self):
        x = (torch.randn(500, 3) * 5).requires_grad_(True)
        out = contract(x)
        assert (out.norm(dim=-1) < 2).all()
        out.sum().backward()
        assert torch.isfinite(x.grad).all()
        edge = torch.tensor([[1.0 - 1e-6, 0, 0], [1.0 + 1e-6, 0, 0]])
        assert (contract(edge)[0] - contract(edge)[1]).abs().max() < 1e-5
        zero = torch.zeros(1, 3, requires_grad=True)
        contract(zero).sum().backward()
        assert torch.isfinite(zero.grad).all()


class TestMixedPrecision:
    def test_bf16_autocast_is_close_and_stays_fp32(self):
        model = tiny(num_frames=5)
        x = _points(2, 64)
        frames = torch.tensor([0, 4])
        with torch.no_grad():
            ref = model.to_canonical(x, frames)
            ref_rgb, ref_sigma = model.canonical_field(ref)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                low = model.to_canonical(x, frames)
                back = model.from_canonical(low, frames)
                rgb, sigma = model.canonical_field(low)
        assert low.dtype == torch.float32 and rgb.dtype == torch.float32
        assert sigma.dtype == torch.float32
        assert (low - ref).abs().max() < 0.05
        assert (back - x).abs().max() < 1e-3  # s, t recomputed identically in the inverse
        assert (rgb - ref_rgb).abs().max() < 0.05
        assert (sigma - ref_sigma).abs().max() < 0.05

    def test_buffers_follow_dtype(self):
        model = tiny().double()
        assert all(b.dtype == torch.float64 for b in model.buffers())


class TestLeakyReLU:
    """The couplings' LeakyReLU with the faster CPU backward (threshold_backward + lerp)."""

    def test_gradcheck(self):
        from tapkit.models.realnvp import _LeakyReLU

        x = torch.randn(7, 13, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda t: _LeakyReLU.apply(t, 0.01), (x,))

    @pytest.mark.parametrize("dtype, rtol", [(torch.float32, 2e-6), (torch.bfloat16, 1e-2)])
    def test_same_output_and_gradient_as_aten(self, dtype, rtol):
        from tapkit.models.realnvp import leaky_relu

        g = torch.Generator().manual_seed(0)
        x = torch.randn(64, 256, generator=g).to(dtype)
        x[0, :8] = 0.0  # the kink: both give the negative slope there
        grad = torch.randn(64, 256, generator=g).to(dtype)
        ours_x, aten_x = x.clone().requires_grad_(), x.clone().requires_grad_()
        ours, aten = leaky_relu(ours_x), torch.nn.functional.leaky_relu(aten_x, 0.01)
        ours.backward(grad)
        aten.backward(grad)
        assert torch.equal(ours, aten)
        torch.testing.assert_close(ours_x.grad, aten_x.grad, rtol=rtol, atol=0)
        positive = x > 0
        assert torch.equal(ours_x.grad[positive], grad[positive])  # exact where x > 0

    def test_without_grad_it_is_plain_leaky_relu(self):
        from tapkit.models.realnvp import leaky_relu

        x = torch.randn(5, 4)
        with torch.no_grad():
            assert leaky_relu(x.requires_grad_()).grad_fn is None
        torch.testing.assert_close(leaky_relu(x.detach()),
                                   torch.nn.functional.leaky_relu(x.detach(), 0.01))
