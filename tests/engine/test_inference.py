"""track_points: an identity model keeps every track at its query, and
the occlusion score follows a hand-built scene with a moving occluder."""

from __future__ import annotations

import pytest
import torch

from tapkit.components.deformation import DeformationModel
from tapkit.engine import render as R
from tapkit.engine.config import RenderConfig
from tapkit.engine.inference import occlusion_epsilon, track_points
from tapkit.models.config import RealNVPConfig
from tapkit.models.realnvp import RealNVPDeformation

torch.set_num_threads(2)

H, W = 21, 41  # x_n = x / 20 - 1, y_n = y / 10 - 1


def identity_model(num_frames: int = 4) -> RealNVPDeformation:
    torch.manual_seed(0)
    config = RealNVPConfig(
        coupling_hidden=16, pe_proj_dim=16, code_dim=8, code_hidden=16, field_hidden=16,
        affine_hidden=16,
    )
    model = RealNVPDeformation(config, num_frames=num_frames)
    with torch.no_grad():
        for c in model.bijection.couplings:
            c.st_out.weight.zero_()
            c.st_out.bias.zero_()
        model.bijection.affine.layers[-1].weight.zero_()
        model.bijection.affine.layers[-1].bias.zero_()
    return model


class SlabScene(DeformationModel):
    """A hand-built scene in normalised coordinates.

    A background surface fills z >= 1.4. An occluder, a slab at z in [0.4, 0.6] over canonical
    x in [0.3, 0.7], belongs to the near layer (z < 1), which frame t shifts by ``shift[t]``
    in x: to_canonical(x, t) = x + shift[t] for z < 1, identity behind. Exactly invertible,
    since z is unchanged.
    """

    def __init__(self, shift: list[float]) -> None:
        super().__init__(type("C", (), {"name": "slabs"})(), len(shift))
        self.register_buffer("shift", torch.tensor(shift))

    def _move(self, x, frames, sign):
        near = (x[..., 2] < 1.0).to(x.dtype)
        dx = sign * self.shift[frames][:, None] * near
        return torch.stack([x[..., 0] + dx, x[..., 1], x[..., 2]], -1)

    def to_canonical(self, x, frames):
        return self._move(x, frames, 1.0)

    def from_canonical(self, x, frames):
        return self._move(x, frames, -1.0)

    def canonical_field(self, x):
        background = x[..., 2] >= 1.4
        slab = (x[..., 2] >= 0.4) & (x[..., 2] <= 0.6) & (x[..., 0] >= 0.3) & (x[..., 0] <= 0.7)
        sigma = 50.0 * (background | slab).to(x.dtype)
        return torch.full_like(x, 0.5), sigma


RENDER = RenderConfig(samples_per_ray=21)  # depths 0, 0.1, ..., 2


class TestIdentity:
    @pytest.mark.parametrize("max_weight", [True, False])
    def test_tracks_stay_at_the_query(self, max_weight):
        model = identity_model()
        render = RenderConfig(samples_per_ray=8, max_weight_inference=max_weight,
                              renormalize=True)
        g = torch.Generator().manual_seed(0)
        query = torch.rand(7, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])
        t = torch.tensor([0, 1, 2, 3, 0, 1, 2])
        xy, score = track_points(model, query, t, 4, H, W, render, batch_size=3)
        assert xy.shape == (7, 4, 2) and score.shape == (7, 4)
        assert xy.dtype == torch.float32 and score.dtype == torch.float32
        torch.testing.assert_close(xy, query[:, None].expand(7, 4, 2), rtol=0, atol=1e-3)
        # The query frame is exactly the query.
        assert torch.equal(xy[torch.arange(7), t], query)
        assert torch.isfinite(score).all() and (score >= 0).all() and (score <= 1).all()

    def test_chunking_does_not_change_results(self):
        model = identity_model()
        with torch.no_grad():  # some non-identity motion
            model.bijection.couplings[0].st_out.bias.fill_(0.1)
        query = torch.tensor([[3.0, 4.0], [20.0, 10.0], [35.0, 2.0]])
        t = torch.tensor([0, 2, 3])
        render = RenderConfig(samples_per_ray=8)
        a = track_points(model, query, t, 4, H, W, render, batch_size=256)
        b = track_points(model, query, t, 4, H, W, render, batch_size=1, samples_per_chunk=10)
        torch.testing.assert_close(a[0], b[0])
        torch.testing.assert_close(a[1], b[1])

    def test_no_gradient_and_threshold_checked(self):
        model = identity_model()
        xy, score = track_points(model, torch.tensor([[1.0, 1.0]]), torch.tensor([0]), 2, H, W,
                                 RenderConfig(samples_per_ray=4))
        assert not xy.requires_grad and not score.requires_grad
        with pytest.raises(ValueError, match="occlusion_threshold"):
            track_points(model, torch.tensor([[1.0, 1.0]]), torch.tensor([0]), 2, H, W,
                         RenderConfig(samples_per_ray=4), occlusion_threshold=0.0)


