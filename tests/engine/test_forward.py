"""forward_pairs: shapes, the compositing rules of the reference, determinism, gradients and
bf16 autocast."""

from __future__ import annotations

import pytest
import torch

from tapkit.components.deformation import DeformationModel
from tapkit.engine import render as R
from tapkit.engine.batch import PairBatch
from tapkit.engine.config import RenderConfig
from tapkit.engine.forward import forward_pairs
from tapkit.models.config import RealNVPConfig
from tapkit.models.realnvp import RealNVPDeformation

torch.set_num_threads(2)

H, W, F = 24, 32, 6


def tiny_model(seed: int = 0) -> RealNVPDeformation:
    torch.manual_seed(seed)
    config = RealNVPConfig(
        coupling_hidden=32, pe_proj_dim=32, code_dim=16, code_hidden=32, field_hidden=32,
        affine_hidden=32,
    )
    return RealNVPDeformation(config, num_frames=F)


def identity(model: RealNVPDeformation) -> RealNVPDeformation:
    """Zero the last layer of every coupling and of the affine: every T_t is the identity."""
    with torch.no_grad():
        for c in model.bijection.couplings:
            c.st_out.weight.zero_()
            c.st_out.bias.zero_()
        model.bijection.affine.layers[-1].weight.zero_()
        model.bijection.affine.layers[-1].bias.zero_()
    return model


def make_batch(b: int = 3, n: int = 10, seed: int = 0) -> PairBatch:
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([W - 1.0, H - 1.0])
    return PairBatch(
        frames_i=torch.tensor([0, 2, 5, 1][:b]),
        frames_j=torch.tensor([1, 4, 3, 1][:b]),
        xy_i=torch.rand(b, n, 2, generator=g) * size,
        xy_j=torch.rand(b, n, 2, generator=g) * size,
        rgb_i=torch.rand(b, n, 3, generator=g),
        weight=torch.ones(b, n),
        flow_valid=torch.ones(b, n, dtype=torch.bool),
        is_match=torch.zeros(b, n, dtype=torch.bool),
        tool_i=torch.zeros(b, n),
        tool_field_j=None,
        height=H,
        width=W,
    )


class _ShiftDepth(DeformationModel):
    """Frame t's canonical depth is z + t (so frame j > i pushes samples beyond the range);
    constant density 1 and a colour equal to the canonical depth / 10."""

    def __init__(self) -> None:
        super().__init__(type("C", (), {"name": "shift"})(), F)

    def to_canonical(self, x, frames):
        return x + torch.stack([0 * frames, 0 * frames, frames], -1)[:, None].to(x.dtype)

    def from_canonical(self, x, frames):
        return x - torch.stack([0 * frames, 0 * frames, frames], -1)[:, None].to(x.dtype)

    def canonical_field(self, x):
        return (x[..., 2:3] / 10).expand(*x.shape[:-1], 3), torch.ones_like(x[..., 0])


