"""Every loss term on a hand-computed case, with its gradient, and the weight schedules."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tapkit.components.deformation import DeformationModel
from tapkit.engine import losses as L
from tapkit.engine.batch import PairBatch, PairOutputs
from tapkit.engine.config import Ramp

torch.set_num_threads(2)


class TestWeightAt:
    def test_reference_schedules(self):
        total = 100_000
        assert L.weight_at(Ramp(10.0, 0.0, 0.5), 25_000, total) == pytest.approx(5.0)
        assert L.weight_at(Ramp(10.0, 0.0, 0.5), 0, total) == 0.0
        assert L.weight_at(Ramp(10.0, 0.0, 0.5), 90_000, total) == 10.0
        assert L.weight_at(Ramp(0.1, 0.0, 0.5), 25_000, total) == pytest.approx(0.05)
        distortion = Ramp(10.0, 0.4, 0.6)
        assert L.weight_at(distortion, 40_000, total) == 0.0
        assert L.weight_at(distortion, 50_000, total) == pytest.approx(5.0)
        assert L.weight_at(distortion, 60_000, total) == pytest.approx(10.0)
        mask = Ramp(1.0, 0.2, 0.2)
        assert L.weight_at(mask, 20_000, total) == 0.0
        assert L.weight_at(mask, 20_001, total) == 1.0

    def test_a_fading_ramp_goes_back_to_zero(self):
        # The tool-motion term as an initialisation: full weight, then linear down to 0.
        fade = Ramp(2.0, 0.0, 0.1, 0.5, 0.7)
        assert L.weight_at(fade, 5, 100) == pytest.approx(1.0)
        assert L.weight_at(fade, 50, 100) == 2.0
        assert L.weight_at(fade, 60, 100) == pytest.approx(1.0)
        assert L.weight_at(fade, 70, 100) == 0.0
        assert L.weight_at(fade, 99, 100) == 0.0
        assert L.weight_at(Ramp(2.0, 0.0, 0.0, 0.5, 0.5), 51, 100) == 0.0  # a step down
        # Without a fade the schedule is the reference's, to the end.
        assert L.weight_at(Ramp(2.0, 0.0, 0.1), 99, 100) == 2.0

    def test_matches_weight_scheduler_everywhere(self):
        def weight_scheduler(step, start, slope, lo, hi):  # the reference's
            w = 0.0 if step <= start else slope * (step - start)
            return float(np.clip(w, lo, hi))

        for step in range(0, 100_001, 997):
            assert L.weight_at(Ramp(10, 0, 0.5), step, 100_000) == pytest.approx(
                weight_scheduler(step, 0, 1 / 5000, 0, 10))
            assert L.weight_at(Ramp(10, 0.4, 0.6), step, 100_000) == pytest.approx(
                weight_scheduler(step, 40000, 1 / 2000, 0, 10))
            assert L.weight_at(Ramp(1, 0.2, 0.2), step, 100_000) == pytest.approx(
                weight_scheduler(step, 20000, 1, 0, 1))

    def test_zero_value(self):
        assert L.weight_at(Ramp(0.0, 0.2, 0.2), 50, 100) == 0.0


class TestMaskedL1:
    def test_drop_max(self):
        e = torch.arange(5.0)[:, None]
        assert L.masked_l1(e, torch.zeros_like(e)).item() == pytest.approx(1.5)
        assert L.masked_l1(e, torch.zeros_like(e), drop_max=False).item() == pytest.approx(2.0)

    def test_ties_of_the_max_are_dropped(self):
        e = torch.tensor([[1.0], [3.0], [3.0]])
        assert L.masked_l1(e, torch.zeros_like(e)).item() == pytest.approx(1.0)

    def test_mean_over_coordinates_weights_and_mask(self):
        pred = torch.tensor([[1.0, 3.0], [2.0, 0.0], [10.0, 10.0], [4.0, 4.0], [0.0, 6.0]])
        gt = torch.zeros(5, 2)
        w = torch.tensor([1.0, 0.5, 1.0, 2.0, 1.0])
        mask = torch.tensor([True, True, False, True, True])
        # e = [2, 1, 10, 4, 3]; selected [2, 1, 4, 3]; drop 4 -> [2, 1, 3], w [1, .5, 1].
        assert L.masked_l1(pred, gt, w, mask).item() == pytest.approx((2 + 0.5 + 3) / 3)
        assert L.masked_l1(pred, gt, w, mask, normalize=True).item() == pytest.approx(
            (2 + 0.5 + 3) / 2.5, rel=1e-6)

    def test_empty_is_zero_not_nan(self):
        x = torch.rand(4, 2, requires_grad=True)
        for mask in (torch.zeros(4, dtype=torch.bool), torch.tensor([True, False, False, False])):
            loss = L.masked_l1(x, torch.zeros(4, 2), torch.ones(4), mask)
            assert loss.item() == 0.0
            loss.backward()
            assert torch.isfinite(x.grad).all()

    def test_gradient(self):
        pred = torch.tensor([[1.0, -2.0], [3.0, 3.0], [0.5, 0.5]], requires_grad=True)
        w = torch.tensor([2.0, 1.0, 4.0])
        L.masked_l1(pred, torch.zeros(3, 2), w).backward()
        # Point 1 (e = 3) is dropped; d/dpred = w * sign / (2 coords * 2 kept points).
        expected = torch.tensor([[0.5, -0.5], [0.0, 0.0], [1.0, 1.0]])
        torch.testing.assert_close(pred.grad, expected)


class TestGradientLoss:
    def test_consecutive_pairs_of_the_masked_list(self):
        pred = torch.tensor([[[0.0], [1.0], [5.0]], [[3.0], [9.0], [7.0]]])  # [2, 3, 1]
        gt = torch.zeros_like(pred)
        mask = torch.tensor([[True, False, True], [True, True, False]])
        # List: 0, 5, 3, 9 -> diffs 5, -2, 6 -> |.| = 5, 2, 6; drop 6 -> mean(5, 2).
        assert L.gradient_loss(pred, gt, None, mask).item() == pytest.approx(3.5)

    def test_pair_weights_normalised(self):
        pred = torch.tensor([[0.0], [2.0], [3.0], [7.0]])
        gt = torch.zeros_like(pred)
        w = torch.tensor([1.0, 2.0, 0.5, 1.0])
        # diffs 2, 1, 4 with pair weights 2, 1, .5; drop 4 -> (2*2 + 1*1) / 3.
        loss = L.gradient_loss(pred, gt, w)
        assert loss.item() == pytest.approx(5.0 / 3.0, rel=1e-6)

    def test_fewer_than_two_points(self):
        x = torch.rand(1, 3, 2)
        assert L.gradient_loss(x, x + 1, None, torch.tensor([[True, False, False]])).item() == 0.0

    def test_gradient(self):
        pred = torch.tensor([[0.0], [2.0], [3.0], [7.0]], dtype=torch.float64, requires_grad=True)
        L.gradient_loss(pred, torch.zeros_like(pred), None, drop_max=False).backward()
        # mean(|p1-p0|, |p2-p1|, |p3-p2|) / 3 pairs: each term's signs.
        expected = torch.tensor([[-1.0], [0.0], [0.0], [1.0]], dtype=torch.float64) / 3
        torch.testing.assert_close(pred.grad, expected)


class TestPointTerms:
    def test_flow_and_long_term(self):
        pred = torch.tensor([[[1.0, 1.0], [2.0, 4.0], [0.0, 0.0]]], requires_grad=True)
        target = torch.zeros(1, 3, 2)
        w = torch.tensor([[1.0, 0.5, 2.0]])
        mask = torch.tensor([[True, True, True]])
        # e = 1, 3, 0; drop 3 -> (1*1 + 0*2) / 2.
        loss = L.flow_loss(pred, target, w, mask)
        assert loss.item() == pytest.approx(0.5)
        loss.backward()
        torch.testing.assert_close(pred.grad[0, 0], torch.tensor([0.25, 0.25]))
        assert L.flow_loss(pred, target, w, mask).item() == pytest.approx(0.5)

    def test_selections(self):
        batch = _batch()
        out = _outputs(in_range=torch.tensor([[True, True, True, False]]))
        assert L.flow_mask(batch, out, "and").tolist() == [[True, False, False, False]]
        assert L.flow_mask(batch, out, "or").tolist() == [[True, True, False, False]]
        assert L.match_mask(batch, out).tolist() == [[False, False, True, False]]
        assert L.flow_mask(batch, _outputs(torch.zeros(1, 4, dtype=bool)), "or").tolist() == [
            [True, False, False, False]
        ]
        with pytest.raises(ValueError):
            L.flow_mask(batch, out, "xor")
        assert L.query_in_frame(batch).all()

    def test_photometric(self):
        pred = torch.tensor([[[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
        gt = torch.tensor([[[0.5, 0.5, 0.5], [0.3, 0.3, 0.3], [1.0, 1.0, 0.4]]])
        # MSE over the 9 values; the "gradient" part: two consecutive differences, the
        # larger of the two residuals dropped.
        mse = (3 * 0.09 + 0.36) / 9
        dp = pred[0, 1:] - pred[0, :-1]
        dg = gt[0, 1:] - gt[0, :-1]
        e = (dp - dg).abs().mean(-1)
        grad = e[e < e.max()].mean()
        assert L.photometric(pred, gt).item() == pytest.approx(mse + grad.item(), rel=1e-6)
        p = pred.clone().requires_grad_(True)
        L.photometric(p, gt).backward()
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0

    def test_depth_range(self):
        z = torch.tensor([-0.5, 0.0, 1.0, 2.0, 2.5, 3.0], requires_grad=True)
        loss = L.depth_range_loss(z, 0.0, 2.0)
        assert loss.item() == pytest.approx((0.25 + 0.25 + 1.0) / 6)
        loss.backward()
        torch.testing.assert_close(z.grad, torch.tensor([-1.0, 0, 0, 0, 1.0, 2.0]) / 6)

    def test_sphere(self):
        x = torch.tensor([[0.5, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 1.0]], requires_grad=True)
        loss = L.sphere_loss(x)
        assert loss.item() == pytest.approx((9.0 + 0.0) / 2)
        loss.backward()
        # d/dx of (|x|^2 - 1)^2 / 2 at (2, 0, 0): 2 * 3 * 4 / 2 = 12.
        torch.testing.assert_close(x.grad[1], torch.tensor([12.0, 0.0, 0.0]))
        assert L.sphere_loss(torch.zeros(3, 3)).item() == 0.0


class TestDistortion:
    @staticmethod
    def _reference(t, w):  # criterion.lossfun_distortion, O(K^2)
        ut = (t[..., 1:] + t[..., :-1]) / 2
        dut = torch.abs(ut[..., :, None] - ut[..., None, :])
        inter = torch.sum(w * torch.sum(w[..., None, :] * dut, dim=-1), dim=-1)
        intra = torch.sum(w**2 * (t[..., 1:] - t[..., :-1]), dim=-1) / 3
        return (inter + intra).mean()

    def test_hand_computed(self):
        depths = torch.tensor([[0.0, 1.0, 2.0]])
        w = torch.tensor([[0.5, 0.0, 0.5]])
        # edges 0,1,2,2 -> mids .5, 1.5, 2; widths 1, 1, 0.
        # inter = 2 * .5 * .5 * 1.5 = .75; intra = .25 * 1 / 3.
        assert L.distortion_loss(depths, w).item() == pytest.approx(0.75 + 0.25 / 3)

    def test_equals_the_quadratic_form_and_gradient(self):
        g = torch.Generator().manual_seed(0)
        depths = torch.sort(torch.rand(4, 5, 9, generator=g, dtype=torch.float64) * 2, -1).values
        w = torch.rand(4, 5, 9, generator=g, dtype=torch.float64, requires_grad=True)
        t = torch.cat([depths, depths[..., -1:]], -1)
        torch.testing.assert_close(L.distortion_loss(depths, w), self._reference(t, w))
        ours = torch.autograd.grad(L.distortion_loss(depths, w), w)[0]
        theirs = torch.autograd.grad(self._reference(t, w), w)[0]
        torch.testing.assert_close(ours, theirs)


class _Translations(DeformationModel):
    """T_t(x) = x + c_t: scene flow from i to j is c_i - c_j."""

    def __init__(self, offsets: torch.Tensor) -> None:
        super().__init__(type("C", (), {"name": "translations"})(), offsets.shape[0])
        self.offsets = torch.nn.Parameter(offsets.clone())

    def to_canonical(self, x, frames):
        return x + self.offsets[frames][:, None]

    def from_canonical(self, x, frames):
        return x - self.offsets[frames][:, None]

    def canonical_field(self, x):
        return torch.full_like(x, 0.5), torch.ones_like(x[..., 0])


class TestSceneFlow:
    def test_value_and_gradient(self):
        offsets = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1, 0], [0.0, 0, 3]])
        model = _Translations(offsets)
        frames = torch.tensor([1, 2, 0, 3])  # rows 2 and 3 have no two neighbours
        g = torch.Generator().manual_seed(0)
        samples = torch.rand(4, 2, 3, 3, generator=g)
        canonical = model.to_canonical(samples.reshape(4, 6, 3), frames).reshape(4, 2, 3, 3)
        loss = L.scene_flow_smoothness(model, canonical, samples, frames, 4, drop_max=False)
        # Residual (x - x_prev) - (x_next - x) = 2 c_i - c_{i-1} - c_{i+1}, the same for
        # every sample: row 0 (i=1): 2(1,0,0) - 0 - (1,1,0) = (1,-1,0) -> 2/3;
        # row 1 (i=2): 2(1,1,0) - (1,0,0) - (0,0,3) = (1,2,-3) -> 2.
        assert loss.item() == pytest.approx((2 / 3 + 2.0) / 2, rel=1e-6)
        loss.backward()
        assert model.offsets.grad.abs().sum() > 0

    def test_reuses_the_canonical_samples(self):
        # Only the inverses run: a model whose to_canonical fails still works.
        model = _Translations(torch.zeros(5, 3))
        model.to_canonical = None
        samples = torch.rand(2, 3, 4, 3)
        loss = L.scene_flow_smoothness(model, samples, samples, torch.tensor([2, 3]), 5)
        assert loss.item() == 0.0

    def test_no_valid_row(self):
        model = _Translations(torch.rand(3, 3))
        samples = torch.rand(2, 2, 2, 3)
        loss = L.scene_flow_smoothness(model, samples, samples, torch.tensor([0, 2]), 3)
        assert loss.item() == 0.0


class TestMaskLosses:
    @staticmethod
    def _mask():
        mask = torch.zeros(1, 8, 10)
        mask[0, 2:6, 3:7] = 1.0  # tool pixels x in 3..6, y in 2..5
        return mask

    def test_reference_value(self):
        mask = self._mask()
        xy = torch.tensor([[[4.0, 3.0], [2.5, 3.0], [0.0, 0.0], [4.0, 3.0]]])
        tool = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
        # Sampled 1, 0.5 (half way to the edge), 0; the tissue point is ignored.
        loss = L.mask_loss_reference(xy, tool, mask)
        assert loss.item() == pytest.approx((0 + 0.25 + 1) / 3)
        valid = torch.tensor([[True, True, False, True]])
        assert L.mask_loss_reference(xy, tool, mask, valid).item() == pytest.approx(0.125)

    def test_reference_gradient_only_at_edges(self):
        mask = self._mask()
        xy = torch.tensor([[[2.5, 3.0], [0.5, 0.5]]], requires_grad=True)
        L.mask_loss_reference(xy, torch.ones(1, 2), mask).backward()
        assert xy.grad[0, 0, 0] < 0  # pulled into the tool (towards +x)
        assert xy.grad[0, 1].abs().sum() == 0  # far from the edge: nothing

    def test_reference_empty_is_zero(self):
        xy = torch.rand(1, 3, 2) * 5
        loss = L.mask_loss_reference(xy, torch.zeros(1, 3), self._mask())
        assert loss.item() == 0.0 and not math.isnan(loss.item())

    def test_distance_field_convention(self):
        mask = self._mask()[0].bool()
        field = L.tool_distance_field(mask.numpy())
        assert field.dtype == np.float32 and field.shape == (8, 10)
        px = 2.0 / 9.0  # normalised units per pixel (max(H, W) - 1 = 9)
        assert field[3, 1] == pytest.approx(1.5 * px)  # 2 px left of the tool's first column
        assert field[3, 2] == pytest.approx(0.5 * px)
        assert field[3, 3] == pytest.approx(-0.5 * px)
        assert field[3, 4] == pytest.approx(-1.5 * px)
        assert (field[mask.numpy()] < 0).all() and (field[~mask.numpy()] > 0).all()
        as_tensor = L.tool_distance_field(mask)
        assert isinstance(as_tensor, torch.Tensor)
        np.testing.assert_allclose(as_tensor.numpy(), field)
        empty = L.tool_distance_field(np.zeros((4, 5), bool))
        full = L.tool_distance_field(np.ones((4, 5), bool))
        assert (empty > 0).all() and (full < 0).all()

    def test_distance_value_and_symmetry(self):
        mask = self._mask()[0].bool()
        field = torch.from_numpy(L.tool_distance_field(mask.numpy()))[None]
        px = 2.0 / 9.0
        xy = torch.tensor([[[4.0, 3.0], [1.0, 3.0], [0.0, 3.0], [4.0, 3.0]]])
        tool = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
        # Tool point inside: 0; tool point at x=1 (field 1.5 px): 1.5 px; tissue point
        # outside: 0; tissue point at x=4 inside the tool (field -1.5 px): 1.5 px.
        loss = L.mask_loss_distance(xy, tool, field)
        assert loss.item() == pytest.approx((0 + 1.5 * px + 0 + 1.5 * px) / 4, rel=1e-5)
        one_sided = L.mask_loss_distance(xy, tool, field, tissue_weight=0.0)
        assert one_sided.item() == pytest.approx(1.5 * px / 2, rel=1e-5)

    def test_distance_gradient_everywhere(self):
        mask = self._mask()[0].bool()
        field = torch.from_numpy(L.tool_distance_field(mask.numpy()))[None]
        xy = torch.tensor([[[0.5, 3.0], [8.5, 3.0]]], requires_grad=True)  # both far outside
        L.mask_loss_distance(xy, torch.ones(1, 2), field).backward()
        assert xy.grad[0, 0, 0] < 0 and xy.grad[0, 1, 0] > 0  # both pulled towards the tool
        empty = L.mask_loss_distance(xy, torch.ones(1, 2), field, torch.zeros(1, 2, dtype=bool))
        assert empty.item() == 0.0

    @staticmethod
    def _blobs(seed: int, height: int = 77, width: int = 96) -> np.ndarray:
        """A few random ellipses and bars: tool-like masks at preset=test's resolution."""
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[:height, :width]
        mask = np.zeros((height, width), bool)
        for _ in range(rng.integers(1, 4)):
            cy, cx = rng.uniform(0, height), rng.uniform(0, width)
            ry, rx = rng.uniform(2, 20, 2)
            mask |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
        return mask

    def test_distance_field_is_exact_so_every_process_gets_the_same_bits(self):
        # OpenCV's precise transform differs in its last float32 bit between processes; that
        # bit made two runs of one seed part (issue 14). exact_distance is the integer distance's
        # square root, a function of the mask alone.
        for seed in range(6):
            mask = self._blobs(seed)
            ys, xs = np.nonzero(~mask)  # the zero pixels whose distance is measured to
            yy, xx = np.mgrid[:mask.shape[0], :mask.shape[1]]
            squared = ((yy[..., None] - ys) ** 2 + (xx[..., None] - xs) ** 2).min(-1)
            np.testing.assert_array_equal(L.exact_distance(mask), np.sqrt(squared.astype(float)))

    def test_distance_field_bits_in_fresh_processes(self, tmp_path):
        import subprocess
        import sys

        masks = tmp_path / "masks.npy"
        np.save(masks, np.stack([self._blobs(seed) for seed in range(6)]))
        code = ("import hashlib, sys, numpy as np; from tapkit.engine.losses import "
                "tool_distance_field as f; print(hashlib.sha1(b''.join(f(m).tobytes() "
                "for m in np.load(sys.argv[1]))).hexdigest())")
        digests = {subprocess.run([sys.executable, "-c", code, str(masks)], capture_output=True,
                                  text=True, check=True).stdout for _ in range(3)}
        assert len(digests) == 1, digests