class TestOcclusion:
    def test_a_point_hidden_by_the_moving_occluder(self):
        # Frame 1 shifts the near layer by +0.8: the canonical slab [0.3, 0.7] shows at local
        # x in [-0.5, -0.1]. Frame 0 shows it at [0.3, 0.7].
        scene = SlabScene([0.0, 0.8])
        to_px = lambda xn: (xn + 1) * 20  # noqa: E731
        query = torch.tensor([[to_px(-0.3), 10.0], [to_px(-0.9), 10.0], [to_px(0.5), 10.0]])
        t = torch.zeros(3, dtype=torch.long)
        xy, score = track_points(scene, query, t, 2, H, W, RENDER)
        # Background points keep their position; the slab point (query 2, on the occluder
        # in frame 0) moves with the near layer, -0.8 in x_n = -16 px.
        torch.testing.assert_close(xy[:2, 1], query[:2], rtol=0, atol=1e-4)
        torch.testing.assert_close(xy[2, 1], query[2] - torch.tensor([16.0, 0.0]), rtol=0,
                                   atol=1e-4)
        # Frame 0: nothing in front of any of them.
        assert (score[:, 0] < 1e-3).all()
        # Frame 1: query 0 is behind the slab (score ~ 1 > 0.99), query 1 is not, and the
        # slab point itself is the front surface.
        assert score[0, 1] > 0.99
        assert score[1, 1] < 1e-3
        assert score[2, 1] < 1e-3

    def test_each_point_has_its_own_ray(self):
        # The occlusion ray of every query is composited along its own K samples: a hidden
        # point scores the same wherever it sits in the batch, alone or after others (a bug
        # once composited the n rays of a chunk as one long ray, so every point after the
        # first saw the first one's surface in front of it and scored 0).
        scene = SlabScene([0.0, 0.8])
        to_px = lambda xn: (xn + 1) * 20  # noqa: E731
        visible = [[to_px(-0.9), 10.0], [to_px(0.9), 5.0], [to_px(0.95), 15.0]]
        hidden = [to_px(-0.3), 10.0]
        query = torch.tensor([*visible, hidden])
        t = torch.zeros(4, dtype=torch.long)
        _, score = track_points(scene, query, t, 2, H, W, RENDER)
        assert score[3, 1] > 0.99 and (score[:3, 1] < 1e-3).all()
        for row in range(4):
            _, alone = track_points(scene, query[row : row + 1], t[:1], 2, H, W, RENDER)
            torch.testing.assert_close(score[row], alone[0])

    def test_epsilon_margin(self):
        # The reference's eps = 1.1 * range / K; RenderConfig gives 0.06875 for K = 32.
        assert occlusion_epsilon(RenderConfig()) == pytest.approx(1.1 * 2 / 32)
        # A thin veil (alpha 0.39 at the sample z = 1.3) in front of the surface at 1.4: it
        # counts when 1.3 < z_j - eps, not when eps reaches past it.
        scene = VeilScene()
        query = torch.tensor([[10.0, 10.0]])
        # eps 0.06875 (the K = 32 value) puts the cut at 1.33: the veil's sample at 1.3 is in
        # front of it. (With K = 21 the rule's own eps, 0.105, would cut at 1.295.)
        narrow = RenderConfig(samples_per_ray=21, occlusion_epsilon=1.1 * 2 / 32)
        _, score = track_points(scene, query, torch.tensor([0]), 2, H, W, narrow)
        alpha = 1 - torch.exp(torch.tensor(-0.5))
        torch.testing.assert_close(score, alpha.expand(1, 2))
        wide = RenderConfig(samples_per_ray=21, occlusion_epsilon=0.15)
        _, score = track_points(scene, query, torch.tensor([0]), 2, H, W, wide)
        assert (score == 0).all()