class TestForwardPairs:
    def test_shapes_and_dtypes(self):
        model, batch = tiny_model(), make_batch()
        render = RenderConfig(samples_per_ray=8)
        out = forward_pairs(model, batch, render, stratified=True)
        b, n, k = 3, 10, 8
        assert out.xy_j.shape == (b, n, 2) and out.x_i.shape == out.x_j.shape == (b, n, 3)
        assert out.in_range.shape == (b, n) and out.in_range.dtype == torch.bool
        assert out.depths.shape == out.weights.shape == (b, n, k)
        assert out.samples_j.shape == out.canonical.shape == (b, n, k, 3)
        assert out.rgb.shape == (b, n, 3)
        for value in (out.xy_j, out.x_j, out.weights, out.canonical, out.rgb):
            assert value.dtype == torch.float32 and torch.isfinite(value).all()

    def test_identity_model_maps_points_to_themselves(self):
        model, batch = identity(tiny_model()), make_batch()
        out = forward_pairs(model, batch, RenderConfig(samples_per_ray=8, renormalize=True), True)
        torch.testing.assert_close(out.xy_j, batch.xy_i, rtol=0, atol=1e-4)
        torch.testing.assert_close(out.x_i, out.x_j, rtol=0, atol=1e-6)
        assert out.in_range.all()

    def test_without_renormalisation_points_shrink_to_the_centre(self):
        # The reference's bias: x_j = sum(w) * x_i when the ray is not opaque.
        model, batch = identity(tiny_model()), make_batch()
        out = forward_pairs(model, batch, RenderConfig(samples_per_ray=8), False)
        total = out.weights.sum(-1, keepdim=True)
        assert (total < 1).all()
        expected = R.denormalize_coords(total * R.normalize_coords(batch.xy_i, H, W), H, W)
        torch.testing.assert_close(out.xy_j, expected, rtol=0, atol=1e-4)

    def test_depth_range_masking_and_unmasked_colour(self):
        batch = make_batch(b=2)
        batch.frames_i = torch.tensor([0, 3])
        batch.frames_j = torch.tensor([0, 4])  # pair 1: mapped depth z - 1 for z < 1 is < 0
        render = RenderConfig(samples_per_ray=5)
        out = forward_pairs(_ShiftDepth(), batch, render, stratified=False)
        depths = torch.linspace(0, 2, 5)
        torch.testing.assert_close(out.samples_j[1, 0, :, 2], depths - 1)
        full = R.compositing_weights(1 - torch.exp(-torch.ones(5)))
        torch.testing.assert_close(out.weights[0, 0], full)
        torch.testing.assert_close(out.weights[1, 0], full * (depths >= 1))
        # Colour is composited with the unmasked weights (as the reference).
        canonical_depth = depths + 3
        expected_rgb = (full * canonical_depth / 10).sum()
        torch.testing.assert_close(out.rgb[1, 0], expected_rgb.expand(3))

    def test_deterministic_depths_and_seeded_jitter(self):
        model, batch = tiny_model(), make_batch()
        render = RenderConfig(samples_per_ray=6)
        out = forward_pairs(model, batch, render, stratified=False)
        torch.testing.assert_close(out.depths[1, 3], torch.linspace(0, 2, 6))
        a = forward_pairs(model, batch, render, True, torch.Generator().manual_seed(4))
        b = forward_pairs(model, batch, render, True, torch.Generator().manual_seed(4))
        torch.testing.assert_close(a.xy_j, b.xy_j, rtol=0, atol=0)
        assert not torch.equal(a.depths, out.depths)

    def test_canonical_is_the_models_and_gradients_flow(self):
        model, batch = tiny_model(), make_batch()
        render = RenderConfig(samples_per_ray=4)
        out = forward_pairs(model, batch, render, stratified=False)
        samples_i = R.lift(batch.xy_i, out.depths, H, W)
        with torch.no_grad():
            direct = model.to_canonical(samples_i.reshape(3, -1, 3), batch.frames_i)
        torch.testing.assert_close(out.canonical.reshape(3, -1, 3), direct)
        (out.xy_j.sum() + out.rgb.sum()).backward()
        for name, params in model.parameter_groups().items():
            assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params), name

    def test_bf16_autocast_close_to_fp32(self):
        model, batch = tiny_model(), make_batch()
        render = RenderConfig(samples_per_ray=8)
        ref = forward_pairs(model, batch, render, False)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = forward_pairs(model, batch, render, False)
        for name in ("xy_j", "x_j", "weights", "rgb", "canonical"):
            value = getattr(low, name)
            assert value.dtype == torch.float32, name
            assert torch.isfinite(value).all(), name
        # bf16 keeps ~3 significant digits through the MLPs.
        assert (low.samples_j - ref.samples_j).abs().max() < 0.02
        assert (low.canonical - ref.canonical).abs().max() < 0.02
        assert (low.rgb - ref.rgb).abs().max() < 0.02
        # The depth-range mask is discontinuous: samples at exactly z = 0 or 2 (the first and
        # last nominal depths) may fall either side of it. Compare the rays where it agrees.
        def inside(out):
            z = out.samples_j[..., 2]
            return (z >= 0) & (z <= 2)

        same = (inside(low) == inside(ref)).all(-1)
        assert same.float().mean() > 0.5
        assert (low.xy_j - ref.xy_j)[same].abs().max() < 0.3  # pixels
        assert (low.weights - ref.weights)[same].abs().max() < 0.02
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = forward_pairs(model, batch, render, True)
        (low.xy_j.sum() + low.rgb.sum()).backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


class TestLayeredCorrespondence:
    def test_points_take_their_layers_samples(self):
        # _ShiftDepth with i == j maps every sample to itself; density 1 everywhere, so the
        # unrestricted composite depth is the weighted mean over the whole ray, a tool
        # point's (layer 1) lies in front of the split and a tissue point's (-1) behind it.
        model, batch = _ShiftDepth(), make_batch(b=1, n=6)
        batch.frames_i = torch.tensor([1])
        batch.frames_j = torch.tensor([1])
        render = RenderConfig(samples_per_ray=8, renormalize=True)
        plain = forward_pairs(model, batch, render, stratified=False)
        layer = torch.tensor([[1, 1, -1, -1, 0, 0]])
        out = forward_pairs(model, batch, render, stratified=False, layer=layer, layer_split=1.0)
        z = out.x_i[0, :, 2]
        assert (z[:2] <= 1.0).all() and (z[2:4] >= 1.0).all()
        torch.testing.assert_close(out.x_i[0, 4:], plain.x_i[0, 4:])
        # Colour and the weights stored for the other losses are the whole ray's.
        torch.testing.assert_close(out.rgb, plain.rgb)
        torch.testing.assert_close(out.weights, plain.weights)
        with pytest.raises(ValueError, match="layer_split"):
            forward_pairs(model, batch, render, stratified=False, layer=layer)


