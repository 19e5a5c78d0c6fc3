"""Long clips (issue 17): training steps and the pair-interval curriculum as a function of the
clip's length (explicit values honoured), their validation, and inference that streams in
chunks with exactly the output of one big chunk."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from tapkit.config import conf_dir, register_configs
from tapkit.engine.config import RenderConfig, TrainConfig
from tapkit.engine.fit import longest_flow_interval, resolve_train
from tapkit.engine.inference import track_points
from tapkit.engine.schedule import max_interval
from tapkit.errors import ConfigError
from tapkit.models.config import RealNVPConfig
from tapkit.models.realnvp import RealNVPDeformation
from tapkit.validate import validate_run


class FakeSupervision:
    """What resolve_train reads: the frame count and the flow pairs (up to ``max_interval``)."""

    def __init__(self, num_frames: int, max_interval: int) -> None:
        self.num_frames, self.max_interval = num_frames, max_interval

    def flow_pairs(self) -> list[tuple[int, int]]:
        t = self.num_frames
        return [(i, j) for i in range(t) for j in range(t)
                if i != j and abs(i - j) <= self.max_interval]


AUTO = TrainConfig(steps=None, steps_per_frame=15, start_interval=8, interval_growth=None)


class TestStepsRule:
    def test_the_demo_keeps_its_600_steps_and_curriculum(self):
        resolved = AUTO.resolved(40, 39)
        assert (resolved.steps, resolved.interval_growth) == (600, 0.055)
        # 39 frames apart from step 564 on, as the preset's explicit 0.055 did.
        assert max_interval(563, 8, resolved.interval_growth, 40) == 38
        assert max_interval(564, 8, resolved.interval_growth, 40) == 39

    @pytest.mark.parametrize("frames", [100, 200, 500])
    def test_steps_grow_linearly_and_the_curriculum_reaches_the_window_near_the_end(self, frames):
        resolved = AUTO.resolved(frames, 32)
        assert resolved.steps == 15 * frames
        reached = next(s for s in range(resolved.steps + 1)
                       if max_interval(s, 8, resolved.interval_growth, frames) >= 32)
        assert 0.85 * resolved.steps <= reached <= resolved.steps

    def test_explicit_values_are_honoured(self):
        explicit = TrainConfig(steps=800, start_interval=8, interval_growth=0.04)
        assert explicit.resolved(200, 32) == explicit
        steps_only = TrainConfig(steps=800, start_interval=8, interval_growth=None)
        assert steps_only.resolved(40, 39).steps == 800
        assert steps_only.resolved(40, 39).interval_growth == pytest.approx(31 / (0.94 * 800),
                                                                           rel=0.05)
        growth_only = TrainConfig(steps=None, steps_per_frame=10, interval_growth=0.1)
        assert growth_only.resolved(30, 29).steps == 300
        assert growth_only.resolved(30, 29).interval_growth == 0.1

    def test_a_curriculum_that_starts_at_the_longest_interval_does_not_grow(self):
        assert AUTO.resolved(6, 5).interval_growth == 0.0
        assert AUTO.resolved(6, 5).steps == 90

    def test_resolve_train_reads_the_longest_interval_and_says_what_it_chose(self):
        supervision = FakeSupervision(num_frames=10, max_interval=4)
        assert longest_flow_interval(supervision) == 4
        train, record = resolve_train(AUTO, supervision)
        assert train.steps == 150 and record["steps"] == 150
        assert record["longest_interval"] == 4 and record["start_interval"] == 8
        assert record["interval_growth"] == 0.0
        assert "15 x 10 frames" in record["steps_rule"]
        _, record = resolve_train(TrainConfig(), supervision)
        assert record["steps_rule"] == "explicit" and record["interval_rule"] == "explicit"


def test_a_run_trains_the_derived_steps_and_records_them(make_run, tiny_scene, tmp_path):
    run = make_run(tmp_path / "run", **{"train.steps": "null", "train.steps_per_frame": 2,
                                        "train.interval_growth": "null"})
    from tapkit.types import Queries

    queries = Queries(t=np.zeros(3, np.int64), xy=np.array([[10.0, 10], [30, 20], [50, 30]]),
                      group=np.zeros(3, np.int64))
    tracks = run.tracker.track(run.inputs, queries)
    frames = tiny_scene.num_frames
    assert run.tracker.trained_steps == 2 * frames
    schedule = run.inputs.runtime["train_schedule"]
    assert schedule["steps"] == 2 * frames and schedule["longest_interval"] == frames - 1
    assert run.inputs.runtime["supervision"]["flow_pairs"] == frames * (frames - 1)
    assert tracks.xy.shape == (3, frames, 2)


@pytest.fixture
def check(host):
    register_configs(host)
    GlobalHydra.instance().clear()
    base = ["+method=surgmotion", "flow=dis", "matcher=sift", "mask=files"]
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        yield lambda *overrides: validate_run(compose("config", overrides=[*base, *overrides]),
                                              host.registry)
    GlobalHydra.instance().clear()


@pytest.mark.parametrize(("override", "allowed"), [
    ("train.steps_per_frame=0", "> 0"), ("train.steps_per_frame=-2", "> 0"),
    ("train.interval_reach=0", "(0, 1]"), ("train.interval_reach=1.5", "(0, 1]"),
    ("train.interval_growth=-1", ">= 0"), ("train.steps=0", ">= 1"),
    ("preprocess.schedule=sometimes", "auto, all, window"),
    ("preprocess.all_pairs_max_frames=0", ">= 1"),
    ("preprocess.match_budget_per_frame=0", "> 0"),
    ("preprocess.match_max_interval=0", ">= 1"),
])
def test_bad_length_rules_are_a_config_error_naming_the_key(check, override, allowed):
    key = override.partition("=")[0]
    with pytest.raises(ConfigError) as caught:
        check(override)
    assert key in str(caught.value) and allowed in str(caught.value), str(caught.value)


def test_the_fast_preset_derives_steps_and_the_null_rules_pass(check):
    check()  # preset=fast: steps null, interval_growth null, match_budget_per_frame 7.5
    check("train.steps=800", "train.interval_growth=0.04", "preprocess.schedule=all")


# Inference ---------------------------------------------------------------------------------


def random_model(num_frames: int) -> RealNVPDeformation:
    torch.manual_seed(3)
    config = RealNVPConfig(coupling_hidden=16, pe_proj_dim=16, code_dim=8, code_hidden=16,
                           field_hidden=16, affine_hidden=16)
    return RealNVPDeformation(config, num_frames=num_frames).eval()


@pytest.mark.parametrize("layered", [False, True])
def test_streamed_inference_equals_one_chunk(layered):
    """Small chunks (one target frame and two queries per network call) give the tracks of
    one chunk of everything: memory is bounded by the chunk, not by T, for the same result.

    Not bit for bit: a GEMM's rounding depends on its row count on this CPU (oneDNN / MKL
    block the rows), so the same point differs by ~3e-6 px between batch shapes (measured);
    1e-4 px is far below anything a track or a metric can see."""
    frames, height, width = 12, 24, 32
    model = random_model(frames)
    render = RenderConfig(samples_per_ray=6)
    generator = torch.Generator().manual_seed(0)
    n = 7
    xy = torch.rand(n, 2, generator=generator) * torch.tensor([width - 1.0, height - 1.0])
    t = torch.randint(frames, (n,), generator=generator)
    layer = torch.tensor([1, -1, 1, 0, -1, 1, -1]) if layered else None
    kwargs = {"query_layer": layer, "layer_split": 1.0 if layered else None}
    whole = track_points(model, xy, t, frames, height, width, render, batch_size=n,
                         samples_per_chunk=1 << 20, **kwargs)
    # samples_per_chunk=1 -> one target frame per network call; batch_size=2 -> 4 chunks.
    streamed = track_points(model, xy, t, frames, height, width, render, batch_size=2,
                            samples_per_chunk=1, **kwargs)
    for a, b in zip(whole, streamed):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
    # The query frames are stated exactly, whatever the chunking.
    rows = torch.arange(n)
    assert torch.equal(streamed[0][rows, t], xy) and torch.equal(whole[0][rows, t], xy)
    assert whole[0].shape == (n, frames, 2) and whole[1].shape == (n, frames)