class VeilScene(DeformationModel):
    """Static: a veil of density 0.5 around z = 1.3 in front of a surface at z >= 1.4."""

    def __init__(self) -> None:
        super().__init__(type("C", (), {"name": "veil"})(), 2)

    def to_canonical(self, x, frames):
        return x.clone()

    def from_canonical(self, x, frames):
        return x.clone()

    def canonical_field(self, x):
        z = x[..., 2]
        veil = (z > 1.25) & (z < 1.35)
        sigma = torch.where(z >= 1.4, 50.0, torch.where(veil, 0.5, 0.0))
        return torch.full_like(x, 0.5), sigma


def test_max_weight_sample_is_the_first_dense_one():
    # A sanity check of the hand-built scene itself: the background ray's weights peak at
    # z = 1.4 (density 50: alpha ~ 1).
    scene = SlabScene([0.0])
    depths = R.nominal_depths(21, 0.0, 2.0)
    ray = R.lift(torch.tensor([[10.0, 10.0]]), depths[None], H, W)
    _, sigma = scene.canonical_field(scene.to_canonical(ray, torch.tensor([0])))
    w = R.compositing_weights(1 - torch.exp(-sigma))
    assert depths[w[0].argmax()].item() == pytest.approx(1.4)


class TestLayeredLift:
    """``query_layer``: a tissue query whose ray crosses the near (tool) layer in front of it
    is lifted from behind the split, so it keeps the background's motion."""

    def test_tissue_query_under_the_near_layer_stays_with_the_background(self):
        scene = SlabScene([0.0, 0.8])
        to_px = lambda xn: (xn + 1) * 20  # noqa: E731
        # In frame 0 the slab covers x_n in [0.3, 0.7]: a pixel at 0.5 sees the slab first.
        query = torch.tensor([[to_px(0.5), 10.0], [to_px(0.5), 10.0], [to_px(-0.9), 10.0]])
        t = torch.zeros(3, dtype=torch.long)
        plain, _ = track_points(scene, query, t, 2, H, W, RENDER)
        layer = torch.tensor([-1, 1, 1])  # tissue, tool, a "tool" query with no near surface
        xy, score = track_points(scene, query, t, 2, H, W, RENDER, query_layer=layer,
                                 layer_split=1.0)
        # Unrestricted, the pixel follows the slab (-16 px); as tissue it stays where it is.
        torch.testing.assert_close(plain[0, 1], query[0] - torch.tensor([16.0, 0.0]),
                                   rtol=0, atol=1e-4)
        torch.testing.assert_close(xy[0, 1], query[0], rtol=0, atol=1e-4)
        # As a tool it moves with the slab, as before.
        torch.testing.assert_close(xy[1, 1], plain[1, 1], rtol=0, atol=1e-4)
        # A tool query where the near layer is empty still gets a near-layer point (the
        # layer's first sample): it moves with the near layer's deformation, -16 px.
        torch.testing.assert_close(xy[2, 1], query[2] - torch.tensor([16.0, 0.0]), rtol=0,
                                   atol=1e-4)
        # Only a point's own layer can hide it: the slab over the tissue point in frame 0
        # does not (the tool masks do that, tracker.mask_occlusion), while without layers
        # the same point lifted behind the slab would score ~1 there.
        assert (score[0] < 1e-3).all()
        _, behind = track_points(scene, torch.tensor([[to_px(-0.3), 10.0]]), t[:1], 2, H, W,
                                 RENDER)
        assert behind[0, 1] > 0.99  # (the same test, unlayered: hidden by the moved slab)

    def test_zero_layer_is_the_plain_lift_and_bad_input(self):
        scene = SlabScene([0.0, 0.8])
        query = torch.tensor([[30.0, 10.0], [5.0, 3.0]])
        t = torch.zeros(2, dtype=torch.long)
        plain = track_points(scene, query, t, 2, H, W, RENDER)
        same = track_points(scene, query, t, 2, H, W, RENDER, query_layer=torch.zeros(2),
                            layer_split=1.0)
        torch.testing.assert_close(plain, same)
        with pytest.raises(ValueError, match="layer_split"):
            track_points(scene, query, t, 2, H, W, RENDER, query_layer=torch.zeros(2))
        with pytest.raises(ValueError, match="entries"):
            track_points(scene, query, t, 2, H, W, RENDER, query_layer=torch.zeros(3),
                         layer_split=1.0)
