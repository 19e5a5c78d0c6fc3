"""KMeansARAP: the rigidity contract, batched K-means, both loss forms against hand-computed
values and the reference's loop, and the gradient it does (or, as the reference, does not)
carry into a deformation model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tapkit.models.config import KMeansARAPConfig, RealNVPConfig
from tapkit.models.realnvp import RealNVPDeformation
from tapkit.models.rigidity import KMeansARAP, kmeans, select_points
from tapkit.testing import RigidityContract

torch.set_num_threads(2)


def prior(**overrides) -> KMeansARAP:
    return KMeansARAP(KMeansARAPConfig(**overrides))


class TestDistanceContract(RigidityContract):
    def make_component(self):
        return prior(form="distance")


class TestReferenceFormContract(RigidityContract):
    def make_component(self):
        return prior(form="reference")


class TestNonDifferentiableContract(RigidityContract):
    def make_component(self):
        return prior(form="reference", differentiable=False)


def _two_motions(seed: int = 0, n: int = 20):
    """Two tool parts: one translating by +0.5 x, one by -0.5 y, far apart in space."""
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(n, 3, generator=g) * 0.1
    b = torch.rand(n, 3, generator=g) * 0.1 + 1.0
    x_i = torch.cat([a, b])
    x_j = torch.cat([a + torch.tensor([0.5, 0.0, 0.0]), b + torch.tensor([0.0, -0.5, 0.0])])
    return x_i, x_j


class TestKMeans:
    def test_separable_clusters_batched(self):
        x_i, x_j = _two_motions()
        features = torch.cat([x_i - x_j, x_i, x_j], -1)
        perm = torch.randperm(40, generator=torch.Generator().manual_seed(3))
        batch = torch.stack([features, features[perm]])
        valid = torch.ones(2, 40, dtype=torch.bool)
        labels = kmeans(batch, valid, clusters=2, iterations=5)
        truth = torch.cat([torch.zeros(20), torch.ones(20)]).long()
        for b, t in ((0, truth), (1, truth[perm])):
            same = (labels[b] == t).all() or (labels[b] == 1 - t).all()
            assert same

    def test_invalid_points_are_ignored(self):
        x_i, x_j = _two_motions(n=10)
        features = torch.cat([x_i - x_j, x_i, x_j], -1)
        # A far outlier that would grab a centre if it counted.
        features = torch.cat([features, torch.full((1, 9), 100.0)])[None]
        valid = torch.ones(1, 21, dtype=torch.bool)
        valid[0, -1] = False
        labels = kmeans(features, valid, clusters=2, iterations=5)[0, :20]
        assert labels[:10].unique().numel() == 1 and labels[10:].unique().numel() == 1
        assert labels[0] != labels[10]

    def test_deterministic(self):
        features = torch.randn(3, 30, 9, generator=torch.Generator().manual_seed(0))
        valid = torch.rand(3, 30, generator=torch.Generator().manual_seed(1)) > 0.3
        a = kmeans(features, valid, 2, 10)
        b = kmeans(features.clone(), valid, 2, 10)
        assert torch.equal(a, b)

    def test_select_points(self):
        tool = torch.tensor([[False, True, False, True, True], [False] * 5])
        index, valid = select_points(tool, max_points=2)
        assert index.shape == (2, 2)
        assert index[0].tolist() == [1, 3] and valid[0].tolist() == [True, True]
        assert valid[1].tolist() == [False, False]


class TestLossValues:
    def test_distance_form_hand_computed(self):
        # One cluster of three points; only point 2 moves, by (0, 1, 0).
        x_i = torch.tensor([[[0.0, 0, 0], [3.0, 0, 0], [0.0, 4, 0]]])
        x_j = x_i.clone()
        x_j[0, 2, 1] += 1.0
        tool = torch.ones(1, 3, dtype=torch.bool)
        loss = prior(form="distance", clusters=1)(x_i, x_j, tool)
        # Pairs (0,1): 3 vs 3 -> 0; (0,2): 4 vs 5 -> 1; (1,2): 5 vs sqrt(9 + 25) -> .
        expected = (0.0 + 1.0 + abs(5.0 - np.sqrt(34.0))) / 3
        assert loss.item() == pytest.approx(expected, rel=1e-6)

    def test_reference_form_hand_computed(self):
        x_i = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
        x_j = torch.tensor([[[1.0, 0, 0], [1.0, 2, 0]]])  # d = (-1,0,0) and (0,-2,0)
        tool = torch.ones(1, 2, dtype=torch.bool)
        loss = prior(form="reference", clusters=1)(x_i, x_j, tool)
        # | (1,0,0) - (0,2,0) | = sqrt(5), one pair.
        assert loss.item() == pytest.approx(np.sqrt(5.0), rel=1e-6)

    def test_rotation_is_free_in_distance_form_only(self):
        g = torch.Generator().manual_seed(0)
        x_i = torch.rand(1, 30, 3, generator=g)
        c, s = np.cos(0.4), np.sin(0.4)
        rotation = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float32)
        x_j = x_i @ rotation.T + 0.3
        tool = torch.ones(1, 30, dtype=torch.bool)
        assert prior(form="distance")(x_i, x_j, tool).item() < 1e-5
        assert prior(form="reference")(x_i, x_j, tool).item() > 1e-2

    def test_reference_form_matches_the_reference_loop(self):
        """The released ARAP_loss on clusters that scikit-learn and Lloyd agree on."""
        pairs = [_two_motions(seed=s, n=12) for s in range(2)]
        x_i = torch.stack([p[0] for p in pairs])
        x_j = torch.stack([p[1] for p in pairs])
        x_j = x_j + 0.01 * torch.randn(x_j.shape, generator=torch.Generator().manual_seed(5))
        tool = torch.rand(2, 24, generator=torch.Generator().manual_seed(2)) > 0.2
        loss = prior(form="reference")(x_i, x_j, tool)

        total, count = 0.0, 0
        for b in range(2):
            m = tool[b].numpy()
            a, c = x_i[b].numpy()[m], x_j[b].numpy()[m]
            labels = (np.arange(24)[m] >= 12).astype(int)  # the true motion groups
            for label in set(labels):
                sel = labels == label
                diff = np.abs(a[sel] - c[sel])
                if len(diff) > 1:
                    matrix = np.linalg.norm(diff[:, None] - diff[None], axis=-1)
                    upper = np.triu_indices_from(matrix, k=1)
                    total += matrix[upper].sum()
                    count += len(matrix[upper])
        assert loss.item() == pytest.approx(total / count, rel=1e-5)

    def test_normalised_over_all_pairs_of_the_batch(self):
        x_i = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]]]).repeat(2, 1, 1)
        x_j = x_i.clone()
        x_j[0, 1, 0] = 2.0  # pair 0: distance 1 -> 2, cost 1
        tool = torch.tensor([[True, True, False], [True, True, False]])
        loss = prior(form="distance", clusters=1)(x_i, x_j, tool)
        assert loss.item() == pytest.approx(0.5)  # (1 + 0) / 2 pairs

    def test_single_tool_point_and_none(self):
        x_i = torch.rand(2, 5, 3)
        tool = torch.zeros(2, 5, dtype=torch.bool)
        tool[0, 1] = True
        for form in ("distance", "reference"):
            loss = prior(form=form)(x_i, x_i + 1, tool)
            assert loss.item() == 0.0 and torch.isfinite(loss)

    def test_describe_and_validation(self):
        assert prior().describe()["differentiable"] is True
        assert prior(differentiable=False).describe()["differentiable"] is False
        with pytest.raises(ValueError, match="form"):
            prior(form="rigid")


def _tiny_model() -> RealNVPDeformation:
    torch.manual_seed(0)
    config = RealNVPConfig(
        coupling_hidden=16, pe_proj_dim=16, code_dim=8, code_hidden=16, field_hidden=16,
        affine_hidden=16,
    )
    return RealNVPDeformation(config, num_frames=4)


class TestGradient:
    """REFERENCE 7.1: the released prior has no gradient; tapkit's must carry one."""

    def _mapped(self, model):
        g = torch.Generator().manual_seed(1)
        x_i = torch.rand(2, 24, 3, generator=g) * 2 - 1
        x_i[..., 2] += 1
        x_j = model.from_canonical(model.to_canonical(x_i, torch.tensor([0, 1])),
                                   torch.tensor([2, 3]))
        tool = torch.ones(2, 24, dtype=torch.bool)
        return x_i, x_j, tool

    @pytest.mark.parametrize("form", ["distance", "reference"])
    def test_gradient_reaches_the_deformation_through_x_j(self, form):
        model = _tiny_model()
        x_i, x_j, tool = self._mapped(model)
        loss = prior(form=form)(x_i, x_j, tool)
        assert loss.requires_grad and loss.item() > 0
        loss.backward()
        grads = [p.grad for p in model.bijection.parameters()]
        assert any(g is not None and g.abs().sum() > 0 for g in grads)
        assert all(torch.isfinite(g).all() for g in grads if g is not None)

    def test_non_differentiable_gives_exactly_zero_gradient(self):
        model = _tiny_model()
        x_i, x_j, tool = self._mapped(model)
        value = prior(form="reference", differentiable=False)(x_i, x_j, tool)
        assert not value.requires_grad and value.item() > 0
        reference_value = prior(form="reference")(x_i, x_j, tool)
        assert value.item() == pytest.approx(reference_value.item())
        (value + 0.0 * x_j.sum()).backward()
        for p in model.parameters():
            assert p.grad is None or torch.equal(p.grad, torch.zeros_like(p.grad))

    def test_gradient_is_the_analytic_one(self):
        x_i = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]], dtype=torch.float64)
        x_j = torch.tensor([[[0.0, 0, 0], [2.0, 0, 0]]], dtype=torch.float64, requires_grad=True)
        tool = torch.ones(1, 2, dtype=torch.bool)
        prior(form="distance", clusters=1)(x_i, x_j, tool).backward()
        # | |x_i1 - x_i0| - |x_j1 - x_j0| | = |1 - 2|: d/dx_j1 = +e_x, d/dx_j0 = -e_x.
        expected = torch.tensor([[[-1.0, 0, 0], [1.0, 0, 0]]], dtype=torch.float64)
        torch.testing.assert_close(x_j.grad, expected)

    def test_all_points_identical_is_finite(self):
        x = torch.zeros(1, 6, 3, requires_grad=True)
        tool = torch.ones(1, 6, dtype=torch.bool)
        for form in ("distance", "reference"):
            x.grad = None
            prior(form=form)(x, x * 2, tool).backward()
            assert torch.isfinite(x.grad).all()


def test_pairs_mask_excludes_other_clusters():
    # Two rigid parts moving differently: within-part costs 0, so the prior is ~0; across
    # parts it would not be (distances between the parts change).
    x_i, x_j = _two_motions(n=10)
    tool = torch.ones(1, 20, dtype=torch.bool)
    assert prior(form="distance")(x_i[None], x_j[None], tool).item() < 1e-5
    mixed = prior(form="distance", clusters=1)(x_i[None], x_j[None], tool).item()
    assert mixed > 1e-2
