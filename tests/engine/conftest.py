"""Fixtures of the engine tests: a hand-made Supervision with known flows and matches, and
the ``test`` preset's sizes as a TrainConfig and loss terms (:class:`Loss`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from tapkit.components.loss import LossTerm, Sampling, combined_sampling
from tapkit.engine.config import TrainConfig
from tapkit.engine.losses.terms import builtin_terms
from tapkit.types import Matches


@dataclass(frozen=True)
class Loss:
    """The built-in loss terms with per-term overrides (``loss.<term>`` nodes), as a run
    builds them: ``loss.terms`` for :class:`~tapkit.engine.module.TTOModule`,
    ``loss.sampling`` for :class:`~tapkit.engine.sampling.PairSampler`."""

    nodes: dict[str, dict[str, Any]] = field(default_factory=dict)

    def replace(self, **nodes: dict[str, Any]) -> Loss:
        """These overrides on top of this one's, term by term (``mask={"value": 1.0}``)."""
        merged = {name: dict(node) for name, node in self.nodes.items()}
        for name, node in nodes.items():
            merged[name] = {**merged.get(name, {}), **node}
        return Loss(merged)

    @property
    def terms(self) -> list[LossTerm]:
        return builtin_terms(**self.nodes)

    @property
    def sampling(self) -> Sampling:
        return combined_sampling(self.terms)


@dataclass
class FakePairFlow:
    flow: np.ndarray
    cycle_valid: np.ndarray
    occluded_reliable: np.ndarray
    chained: bool = False


@dataclass
class FakeSupervision:
    """A rigid scene translating by ``velocity`` px per frame, with a moving tool square.

    Flow(i, j) = (j - i) * velocity everywhere; the right-most ``invalid_columns`` columns are
    not cycle-consistent for |i - j| > 1; ``occluded_columns`` columns left of them are
    occluded-but-reliable. Matches exist for the pairs in ``match_counts`` (pair -> count),
    each exact (x + (j - i) * velocity).
    """

    num_frames: int = 6
    height: int = 24
    width: int = 32
    velocity: tuple[float, float] = (1.0, 0.5)
    invalid_columns: int = 4
    occluded_columns: int = 2
    max_interval: int | None = None
    match_counts: dict[tuple[int, int], int] = field(default_factory=dict)
    with_masks: bool = True
    flow_calls: int = 0

    def __post_init__(self) -> None:
        t, h, w = self.num_frames, self.height, self.width
        if self.with_masks:
            self.masks = np.zeros((t, h, w), dtype=bool)
            for k in range(t):
                x0 = 4 + k
                self.masks[k, 6:14, x0 : x0 + 6] = True
        else:
            self.masks = None
        self.components = {"flow": {"name": "fake"}}

    def flow_pairs(self) -> list[tuple[int, int]]:
        limit = self.max_interval or self.num_frames - 1
        return [
            (i, j)
            for i in range(self.num_frames)
            for j in range(self.num_frames)
            if i != j and abs(i - j) <= limit
        ]

    def has_flow(self, i: int, j: int) -> bool:
        return (i, j) in set(self.flow_pairs())

    def flow(self, i: int, j: int) -> FakePairFlow:
        self.flow_calls += 1
        flow = np.empty((self.height, self.width, 2), np.float32)
        flow[..., 0] = (j - i) * self.velocity[0]
        flow[..., 1] = (j - i) * self.velocity[1]
        cycle = np.ones((self.height, self.width), bool)
        occluded = np.zeros_like(cycle)
        if abs(i - j) > 1:
            cycle[:, self.width - self.invalid_columns :] = False
            lo = self.width - self.invalid_columns - self.occluded_columns
            cycle[:, lo : self.width - self.invalid_columns] = False
            occluded[:, lo : self.width - self.invalid_columns] = True
        return FakePairFlow(flow, cycle, occluded)

    def pair_stats(self) -> np.ndarray:
        stats = np.zeros((self.num_frames, self.num_frames), np.int64)
        for i, j in self.flow_pairs():
            valid_columns = self.width if abs(i - j) == 1 else self.width - self.invalid_columns
            stats[i, j] = valid_columns * self.height
        return stats

    def count_map(self, i: int) -> np.ndarray:
        count = np.zeros((self.height, self.width), np.float32)
        for a, b in self.flow_pairs():
            if a == i:
                pair = self.flow(a, b)
                count += pair.cycle_valid | pair.occluded_reliable
        return count

    def match_pairs(self) -> list[tuple[int, int]]:
        return list(self.match_counts)

    def matches(self, i: int, j: int) -> Matches:
        count = self.match_counts.get((i, j), 0)
        if count == 0:
            return Matches.empty()
        rng = np.random.default_rng(i * 100 + j)
        xy_i = rng.uniform([0, 0], [self.width - 1, self.height - 1], size=(count, 2))
        xy_j = xy_i + (j - i) * np.asarray(self.velocity)
        return Matches(xy_i, xy_j, np.full(count, 0.9))