class _PeakedDensity(_ShiftDepth):
    """_ShiftDepth with a density that is high only in a thin shell around depth ``peak``
    (in canonical depth for frame 0): nearly every ray's weight sits on one or two samples."""

    def __init__(self, peak: float = 0.9) -> None:
        super().__init__()
        self.peak = peak

    def canonical_field(self, x):
        colour = (x[..., 2:3] / 10).expand(*x.shape[:-1], 3)
        return colour, 60.0 * torch.exp(-((x[..., 2] - self.peak) / 0.08) ** 2)


class TestTopSampleCorrespondence:
    """render.correspondence_samples = M: only each ray's M heaviest samples go to frame j."""

    def test_a_peaked_ray_gives_the_full_passs_correspondence(self):
        model, batch = _PeakedDensity(), make_batch(b=2, n=12)
        batch.frames_i, batch.frames_j = torch.tensor([0, 0]), torch.tensor([0, 0])
        full = forward_pairs(model, batch, RenderConfig(samples_per_ray=16), stratified=False)
        top = forward_pairs(model, batch, RenderConfig(samples_per_ray=16,
                                                       correspondence_samples=3), False)
        assert top.samples_j.shape == (2, 12, 3, 3) and top.corr_index.shape == (2, 12, 3)
        torch.testing.assert_close(top.xy_j, full.xy_j, rtol=0, atol=1e-3)
        torch.testing.assert_close(top.x_j[..., 2], full.x_j[..., 2], rtol=0, atol=2e-3)
        # Colour, the weights of the distortion loss, and the canonical samples stay whole.
        torch.testing.assert_close(top.rgb, full.rgb)
        torch.testing.assert_close(top.weights, full.weights)
        assert top.canonical.shape == full.canonical.shape
        assert full.corr_index is None

    def test_the_chosen_samples_are_the_heaviest(self):
        model, batch = _PeakedDensity(), make_batch(b=1, n=5)
        batch.frames_i = batch.frames_j = torch.tensor([0])
        out = forward_pairs(model, batch, RenderConfig(samples_per_ray=16,
                                                       correspondence_samples=2), False)
        heaviest = out.weights.topk(2, dim=-1).indices.sort(dim=-1).values
        torch.testing.assert_close(out.corr_index, heaviest)

    def test_the_chosen_samples_carry_the_rays_weight_and_its_gradient(self):
        # A diffuse ray (density 1 everywhere): the M samples are rescaled to the whole ray's
        # weight, so with renormalisation off the composite keeps the full pass's scale, and
        # every sample's density gets a gradient through that rescaling.
        model, batch = _ShiftDepth(), make_batch(b=1, n=4)
        batch.frames_i = batch.frames_j = torch.tensor([1])
        sigma = torch.ones(16, requires_grad=True)
        # The field sees [B, N * K, 3]: sample k of every ray gets sigma[k].
        model.canonical_field = lambda x: ((x[..., 2:3] / 10).expand(*x.shape[:-1], 3),
                                           sigma.repeat(x.shape[1] // 16)[None])
        render = RenderConfig(samples_per_ray=16, correspondence_samples=4)
        out = forward_pairs(model, batch, render, stratified=False)
        full = forward_pairs(model, batch, RenderConfig(samples_per_ray=16), False)
        total = full.weights.sum(-1)
        composite_weight = out.x_i[..., 0] / R.normalize_coords(batch.xy_i, H, W)[..., 0]
        torch.testing.assert_close(composite_weight, total.detach(), rtol=1e-4, atol=1e-5)
        out.x_j.sum().backward()
        assert (sigma.grad.abs() > 0).all()

    def test_layers_choose_within_their_own_layer(self):
        model, batch = _PeakedDensity(peak=1.5), make_batch(b=1, n=4)
        batch.frames_i = batch.frames_j = torch.tensor([0])
        layer = torch.tensor([[1, 1, -1, -1]])
        render = RenderConfig(samples_per_ray=16, correspondence_samples=3)
        out = forward_pairs(model, batch, render, False, layer=layer, layer_split=1.0)
        chosen = out.depths.gather(2, out.corr_index)
        assert (chosen[0, :2] <= 1.0).all() and (chosen[0, 2:] >= 1.0).all()

    def test_a_training_step_with_every_loss_runs_and_is_finite(self, test_train, test_loss):
        from tapkit.engine.module import TTOModule

        model = tiny_model()
        render = RenderConfig(samples_per_ray=8, correspondence_samples=3)
        loss = test_loss.replace(scene_flow={"value": 20.0, "points": 4})
        module = TTOModule(model, None, loss.terms, test_train, render)
        batch = make_batch()
        out = forward_pairs(model, batch, render, stratified=True)
        terms = module.losses(batch, out, module.weights(test_train.steps))
        assert "scene_flow" in terms and "depth_range" in terms
        total = sum(terms.values())
        total.backward()
        assert torch.isfinite(total)
        assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