def _batch() -> PairBatch:
    n = 4
    return PairBatch(
        frames_i=torch.tensor([0]), frames_j=torch.tensor([1]),
        xy_i=torch.tensor([[[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0]]]),
        xy_j=torch.zeros(1, n, 2), rgb_i=torch.zeros(1, n, 3), weight=torch.ones(1, n),
        flow_valid=torch.tensor([[True, False, True, False]]),
        is_match=torch.tensor([[False, False, True, True]]),
        tool_i=torch.zeros(1, n), tool_field_j=None, height=8, width=10,
    )


def _outputs(in_range: torch.Tensor) -> PairOutputs:
    n, k = in_range.shape[1], 2
    return PairOutputs(
        xy_j=torch.zeros(1, n, 2), x_i=torch.zeros(1, n, 3), x_j=torch.zeros(1, n, 3),
        in_range=in_range, depths=torch.zeros(1, n, k), weights=torch.zeros(1, n, k),
        samples_j=torch.zeros(1, n, k, 3), canonical=torch.zeros(1, n, k, 3),
        rgb=torch.zeros(1, n, 3),
    )


class TestLayerLoss:
    def test_value_on_a_hand_computed_case(self):
        # split 1, margin 0.1: tools must sit at z <= 0.9, tissue at z >= 1.1
        z_i = torch.tensor([[0.5, 1.3, 1.0, 0.7]])
        z_j = torch.tensor([[1.2, 1.5, 0.8, 0.0]])
        tool = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
        # frame i: tool 0.5 ok, tool 1.3 -> 0.4, tissue 1.0 -> 0.1, tissue 0.7 -> 0.4: mean 0.225
        # frame j: tool 1.2 -> 0.3, tool 1.5 -> 0.6, tissue 0.8 -> 0.3, tissue 0.0 -> 1.1
        value = L.layer_loss(z_i, z_j, tool, None, split=1.0, margin=0.1)
        assert value.item() == pytest.approx(0.225 + 2.3 / 4)
        valid = torch.tensor([[True, False, True, False]])  # frame j: 0.3 and 0.3 count
        value = L.layer_loss(z_i, z_j, tool, valid, split=1.0, margin=0.1)
        assert value.item() == pytest.approx(0.225 + 0.3)

    def test_gradient_pushes_tools_forward_and_tissue_back(self):
        z_i = torch.tensor([[1.3, 0.7, 0.5]], requires_grad=True)
        z_j = torch.tensor([[1.3, 0.7, 1.5]], requires_grad=True)
        tool = torch.tensor([[1.0, 0.0, 1.0]])
        L.layer_loss(z_i, z_j, tool).backward()
        # a positive gradient lowers z under descent: the tool moves forward, tissue back
        assert z_i.grad.flatten().tolist() == pytest.approx([1 / 3, -1 / 3, 0.0])
        assert z_j.grad.flatten().tolist() == pytest.approx([1 / 3, -1 / 3, 1 / 3])
