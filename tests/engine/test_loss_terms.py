"""The ``loss`` component kind (tapkit.components.loss): a loss term a plugin registers is a
``loss.<name>`` node of the composed config with its defaults, validated like the built-ins,
built by the run and summed into the training loss; what the terms ask the sampler for is
merged (combined_sampling); an unknown ``loss.<key>`` is a clear error."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch
from conftest import FakeSupervision, Loss, fake_frames
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from tapkit.components.loss import LossTerm, Sampling, combined_sampling
from tapkit.engine.config import RenderConfig, TermConfig
from tapkit.engine.losses.terms import builtin_terms
from tapkit.errors import ConfigError

PLUGIN = "tapkit_constant_term"
#: A plugin with one loss term: a constant (``level``), which can also ask for match points.
PLUGIN_SOURCE = textwrap.dedent('''
    """A loss term that is a known constant, for tapkit's tests."""
    from dataclasses import dataclass

    from tapkit.components.loss import LossTerm, Sampling
    from tapkit.engine.config import RampedTermConfig
    from tapkit.hookspecs import hookimpl


    @dataclass
    class ConstantConfig(RampedTermConfig):
        name: str = "constant"
        value: float = 0.0
        level: float = 5.0  # what the term computes
        match_fraction: float = 0.0  # share of match points it asks the sampler for


    class ConstantTerm(LossTerm):
        def sampling(self):
            return Sampling(match_fraction=self.config.match_fraction)

        def __call__(self, inputs):
            # A scalar with a graph (zero gradient) plus the constant.
            return inputs.outputs.xy_j.sum() * 0.0 + self.config.level


    @hookimpl
    def tapkit_register_components(registry):
        registry.add("loss", "constant", ConstantConfig, "tapkit_constant_term.ConstantTerm",
                     "a constant (tests)")
