"""The orthographic renderer: coordinates, ray depths, lifting/projection and compositing,
on hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch

from tapkit.engine import render as R

torch.set_num_threads(2)


class TestCoordinates:
    def test_corners_and_centre(self):
        xy = torch.tensor([[0.0, 0.0], [79.0, 63.0], [39.5, 31.5]])
        out = R.normalize_coords(xy, height=64, width=80)
        torch.testing.assert_close(out, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))

    def test_round_trip(self):
        xy = torch.rand(10, 2) * 100
        back = R.denormalize_coords(R.normalize_coords(xy, 37, 53), 37, 53)
        torch.testing.assert_close(back, xy)

    def test_in_frame(self):
        xy = torch.tensor([[0.0, 0.0], [-0.1, 5.0], [79.0, 63.0], [79.01, 1.0], [3.0, 63.5]])
        assert R.in_frame(xy, 64, 80).tolist() == [True, False, True, False, False]
        assert R.in_frame(xy, 64, 80, padding=0.5).tolist() == [True] * 5


class TestDepths:
    def test_deterministic_is_linspace(self):
        d = R.ray_depths((2, 3), 5, 0.0, 2.0, stratified=False)
        assert d.shape == (2, 3, 5)
        torch.testing.assert_close(d[1, 2], torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0]))

    def test_bins(self):
        lower, upper = R.sample_bins(R.nominal_depths(5, 0.0, 2.0))
        torch.testing.assert_close(lower, torch.tensor([0.0, 0.25, 0.75, 1.25, 1.75]))
        torch.testing.assert_close(upper, torch.tensor([0.25, 0.75, 1.25, 1.75, 2.0]))
        widths = R.interval_widths(R.nominal_depths(5, 0.0, 2.0))
        assert widths.sum().item() == pytest.approx(2.0)

    def test_stratified_within_bins_sorted_and_reproducible(self):
        g = torch.Generator().manual_seed(0)
        d = R.ray_depths((50, 40), 8, 0.0, 2.0, stratified=True, generator=g)
        lower, upper = R.sample_bins(R.nominal_depths(8, 0.0, 2.0))
        assert ((d >= lower) & (d <= upper)).all()
        assert (d[..., 1:] >= d[..., :-1]).all()
        assert d[..., 0].min() >= 0 and d[..., -1].max() <= 2
        # Jitter fills the bins (not stuck at the nominal depths).
        assert (d[..., 3] - d[..., 3].mean()).abs().max() > 0.05
        again = R.ray_depths((50, 40), 8, 0.0, 2.0, True, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(d, again, rtol=0, atol=0)


class TestLiftProject:
    def test_lift_then_project(self):
        xy = torch.tensor([[[10.0, 20.0], [0.0, 63.0]]])
        depths = R.ray_depths((1, 2), 4, 0.0, 2.0, stratified=False)
        samples = R.lift(xy, depths, 64, 80)
        assert samples.shape == (1, 2, 4, 3)
        torch.testing.assert_close(samples[0, 1, 0], torch.tensor([-1.0, 1.0, 0.0]))
        pixels, z = R.project(samples, 64, 80)
        torch.testing.assert_close(pixels, xy[:, :, None].expand(1, 2, 4, 2))
        torch.testing.assert_close(z, depths)


class TestCompositing:
    def test_alpha(self):
        sigma = torch.tensor([0.0, math.log(2.0), math.log(4.0)])
        torch.testing.assert_close(R.density_to_alpha(sigma), torch.tensor([0.0, 0.5, 0.75]))
        deltas = torch.tensor([1.0, 2.0, 0.5])
        torch.testing.assert_close(
            R.density_to_alpha(sigma, deltas), torch.tensor([0.0, 0.75, 0.5])
        )

    def test_transmittance_and_weights(self):
        alpha = torch.tensor([[0.5, 0.5, 0.5, 1.0]])
        t = R.transmittance(alpha)
        eps = R.TRANSMITTANCE_EPS
        expected = torch.tensor([[1.0, 0.5 + eps, (0.5 + eps) ** 2, (0.5 + eps) ** 3]])
        torch.testing.assert_close(t, expected)
        w = R.compositing_weights(alpha)
        torch.testing.assert_close(w, torch.tensor([[0.5, 0.25, 0.125, 0.125]]))
        assert w.sum().item() == pytest.approx(1.0)

    def test_render_weights_options(self):
        sigma = torch.full((2, 4), 0.5)
        plain = R.render_weights(sigma, False, 4, 0.0, 2.0)
        torch.testing.assert_close(plain, R.compositing_weights(1 - torch.exp(-sigma)))
        with_delta = R.render_weights(sigma, True, 4, 0.0, 2.0)
        delta = R.interval_widths(R.nominal_depths(4, 0.0, 2.0))
        torch.testing.assert_close(with_delta, R.compositing_weights(1 - torch.exp(-sigma * delta)))
        assert R.render_weights(sigma.bfloat16(), False, 4, 0.0, 2.0).dtype == torch.float32

    def test_composite(self):
        w = torch.tensor([[0.25, 0.25]])
        v = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
        torch.testing.assert_close(R.composite(w, v), torch.tensor([[1.0, 1.5]]))
        torch.testing.assert_close(R.composite(w, v, renormalize=True), torch.tensor([[2.0, 3.0]]))

    def test_gradients(self):
        sigma = torch.rand(3, 6, dtype=torch.float64, requires_grad=True)
        values = torch.rand(3, 6, 2, dtype=torch.float64, requires_grad=True)

        def fn(s, v):
            return R.composite(R.compositing_weights(R.density_to_alpha(s)), v, renormalize=True)

        assert torch.autograd.gradcheck(fn, (sigma, values))


class TestLayers:
    def test_layer_samples(self):
        depths = torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0])
        keep = R.layer_samples(depths, torch.tensor([1, -1, 0]), split=1.0)
        assert keep.tolist() == [[True, True, True, False, False],
                                 [False, False, True, True, True], [True] * 5]

    def test_restrict_to_layer_hand_computed(self):
        keep = torch.tensor([[True, True, False, False], [False, False, True, True]])
        w = torch.tensor([[0.2, 0.3, 0.4, 0.1]] * 2)
        out = R.restrict_to_layer(w, keep, total=torch.tensor([[1.0], [0.5]]))
        eps = 1e-6
        front = torch.tensor([0.2 + eps, 0.3 + eps, 0.0, 0.0])
        back = torch.tensor([0.0, 0.0, 0.4 + eps, 0.1 + eps])
        torch.testing.assert_close(out[0], front / front.sum())
        torch.testing.assert_close(out[1], 0.5 * back / back.sum())
        # Default total: the weights' own.
        torch.testing.assert_close(R.restrict_to_layer(w, keep).sum(-1), w.sum(-1))

    def test_empty_layer_and_gradient(self):
        # No weight in the kept layer: a tiny uniform weight, rescaled to the total; still
        # differentiable and finite.
        keep = torch.tensor([[False, False, True, True]])
        w = torch.tensor([[0.6, 0.4, 0.0, 0.0]], requires_grad=True)
        out = R.restrict_to_layer(w, keep)
        torch.testing.assert_close(out.detach(), torch.tensor([[0.0, 0.0, 0.5, 0.5]]))
        (out * torch.tensor([[0.0, 0.0, 1.0, 0.0]])).sum().backward()
        assert torch.isfinite(w.grad).all() and w.grad.abs().sum() > 0
