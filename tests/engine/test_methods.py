"""The TTO methods, presets and experiments compose as documented, command-line choices win,
the ablation grid is six distinct runs, and each method runs end to end at the test preset."""

from __future__ import annotations

import importlib.util
import json

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from tapkit.config import conf_dir, register_configs

WEIGHT_FREE = ["flow=dis", "matcher=sift", "mask=files"]
ABLATION_ROWS = ("none", "mask", "mask_arap", "mask_lt", "arap_lt", "all")


@pytest.fixture
def composer(host):
    register_configs(host)
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        yield lambda overrides, **kw: compose("config", overrides=overrides, **kw)
    GlobalHydra.instance().clear()


def _weights(cfg) -> tuple[float, float, float]:
    return (cfg.loss.mask.value, cfg.loss.rigidity.value, cfg.loss.long_term.value)


def test_omnimotion(composer):
    cfg = composer(["+method=omnimotion"])
    assert cfg.tracker.name == "tto"
    assert (cfg.mask.name, cfg.matcher.name, cfg.rigidity.name) == ("none", "none", "none")
    assert _weights(cfg) == (0.0, 0.0, 0.0)
    assert cfg.deformation.name == "realnvp"
    assert cfg.get("deformation").get("affine_layers", 2) == 2  # OmniMotion's intended 2


def test_surgmotion_with_command_line_choices(composer):
    cfg = composer(["+method=surgmotion", *WEIGHT_FREE])
    assert (cfg.flow.name, cfg.matcher.name, cfg.mask.name) == ("dis", "sift", "files")
    assert (cfg.tracker.name, cfg.rigidity.name, cfg.deformation.name) == (
        "tto", "kmeans_arap", "realnvp")
    # The mask and ARAP terms are in normalised image units, weighted to match pixel flow
    # (docs/methods.md "Tool supervision"); long-term is in pixels at the paper's 0.3.
    assert _weights(cfg) == (100.0, 100.0, 0.3)
    # tapkit's defaults, not the released code's.
    assert cfg.loss.mask.form == "distance" and cfg.loss.flow.validity == "and"
    assert cfg.loss.flow_grad.validity == "and"
    assert cfg.rigidity.differentiable is True and cfg.rigidity.form == "distance"
    # The tool terms are on well before the reference's 20 % of the run.
    assert cfg.loss.mask.end <= 0.1 and cfg.loss.rigidity.end <= 0.1
    # Tool and tissue depth layers, in training and at inference.
    assert cfg.loss.layers.value > 0 and cfg.render.layered_correspondence is True
    assert cfg.tracker.layered_lift is True and cfg.tracker.mask_occlusion == "tissue"
    # tapkit's tool-motion term, from 30 % of the run, with a deeper depth/time affine.
    assert cfg.loss.tool_motion.value == 1.0 and cfg.loss.tool_motion.start == 0.3
    assert cfg.deformation.affine_layers == 3
    # Other overrides win over the method too.
    cfg = composer(["+method=surgmotion", *WEIGHT_FREE, "loss.mask.value=3", "rigidity=none"])
    assert cfg.loss.mask.value == 3 and cfg.rigidity.name == "none"


@pytest.mark.skipif(
    not all(importlib.util.find_spec(m) for m in ("tapkit_raft", "tapkit_loftr", "tapkit_sam")),
    reason="the first-party raft / loftr / sam plugins are not all installed",
)
def test_surgmotion_paper_components(composer):
    cfg = composer(["+method=surgmotion"])
    assert (cfg.flow.name, cfg.matcher.name, cfg.mask.name) == ("raft", "loftr", "sam")


def test_presets(composer, host):
    def deformation(cfg):  # the widths the run builds with: the preset's `size` fills them
        return host.registry.config_of("deformation", cfg.deformation, size=cfg.get("size"))

    paper = composer(["+method=surgmotion", *WEIGHT_FREE, "preset=paper"])
    assert (paper.train.steps, paper.train.pairs_per_step, paper.train.points_per_pair) == (
        100_000, 8, 256)
    assert paper.render.samples_per_ray == 32 and paper.train.interval_growth == 0.0005
    assert deformation(paper).coupling_hidden == 256 and deformation(paper).field_hidden == 512
    # SurgMotion's affine has one layer more than the intended design's 2 (tool and tissue
    # layers apart; docs/methods.md), the reference's accidental 8 is +experiment=reference.
    assert deformation(paper).affine_layers == 3
    fast = composer(["+method=surgmotion", *WEIGHT_FREE])  # the default preset
    # steps: null = steps_per_frame x T (the 40-frame demo: 600)
    assert fast.train.steps is None and fast.train.steps_per_frame * 40 < 5000
    assert deformation(fast).coupling_hidden <= 128
    test = composer(["+method=surgmotion", *WEIGHT_FREE, "preset=test"])
    assert test.train.steps <= 30 and deformation(test).coupling_hidden <= 32
    assert test.train.seed == test.seed  # the run seed drives training
    for cfg in (paper, fast, test):
        OmegaConf.to_container(cfg, resolve=True)