''')
LEVEL = 5.0


@pytest.fixture
def plugin_path(tmp_path, monkeypatch):
    """The plugin module, importable (and gone from sys.modules afterwards)."""
    folder = tmp_path / "plugin"
    folder.mkdir()
    (folder / f"{PLUGIN}.py").write_text(PLUGIN_SOURCE)
    monkeypatch.syspath_prepend(str(folder))
    yield folder
    sys.modules.pop(PLUGIN, None)


@pytest.fixture
def host(plugin_path):
    """A fresh plugin host with the built-ins and the constant-term plugin (this module's
    ``host``: make_run builds its runs with it too)."""
    from tapkit.plugins import create_host, set_host

    fresh = create_host(autoload=False, extra=(PLUGIN,))
    assert not fresh.failures, fresh.failures
    set_host(fresh)
    yield fresh
    set_host(None)


@pytest.fixture
def composer(host):
    from tapkit.config import conf_dir, register_configs

    register_configs(host)
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        yield lambda *overrides: compose("config", overrides=["+method=omnimotion", *overrides])
    GlobalHydra.instance().clear()


class _Asks(LossTerm):
    """A term that only says what it needs the sampler to draw."""

    def __init__(self, name: str, sampling: Sampling) -> None:
        super().__init__(TermConfig(name=name, value=1.0))
        self._sampling = sampling

    def sampling(self) -> Sampling:
        return self._sampling

    def __call__(self, inputs):
        raise AssertionError("not computed in these tests")


# The config ---------------------------------------------------------------------------------


def test_a_plugin_term_is_a_loss_node_with_its_defaults(host, composer):
    spec = host.registry.get("loss", "constant")
    assert spec.plugin == PLUGIN
    # Summed after tapkit's built-ins (registration order fixes the float sum).
    assert host.registry.names_in_order("loss")[-1] == "constant"
    assert host.registry.names_in_order("loss")[:-1] == [t.name for t in builtin_terms()]

    cfg = composer()
    assert OmegaConf.to_container(cfg.loss.constant) == {
        "name": "constant", "value": 0.0, "start": 0.0, "end": 0.0, "level": 5.0,
        "match_fraction": 0.0}
    assert cfg.loss.flow.value == 1.0  # the built-ins are still there

    cfg = composer("loss.constant.value=2", "loss.constant.level=7", "loss.constant.end=0.5")
    (constant,) = [c for c in _loss_terms(cfg, host) if c.name == "constant"]
    assert (constant.value, constant.level, constant.start, constant.end) == (2.0, 7.0, 0.0, 0.5)


def test_a_plugin_term_is_validated_like_a_built_in(host, composer):
    # TermConfig's rules apply to a plugin term's dataclass too: the key is named.
    with pytest.raises(ConfigError, match=r"loss\.constant\.value=-1.* >= 0"):
        _loss_terms(composer("loss.constant.value=-1"), host)
    with pytest.raises(ConfigError, match=r"loss\.constant\.start=-0\.5"):
        _loss_terms(composer("loss.constant.start=-0.5"), host)
    with pytest.raises(Exception, match="bogus"):  # not a field of its dataclass
        composer("loss.constant.bogus=1")


def _loss_terms(cfg, host):
    from tapkit.validate import validate_run

    return validate_run(cfg, host.registry).loss_terms


# The run ------------------------------------------------------------------------------------


def test_the_run_builds_the_plugin_term_and_logs_it(make_run, tmp_path):
    import csv

    from tapkit.types import Queries

    run_dir = tmp_path / "run"
    run = make_run(run_dir, **{"loss.constant.value": 2.0})
    terms = run.inputs.components["loss"]
    assert [t.name for t in terms][-1] == "constant"
    assert type(terms[-1]).__name__ == "ConstantTerm"
    recorded = run.builder.record.ran["loss"]
    assert recorded["terms"]["constant"]["level"] == LEVEL  # metrics.json's record
    assert "constant" in recorded["name"].split(",")

    run.tracker.track(run.inputs, Queries(t=[0], xy=[[10.0, 10.0]]))
    module = run.tracker.module
    assert "constant" in module.weights(5)
    with (run_dir / "logs" / "csv" / "version_0" / "metrics.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    logged = [float(r["loss/constant"]) for r in rows if r.get("loss/constant")]
    assert logged and all(v == LEVEL for v in logged)
    weights = [float(r["weight/constant"]) for r in rows if r.get("weight/constant")]
    assert weights and max(weights) == 2.0  # a ramped term logs its weight

    # Off (its default value 0): not built into the module, never computed or logged.
    off = make_run(tmp_path / "off")
    assert "constant" not in off.builder.record.ran["loss"]["terms"]


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
def test_the_term_is_summed_with_its_weight(host, test_train, test_loss, monkeypatch):
    from tapkit.engine.forward import forward_pairs
    from tapkit.engine.module import TTOModule
    from tapkit.engine.sampling import PairSampler

    supervision = FakeSupervision(match_counts={(0, 2): 30, (2, 0): 30})
    sampler = PairSampler(supervision, fake_frames(supervision), test_train, test_loss.sampling)
    constant = host.registry.build("loss", {"name": "constant", "value": 2.0})
    render = RenderConfig(samples_per_ray=8)
    # Ramps start after step 0: the step runs as step 1 (outside a Trainer it is 0).
    monkeypatch.setattr(TTOModule, "global_step", property(lambda self: 1))

    def module(terms):
        torch.manual_seed(0)
        model = host.registry.build("deformation", {
            "name": "realnvp", "coupling_hidden": 32, "coupling_layers": 2, "pe_proj_dim": 32,
            "code_dim": 16, "code_hidden": 32, "affine_hidden": 32, "field_hidden": 32,
            "field_layers": 2}, num_frames=supervision.num_frames)
        return TTOModule(model, None, terms, test_train, render)

    without, with_constant = module(test_loss.terms), module([*test_loss.terms, constant])
    assert with_constant.weights(1)["constant"] == 2.0
    batch = sampler.sample(0)
    out = forward_pairs(with_constant.model, batch, render, stratified=False)
    terms = with_constant.losses(batch, out, with_constant.weights(1))
    assert list(terms)[-1] == "constant" and float(terms["constant"].detach()) == LEVEL

    base = without.training_step((0, batch), 0)
    total = with_constant.training_step((0, batch), 0)
    assert float((total - base).detach()) == pytest.approx(2.0 * LEVEL, rel=1e-5)
    # A weight of 0 at the step: the term is not computed at all.
    assert "constant" not in with_constant.losses(batch, out, {**with_constant.weights(1),
                                                                "constant": 0.0})


# Sampling -----------------------------------------------------------------------------------


def test_combined_sampling_takes_the_largest_match_share(host, test_train):
    from tapkit.engine.sampling import PairSampler

    long_term = Loss({"long_term": {"value": 0.3, "match_fraction": 0.25}})
    assert long_term.sampling.match_fraction == 0.25
    constant = host.registry.build("loss", {"name": "constant", "value": 1.0,
                                            "match_fraction": 0.5})
    merged = combined_sampling([*long_term.terms, constant])
    assert merged.match_fraction == 0.5
    assert merged == combined_sampling([constant, *long_term.terms])  # whatever the order
    # The sampler draws that share of each pair's points from matches.
    supervision = FakeSupervision(num_frames=3, match_counts={(0, 1): 40, (1, 0): 40})
    sampler = PairSampler(supervision, fake_frames(supervision), test_train, merged)
    assert sampler.num_match_points == round(test_train.points_per_pair * 0.5)
    # No term asks for matches (OmniMotion): none drawn.
    assert Loss().sampling.match_fraction == 0.0
    assert combined_sampling([]) == Sampling(match_fraction=0.0, tool_field="distance")


def test_combined_sampling_agrees_on_one_tool_field_or_refuses():
    # The mask term's form chooses the tool target; no preference means the distance field.
    assert Loss({"mask": {"value": 1.0, "form": "reference"}}).sampling.tool_field == "binary"
    assert Loss({"mask": {"value": 1.0}}).sampling.tool_field == "distance"
    assert combined_sampling([_Asks("a", Sampling()), _Asks("b", Sampling())]).tool_field == (
        "distance")
    same = [_Asks("a", Sampling(tool_field="binary")), _Asks("b", Sampling(tool_field="binary")),
            _Asks("c", Sampling())]
    assert combined_sampling(same).tool_field == "binary"

    conflict = [*Loss({"mask": {"value": 1.0, "form": "reference"}}).terms,
                _Asks("smooth", Sampling(tool_field="distance"))]
    with pytest.raises(ConfigError, match="different tool-mask targets") as caught:
        combined_sampling(conflict)
    assert "loss.mask wants binary" in str(caught.value)
    assert "loss.smooth wants distance" in str(caught.value)
    with pytest.raises(ConfigError, match="loss.odd asks for tool field 'blurred'"):
        combined_sampling([_Asks("odd", Sampling(tool_field="blurred"))])


# Unknown keys -------------------------------------------------------------------------------


def test_an_unknown_loss_key_is_a_clear_error(host):
    from tapkit.validate import validate_run

    cfg = OmegaConf.create({"seed": 0, "loss": {"foo": 1}})
    with pytest.raises(ConfigError, match="loss.foo: no loss term 'foo' is registered") as caught:
        validate_run(cfg, host.registry)
    assert "constant" in caught.value.hint and "drop_max" in caught.value.hint
    with pytest.raises(ConfigError, match="no built-in loss term 'foo'"):
        builtin_terms(foo={"value": 1.0})


def test_an_unknown_loss_key_on_the_command_line(plugin_path, tmp_path):
    """The plugin loaded through TAPKIT_PLUGINS: its term is one of the keys the error lists."""
    env = dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", TAPKIT_PLUGINS=PLUGIN,
               PYTHONPATH=os.pathsep.join([str(plugin_path), os.environ.get("PYTHONPATH", "")]))
    result = subprocess.run(
        [sys.executable, "-m", "tapkit", "+method=omnimotion", "loss.foo=1",
         f"hydra.run.dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert "loss.foo" in output and "Traceback" not in output, output
    (keys,) = [line for line in output.splitlines() if line.startswith("valid keys of loss:")]
    assert "constant" in keys and "flow" in keys and "drop_max" in keys
    assert not (tmp_path / "run" / "metrics.json").exists()