def fake_frames(supervision: FakeSupervision) -> np.ndarray:
    """uint8 [T, H, W, 3]: a texture that translates with the supervision's velocity."""
    t, h, w = supervision.num_frames, supervision.height, supervision.width
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    frames = np.empty((t, h, w, 3), np.uint8)
    vx, vy = supervision.velocity
    for k in range(t):
        u, v = x - k * vx, y - k * vy
        frames[k, ..., 0] = (127 + 100 * np.sin(u * 0.5) * np.cos(v * 0.4)).astype(np.uint8)
        frames[k, ..., 1] = (127 + 100 * np.cos(u * 0.3 + v * 0.2)).astype(np.uint8)
        frames[k, ..., 2] = (127 + 100 * np.sin(v * 0.6)).astype(np.uint8)
        if supervision.masks is not None:
            frames[k][supervision.masks[k]] = (200, 200, 210)
    return frames


@pytest.fixture
def fake_supervision() -> FakeSupervision:
    return FakeSupervision(match_counts={(0, 3): 40, (3, 0): 3, (1, 4): 50, (2, 5): 0})


@pytest.fixture
def test_train() -> TrainConfig:
    """The ``test`` preset's sampling sizes."""
    return TrainConfig(
        steps=20, pairs_per_step=4, points_per_pair=32, start_interval=2,
        interval_growth=0.25, checkpoint_every=5, log_every=1, seed=7,
    )


@pytest.fixture
def test_loss() -> Loss:
    # A long-term weight, so the sampler draws match points (it draws none without one).
    return Loss({"long_term": {"value": 0.3, "start": 0.0, "end": 0.0, "match_fraction": 0.25},
                 "mask": {"form": "reference"}})


#: The ``test`` preset's network sizes (conf/preset/test.yaml).
TINY_REALNVP = {
    "name": "realnvp", "coupling_hidden": 32, "coupling_layers": 2, "pe_proj_dim": 32,
    "code_dim": 16, "code_hidden": 32, "affine_hidden": 32, "field_hidden": 32,
    "field_layers": 2,
}


@pytest.fixture(scope="session")
def tiny_scene():
    """A 6-frame 64x48 synthetic scene with exact ground truth and tool masks."""
    from tapkit.synthetic import SceneConfig, generate_scene

    return generate_scene(SceneConfig(seed=0, num_frames=6, width=64, height=48))


@dataclass
class Run:
    """What a run hands the tracker, built as :func:`tapkit.pipeline.run_pipeline` builds it."""

    tracker: Any
    inputs: Any  # tapkit.components.tracker.TrackInputs
    builder: Any  # tapkit.pipeline.components.ComponentBuilder (builder.record.ran)
    timer: Any  # tapkit.pipeline.components.StageTimer (timer.seconds)


@pytest.fixture
def make_run(host, tiny_scene, tmp_path):
    """``make_run(run_dir, clip=None, **overrides)``: the tracker and its TrackInputs for the
    tiny scene (or ``clip``) at the test preset's sizes, weight-free supervisors (dis, sift,
    files), built without Hydra (RunSettings, ComponentBuilder, prepare_inputs)."""
    from omegaconf import OmegaConf

    from tapkit.pipeline import RunSettings, prepare_inputs
    from tapkit.pipeline.components import ComponentBuilder, StageTimer
    from tapkit.types import Clip

    scene_clip = Clip(name=tiny_scene.name, frames=tiny_scene.frames,
                      masks=tiny_scene.tool_masks)

    def make(run_dir, clip=None, **overrides):
        clip = scene_clip if clip is None else clip
        cfg = OmegaConf.create({
            "seed": 0, "progress": False, "device": "cpu", "cache_dir": str(tmp_path / "cache"),
            "flow": {"name": "dis"}, "matcher": {"name": "sift"}, "mask": {"name": "files"},
            "deformation": TINY_REALNVP, "rigidity": {"name": "kmeans_arap"},
            "tracker": {"name": "tto"}, "preprocess": {},
            "trainer": {"accelerator": "cpu", "devices": 1, "precision": "32-true"},
            "train": {"steps": 10, "pairs_per_step": 4, "points_per_pair": 32,
                      "start_interval": 2, "interval_growth": 0.3, "checkpoint_every": 5,
                      "log_every": 2, "tool_point_share": 0.25},
            "render": {"samples_per_ray": 8},
            "loss": {"scene_flow": {"points": 8},
                     "mask": {"value": 1.0, "start": 0.0, "end": 0.2},
                     "rigidity": {"value": 1.0, "start": 0.0, "end": 0.2},
                     "long_term": {"value": 0.3}},
        })
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(
            [f"{k}={v}" for k, v in overrides.items()]))
        settings = RunSettings.from_config(cfg, host.registry, run_dir=run_dir)
        builder = ComponentBuilder(host.registry, settings.components, settings.loss_terms,
                                   device="cpu", clip_has_masks=clip.masks is not None)
        tracker = builder.build("tracker")
        timer = StageTimer()
        inputs = prepare_inputs(tracker, clip, settings, builder, timer)
        return Run(tracker=tracker, inputs=inputs, builder=builder, timer=timer)

    return make