def test_reference_experiment_sets_every_reproduction_knob(composer):
    cfg = composer(["+method=surgmotion", *WEIGHT_FREE, "+experiment=reference"])
    assert cfg.loss.flow.validity == "or" and cfg.loss.flow_grad.validity == "or"
    assert cfg.loss.mask.form == "reference"
    assert cfg.rigidity.differentiable is False and cfg.rigidity.form == "reference"
    assert cfg.deformation.affine_layers == 8
    assert cfg.loss.tool_motion.value == 0.0  # tapkit's term, not the paper's
    assert cfg.loss.drop_max is True
    assert (cfg.loss.mask.start, cfg.loss.mask.end) == (0.2, 0.2)  # a step at 20k of 100k
    assert (cfg.loss.rigidity.start, cfg.loss.rigidity.end) == (0.2, 0.2)
    assert cfg.loss.long_term.value == 0.3 and cfg.loss.long_term.start == 0.0
    assert cfg.train.match_decay is True and cfg.train.tool_point_share == 0.0
    assert cfg.train.tool_flow_max_interval is None
    assert cfg.train.tool_match_share == 0.0 and cfg.train.match_pair_share == 0.0
    assert cfg.tracker.mask_occlusion == "off"
    assert cfg.loss.layers.value == 0.0 and cfg.render.layered_correspondence is False
    assert cfg.tracker.layered_lift is False
    assert cfg.render.alpha_uses_interval is False and cfg.render.renormalize is False
    # Still command-line choices win.
    cfg = composer(["+method=surgmotion", *WEIGHT_FREE, "+experiment=reference",
                    "loss.flow.validity=and"])
    assert cfg.loss.flow.validity == "and"


def test_ablation_grid_is_six_distinct_runs(composer):
    cfg = composer(["+method=surgmotion", *WEIGHT_FREE, "+experiment=ablation_grid"],
                   return_hydra_config=True)
    params = OmegaConf.to_container(cfg.hydra.sweeper.params)
    sweeps = OverridesParser.create().parse_overrides([f"{k}={v}" for k, v in params.items()])
    (sweep,) = sweeps
    options = [str(v) for v in sweep.sweep_iterator()]
    assert tuple(options) == ABLATION_ROWS
    method = _weights(composer(["+method=surgmotion", *WEIGHT_FREE]))
    combos = set()
    for option in options:
        row = composer(["+method=surgmotion", *WEIGHT_FREE, f"{sweep.get_key_element()}={option}"])
        mask, rigidity, long_term = _weights(row)
        combos.add((mask > 0, rigidity > 0, long_term > 0))
        # "on" keeps the method's weight.
        for weight, on in zip((mask, rigidity, long_term), method):
            assert weight in (0.0, on)
        assert row.loss.tool_motion.value == 0.0  # the paper's table: its three terms only
    assert combos == {
        (False, False, False), (True, False, False), (True, True, False),
        (True, False, True), (False, True, True), (True, True, True),
    }


@pytest.mark.parametrize("method", ["omnimotion", "surgmotion"])
def test_method_runs_end_to_end_at_the_test_preset(composer, host, method, tmp_path):
    from tapkit.pipeline import run_pipeline

    overrides = [f"+method={method}", "preset=test", "progress=false", "output.overlay=false"]
    if method == "surgmotion":
        overrides += WEIGHT_FREE
    cfg = composer(overrides)
    result = run_pipeline(cfg, host, run_dir=tmp_path / method)
    metrics = json.loads((tmp_path / method / "metrics.json").read_text())
    assert metrics["components"]["tracker"]["name"] == "tto"
    # What the host allocator setting did is part of the run's record.
    assert metrics["runtime"]["host_allocator"].startswith(("glibc malloc tuned", "system ("))
    # So is the precision that trained (preset=test leaves train.precision at auto) and why.
    precision = metrics["runtime"]["precision"]
    assert precision["requested"] == "auto"
    assert precision["ran"] in ("32-true", "bf16-mixed")
    assert precision["reason"].startswith("auto: ")
    assert precision["probe"]["fp32_gflops"] > 0
    from tapkit.pipeline import format_summary

    assert f"precision: {precision['ran']} (auto: " in format_summary(metrics, tmp_path)
    assert (tmp_path / method / "checkpoints" / "last.ckpt").is_file()
    assert result is None or 0.0 <= result <= 1.0
    assert "train" in metrics["timing"]
