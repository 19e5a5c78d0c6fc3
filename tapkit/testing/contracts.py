"""The contract suite of each component kind."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tapkit.testing.images import textured_pair, translating_clip
from tapkit.types import Clip, Matches, Queries, Tracks


class _Contract:
    """Base: subclasses implement :meth:`make_component`."""

    def make_component(self) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError("implement make_component() in your test class")


class FlowContract(_Contract):
    """Contract of kind ``flow``: batched uint8 [B,H,W,3] pairs in, float32 [B,H,W,2] out."""

    def _pair(self, batch: int = 2):
        import torch

        a, b, _ = textured_pair()
        images_i = torch.from_numpy(np.stack([a] * batch))
        images_j = torch.from_numpy(np.stack([b] * batch))
        return images_i, images_j

    def test_shape_dtype_device(self) -> None:
        import torch

        flow = self.make_component()
        images_i, images_j = self._pair(2)
        out = flow(images_i, images_j)
        assert isinstance(out, torch.Tensor)
        assert out.shape == (2, 64, 80, 2)
        assert out.dtype == torch.float32
        assert out.device.type == flow.device.type
        assert torch.isfinite(out).all()

    def test_batch_equals_single(self) -> None:
        import torch

        flow = self.make_component()
        images_i, images_j = self._pair(2)
        batched = flow(images_i, images_j)
        single = flow(images_i[:1], images_j[:1])
        torch.testing.assert_close(batched[:1], single, atol=1e-3, rtol=1e-3)

    def test_odd_size(self) -> None:
        import torch

        flow = self.make_component()
        a, b, _ = textured_pair(height=61, width=77)
        out = flow(torch.from_numpy(a[None]), torch.from_numpy(b[None]))
        assert out.shape == (1, 61, 77, 2)

    def test_describe(self) -> None:
        info = self.make_component().describe()
        assert isinstance(info, dict) and info.get("name")


class MatcherContract(_Contract):
    """Contract of kind ``matcher``: two uint8 frames in, :class:`Matches` out (maybe empty)."""

    def test_types_and_bounds(self) -> None:
        matcher = self.make_component()
        a, b, _ = textured_pair(height=96, width=128)
        matches = matcher(a, b)
        assert isinstance(matches, Matches)
        assert matches.xy_i.dtype == np.float32 and matches.xy_i.shape[1:] == (2,)
        assert len(matches.xy_i) == len(matches.xy_j) == len(matches.score)
        if len(matches):
            assert (matches.score >= 0).all() and (matches.score <= 1).all()
            for xy in (matches.xy_i, matches.xy_j):
                assert (xy[:, 0] >= -0.5).all() and (xy[:, 0] <= 128 - 0.5).all()
                assert (xy[:, 1] >= -0.5).all() and (xy[:, 1] <= 96 - 0.5).all()

    def test_featureless_frames_do_not_fail(self) -> None:
        matcher = self.make_component()
        flat = np.full((64, 80, 3), 128, np.uint8)
        matches = matcher(flat, flat)
        assert isinstance(matches, Matches)
        assert len(matches) <= 64 * 80

    def test_describe(self) -> None:
        info = self.make_component().describe()
        assert isinstance(info, dict) and info.get("name")


class MaskContract(_Contract):
    """Contract of kind ``mask``: a clip in, bool [T,H,W] out."""

    def make_clip(self) -> Clip:
        """A small clip; override to give masks or content the provider needs."""
        rng = np.random.default_rng(0)
        frames = rng.integers(0, 255, (3, 48, 64, 3), dtype=np.uint8)
        masks = np.zeros((3, 48, 64), bool)
        masks[:, 10:30, 20:40] = True
        return Clip(name="contract", frames=frames, masks=masks)

    def test_shape_dtype(self) -> None:
        clip = self.make_clip()
        masks = self.make_component()(clip)
        assert isinstance(masks, np.ndarray)
        assert masks.dtype == bool
        assert masks.shape == clip.frames.shape[:3]

    def test_describe(self) -> None:
        info = self.make_component().describe()
        assert isinstance(info, dict) and info.get("name")


class DeformationContract(_Contract):
    """Contract of kind ``deformation``: an exact bijection and a bounded field.

    ``make_component`` must return a model built for :attr:`num_frames` frames.
    """

    num_frames = 5
    tolerance = 1e-5

    def _points(self):
        import torch

        generator = torch.Generator().manual_seed(0)
        x = torch.rand(2, 50, 3, generator=generator) * 2 - 1
        x[..., 2] = (x[..., 2] + 1)  # depth in [0, 2]
        frames = torch.tensor([0, self.num_frames - 1])
        return x, frames

    def test_round_trip(self) -> None:
        import torch

        model = self.make_component().double()
        x, frames = self._points()
        x = x.double()
        with torch.no_grad():
            back = model.from_canonical(model.to_canonical(x, frames), frames)
        assert (back - x).abs().max().item() < self.tolerance

    def test_field_ranges(self) -> None:
        import torch

        model = self.make_component()
        x, _ = self._points()
        rgb, sigma = model.canonical_field(x)
        assert rgb.shape == x.shape and sigma.shape == x.shape[:-1]
        assert (rgb >= 0).all() and (rgb <= 1).all() and (sigma >= 0).all()
        assert torch.isfinite(rgb).all()

    def test_gradients_reach_parameters(self) -> None:
        model = self.make_component()
        x, frames = self._points()
        out = model.from_canonical(model.to_canonical(x, frames), frames.flip(0))
        rgb, sigma = model.canonical_field(model.to_canonical(x, frames))
        (out.sum() + rgb.sum() + sigma.sum()).backward()
        grads = [p.grad for p in model.parameters() if p.requires_grad]
        assert any(g is not None and g.abs().sum() > 0 for g in grads)


class RigidityContract(_Contract):
    """Contract of kind ``rigidity``: zero for rigid motion, positive and differentiable
    otherwise."""

    def _points(self, rigid: bool):
        import torch

        generator = torch.Generator().manual_seed(0)
        x_i = torch.rand(2, 40, 3, generator=generator)
        angle = torch.tensor(0.3)
        rotation = torch.tensor(
            [[angle.cos(), -angle.sin(), 0.0], [angle.sin(), angle.cos(), 0.0], [0.0, 0.0, 1.0]]
        )
        x_j = x_i @ rotation.T + 0.1
        if not rigid:
            x_j = x_j + 0.2 * torch.rand(2, 40, 3, generator=generator)
        tool = torch.ones(2, 40, dtype=torch.bool)
        return x_i, x_j, tool

    def test_scalar_and_nonnegative(self) -> None:
        prior = self.make_component()
        x_i, x_j, tool = self._points(rigid=False)
        loss = prior(x_i, x_j, tool)
        assert loss.ndim == 0 and loss.item() >= 0

    def test_translation_costs_nothing(self) -> None:
        prior = self.make_component()
        x_i, _, tool = self._points(rigid=True)
        loss = prior(x_i, x_i + 0.25, tool)
        assert abs(loss.item()) < 1e-5

    def test_no_tool_points_is_zero_not_nan(self) -> None:
        prior = self.make_component()
        x_i, x_j, tool = self._points(rigid=False)
        loss = prior(x_i, x_j, tool & False)
        assert loss.ndim == 0 and loss.item() == 0.0

    def test_gradient_when_differentiable(self) -> None:
        prior = self.make_component()
        if not prior.describe().get("differentiable", True):
            return
        x_i, x_j, tool = self._points(rigid=False)
        x_j.requires_grad_(True)
        prior(x_i, x_j, tool).backward()
        assert x_j.grad is not None and x_j.grad.abs().sum() > 0


class TrackerContract(_Contract):
    """Contract of kind ``tracker``: ``track(inputs, queries) -> Tracks`` (tapkit/types.py).

    On a short clip of a texture sliding :attr:`shift` px per frame: the tracks are float32
    ``[N, T, 2]`` with bool ``occluded`` and float32 ``occlusion_score`` ``[N, T]``; at its
    query frame each track is its query point; queries anywhere in the frame, its border
    included, are tracked; positions may leave the frame, and where a point is out of view it
    is marked occluded.

    ``make_component`` returns the tracker. It gets the
    :class:`~tapkit.components.tracker.TrackInputs` of :meth:`make_inputs`: the clip and what
    the tracker asks for (its ``uses`` and ``needs_supervision``), built as a run builds them
    from the config nodes :attr:`components` names (plus the plugin modules in
    :attr:`plugins`), on the CPU. Override :meth:`make_inputs` for a tracker that needs a
    fuller configuration.
    """

    num_frames = 6
    height = 48
    width = 64
    shift = (3.0, 0.0)  # px per frame, (dx, dy)
    #: Config nodes of the components the tracker may use (the run's ``<kind>`` nodes).
    components: dict[str, dict[str, Any]] = {
        "flow": {"name": "dis"},
        "matcher": {"name": "none"},
        "mask": {"name": "none"},
    }
    #: Extra plugin modules whose components :attr:`components` names.
    plugins: tuple[str, ...] = ()
    #: Largest distance (px) allowed between a track and its query point at the query frame.
    query_tolerance = 1e-3

    def make_clip(self) -> Clip:
        frames, _ = translating_clip(self.num_frames, self.height, self.width, self.shift)
        return Clip(name="contract", frames=frames)

    def make_inputs(self, tracker: Any, clip: Clip, folder: Path) -> Any:
        """What the run hands ``tracker``; ``folder`` is a fresh temporary folder."""
        from omegaconf import OmegaConf

        from tapkit.pipeline import RunSettings, prepare_inputs
        from tapkit.pipeline.components import ComponentBuilder, StageTimer
        from tapkit.plugins import create_host

        cfg = OmegaConf.create({**self.components, "progress": False, "seed": 0,
                                "device": "cpu", "cache_dir": str(folder / "cache")})
        registry = create_host(autoload=False, extra=self.plugins).registry
        settings = RunSettings.from_config(cfg, registry, run_dir=folder / "run")
        builder = ComponentBuilder(registry, settings.components, settings.loss_terms,
                                   device="cpu", clip_has_masks=clip.masks is not None)
        return prepare_inputs(tracker, clip, settings, builder, StageTimer())

    def _track(self, folder: Path, queries: Queries) -> Tracks:
        clip = self.make_clip()
        tracker = self.make_component()
        tracks = tracker.track(self.make_inputs(tracker, clip, folder), queries)
        assert isinstance(tracks, Tracks)
        return tracks

    def _queries(self) -> Queries:
        last = self.num_frames - 1
        return Queries(
            t=[0, last // 2, last, 0],
            xy=[[20.0, 20.0], [32.5, 24.0], [30.0, 12.25], [40.0, 30.0]],
        )

    def test_shapes_and_dtypes(self, tmp_path) -> None:
        queries = self._queries()
        tracks = self._track(tmp_path, queries)
        n, t = len(queries), self.num_frames
        assert tracks.xy.shape == (n, t, 2) and tracks.xy.dtype == np.float32
        assert tracks.occluded.shape == (n, t) and tracks.occluded.dtype == bool
        assert tracks.occlusion_score.shape == (n, t)
        assert tracks.occlusion_score.dtype == np.float32
        assert np.isfinite(tracks.xy).all() and np.isfinite(tracks.occlusion_score).all()

    def test_query_frame_returns_the_query_point(self, tmp_path) -> None:
        queries = self._queries()
        tracks = self._track(tmp_path, queries)
        at_query = tracks.xy[np.arange(len(queries)), queries.t]
        assert np.abs(at_query - queries.xy).max() <= self.query_tolerance

    def test_queries_on_the_frame_border(self, tmp_path) -> None:
        # The frame spans [-0.5, W - 0.5] x [-0.5, H - 0.5] (docs/formats.md, Coordinates).
        right, bottom = self.width - 0.5, self.height - 0.5
        queries = Queries(
            t=[0, 0, self.num_frames - 1, self.num_frames - 1],
            xy=[[-0.5, -0.5], [right, bottom], [right, -0.5], [-0.5, bottom]],
        )
        tracks = self._track(tmp_path, queries)
        assert tracks.xy.shape == (4, self.num_frames, 2)
        at_query = tracks.xy[np.arange(4), queries.t]
        assert np.abs(at_query - queries.xy).max() <= self.query_tolerance

    def test_points_out_of_view_are_occluded(self, tmp_path) -> None:
        """Tracks may leave the frame (positions are kept); out of view means occluded."""
        dx = self.shift[0]
        last = self.num_frames - 1
        # One point carried out through the right border, one (tracked back in time) through
        # the left border; a third stays well inside.
        queries = Queries(t=[0, last, 0], xy=[[self.width - 4.0, 24.0], [3.0, 20.0], [16.0, 24.0]])
        tracks = self._track(tmp_path, queries)
        frames = np.arange(self.num_frames)
        true_x = queries.xy[:, :1] + (frames[None] - queries.t[:, None]) * dx
        margin = abs(dx)  # clearly out of view, whatever the tracker's sub-pixel error
        out_of_view = (true_x < -0.5 - margin) | (true_x > self.width - 0.5 + margin)
        assert out_of_view.any()
        assert tracks.occluded[out_of_view].all()
        assert np.isfinite(tracks.xy).all()

    def test_describe(self) -> None:
        info = self.make_component().describe()
        assert isinstance(info, dict) and info.get("name")


class LossTermContract(_Contract):
    """Contract of kind ``loss``: a term computes a finite scalar from a step's
    :class:`~tapkit.components.loss.TermInputs`, attached to the model's graph, with a weight
    schedule within ``[0, value]`` and a valid :class:`~tapkit.components.loss.Sampling`.

    ``make_component`` returns the term (``MyTerm(MyTermConfig(value=1.0))``). The inputs are
    the forward pass of a small Real-NVP model on a random batch of 2 pairs x 16 points of a
    24 x 32 clip with tool masks and match points, with the K-means ARAP rigidity prior, so
    every term applies; override :meth:`make_inputs` for a term that needs more.
    """

    num_frames = 4
    height = 24
    width = 32

    def make_inputs(self) -> Any:
        """The step the term is computed on."""
        import torch

        from tapkit.components.loss import TermInputs
        from tapkit.engine.batch import PairBatch
        from tapkit.engine.config import RenderConfig
        from tapkit.engine.forward import forward_pairs
        from tapkit.engine.losses import tool_distance_field
        from tapkit.models.config import KMeansARAPConfig, RealNVPConfig
        from tapkit.models.realnvp import RealNVPDeformation
        from tapkit.models.rigidity import KMeansARAP

        g = torch.Generator().manual_seed(0)
        torch.manual_seed(0)
        b, n, h, w = 2, 16, self.height, self.width
        scale = torch.tensor([w - 1.0, h - 1.0])
        masks = torch.zeros((b, h, w), dtype=torch.bool)
        masks[:, 6:14, 8:20] = True
        batch = PairBatch(
            frames_i=torch.tensor([1, 2]), frames_j=torch.tensor([2, 0]),
            xy_i=torch.rand(b, n, 2, generator=g) * scale,
            xy_j=torch.rand(b, n, 2, generator=g) * scale,
            rgb_i=torch.rand(b, n, 3, generator=g),
            weight=torch.ones(b, n), flow_valid=torch.ones(b, n, dtype=torch.bool),
            is_match=torch.arange(n).expand(b, n) >= n - 4,
            tool_i=(torch.rand(b, n, generator=g) > 0.5).float(),
            tool_field_j=torch.stack([tool_distance_field(m) for m in masks]),
            height=h, width=w,
        )
        render = RenderConfig(samples_per_ray=4)
        model = RealNVPDeformation(RealNVPConfig().sized("test"), num_frames=self.num_frames)
        outputs = forward_pairs(model, batch, render, stratified=False)
        return TermInputs(batch=batch, outputs=outputs, model=model,
                          rigidity=KMeansARAP(KMeansARAPConfig()), render=render)

    def test_scalar_finite_with_graph(self) -> None:
        import torch

        term = self.make_component()
        inputs = self.make_inputs()
        assert term.applies(inputs), "override make_inputs() with what the term needs"
        value = term(inputs)
        assert isinstance(value, torch.Tensor) and value.ndim == 0
        assert bool(torch.isfinite(value))
        assert value.requires_grad, "the term must carry gradient to the model"

    def test_weight_schedule(self) -> None:
        term = self.make_component()
        value = float(term.config.value)
        total = 1000
        weights = [term.weight(step, total) for step in range(0, total + 1, 50)]
        assert all(isinstance(w, float) for w in weights)
        assert all(min(0.0, value) <= w <= max(0.0, value) for w in weights)
        assert weights[-1] == value  # every schedule reaches its value by the last step
        assert value != 0.0 or not term.enabled()  # a term of weight 0 is never computed

    def test_sampling_and_describe(self) -> None:
        from tapkit.components.loss import TOOL_FIELDS, Sampling

        term = self.make_component()
        need = term.sampling()
        assert isinstance(need, Sampling)
        assert 0.0 <= need.match_fraction <= 1.0
        assert need.tool_field in (None, *TOOL_FIELDS)
        info = term.describe()
        assert isinstance(info, dict) and info.get("name") == term.name
