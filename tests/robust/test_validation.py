"""One validation pass over the composed config: every bad setting is one ConfigError line
naming the key, the value and what is allowed, before any data is read (issue 14)."""

from __future__ import annotations

import dataclasses

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from tapkit.config import conf_dir, register_configs
from tapkit.errors import ConfigError
from tapkit.validate import validate_object, validate_run

BASE = ["+method=surgmotion", "preset=test", "flow=dis", "matcher=sift", "mask=files"]


@pytest.fixture
def check(host):
    """check(*overrides): compose the config and validate it (the command line's pass)."""
    register_configs(host)
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        yield lambda *overrides, base=BASE: validate_run(
            compose("config", overrides=[*base, *overrides]), host.registry)
    GlobalHydra.instance().clear()


#: (override, the allowed values the error names)
BAD = [
    ("train.steps=0", ">= 1"), ("train.steps=-3", ">= 1"),
    ("train.lr_code=-1", "> 0"), ("train.lr_deform=0", "> 0"), ("train.lr_field=inf", "> 0"),
    ("train.lr_code=nan", "NaN"),
    ("train.precision=fp7", "32-true"), ("train.nan_policy=bogus", "skip, stop"),
    ("train.pairs_per_step=0", ">= 1"), ("train.points_per_pair=0", ">= 1"),
    ("train.checkpoint_every=0", ">= 1"), ("train.log_every=-1", ">= 1"),
    ("train.lr_decay=0", "(0, 1]"), ("train.lr_decay_every=0", "> 0"),
    ("train.host_allocator=fast", "tuned, system"), ("train.tool_point_share=1.5", "[0, 1]"),
    ("train.num_workers=-1", ">= 0"), ("train.seed=-1", "[0, 4294967295]"),
    ("train.grad_clip=-1", ">= 0"), ("train.resume_from=/no/such/ckpt", "no checkpoint"),
    ("seed=-5", "[0, 4294967295]"),
    ("loss.flow.value=-1", ">= 0"), ("loss.mask.value=-2", ">= 0"),
    ("loss.rigidity.start=-0.1", ">= 0"),
    ("loss.flow.validity=maybe", "and, or"), ("loss.flow_grad.validity=maybe", "and, or"),
    ("loss.mask.form=l2", "distance, reference"), ("loss.mask.tissue_weight=-1", ">= 0"),
    ("loss.mask.margin=-1", ">= 0"), ("loss.layers.margin=-1", ">= 0"),
    ("loss.scene_flow.points=0", ">= 1"), ("loss.long_term.match_fraction=2", "[0, 1]"),
    ("render.samples_per_ray=0", ">= 1"), ("render.max_depth=-1", "greater than"),
    ("render.layer_split=nan", "NaN"),
    ("render.occlusion_epsilon=0", "> 0"),
    ("rigidity.form=whatever", "distance, reference"), ("rigidity.clusters=0", ">= 1"),
    ("deformation.num_couplings=0", ">= 1"), ("deformation.coupling_order=abc", "x, y and z"),
    ("tracker.mask_occlusion=some", "off, tissue, all"), ("tracker.query_batch=0", ">= 1"),
    ("tracker.occlusion_threshold=2", "[0, 1]"),
    ("flow.preset=slow", "ultrafast, fast, medium"), ("matcher.ratio=0", "(0, 1]"),
    ("matcher.consistency_px=nan", "NaN"),
    ("preprocess.schedule=bogus", "all, window"), ("preprocess.matcher_pairs=x", "all, budget"),
    ("preprocess.batch_pairs=0", ">= 1"), ("preprocess.cycle_threshold=-3", "> 0"),
    ("preprocess.match_budget=0", ">= 1"), ("preprocess.max_interval=0", ">= 1"),
    ("eval.protocol=bogus", "tapvid_first"), ("eval.oob_rule=x", "fixed, reference"),
    ("output.trail=-1", ">= 0"), ("output.dense_grid=-8", ">= 0"),
    ("data.max_frames=1", ">= 2"), ("data.resolution=[0,-1]", "[w, h]"),
    ("data.difficulty=extreme", "easy, medium, hard"), ("data.stride=0", ">= 1"),
    ("trainer.precision=fp7", "bf16-mixed"),
]


@pytest.mark.parametrize(("override", "allowed"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_setting_is_one_line_naming_key_value_and_allowed(check, override, allowed):
    key, _, value = override.partition("=")
    with pytest.raises(ConfigError) as caught:
        check(override)
    message = str(caught.value)
    assert key.removeprefix("+") in message and allowed in message, message
    if "nan" not in value and "resume_from" not in key:
        assert value.strip("[]").split(",")[0] in message, message
    assert "\n" not in message, message


@pytest.mark.parametrize("precision", ["auto", "32-true", "32", "bf16-mixed", "16-mixed",
                                       "64-true"])
def test_every_precision_tapkit_takes_passes(check, precision):
    check(f"train.precision={precision}")


@pytest.mark.parametrize("method", ["surgmotion", "omnimotion", "flow_chain"])
def test_the_shipped_configs_pass(check, method):
    for preset in ("test", "fast", "paper"):
        check(f"+method={method}", f"preset={preset}", "flow=dis", "matcher=sift", "mask=files",
              base=())


def test_unknown_keys_list_the_valid_ones(check):
    with pytest.raises(ConfigError, match="its options are: .*steps"):
        check("+train.bogus=1")
    with pytest.raises(ConfigError, match="options are: .*preset"):
        check("+flow.bogus=1")
    with pytest.raises(ConfigError, match="precision"):
        check("+trainer.bogus=1")
    with pytest.raises(ConfigError, match="options are: .*form"):
        check("+loss.mask.bogus=1")


def test_every_registered_component_default_passes_and_is_checked(host):
    for spec in host.registry.specs():
        config = spec.config()
        # Size fields left null are filled from the run's size (paper by default) at build.
        validate_object(config.sized() if hasattr(config, "sized") else config, spec.kind)


def test_a_plugin_config_is_validated_by_its_own_hook(host):
    """A component's dataclass ``validate()`` runs whenever the registry builds its config,
    as for the built-ins."""
    from tapkit.components.base import ComponentConfig

    @dataclasses.dataclass
    class PluginFlowConfig(ComponentConfig):
        name: str = "plugin_flow"
        radius: int = 3

        def validate(self) -> None:
            if self.radius < 1:
                raise ValueError(f"radius={self.radius} is not allowed: it must be >= 1")

    host.registry._current_plugin = "test-plugin"
    host.registry.add("flow", "plugin_flow", PluginFlowConfig, None)
    assert host.registry.config_of("flow", {"name": "plugin_flow"}).radius == 3
    with pytest.raises(ConfigError, match=r"flow: radius=0 is not allowed"):
        host.registry.config_of("flow", {"name": "plugin_flow", "radius": 0})
    with pytest.raises(ConfigError, match="NaN"):
        validate_object(dataclasses.replace(PluginFlowConfig(), radius=float("nan")), "flow")
