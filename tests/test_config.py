"""The Hydra composition: every option of every group, every method and experiment."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from tapkit.config import conf_dir, register_configs
from tapkit.registry import KINDS

CONF = conf_dir()


def yaml_options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.fixture
def composer(host):
    register_configs(host)
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        yield lambda overrides: compose("config", overrides=overrides, return_hydra_config=False)
    GlobalHydra.instance().clear()


def test_conf_ships_inside_the_package():
    assert (Path(__file__).resolve().parents[1] / "tapkit" / "conf" / "config.yaml").is_file()


def test_every_method_composes(composer):
    for method in yaml_options("method"):
        cfg = composer([f"+method={method}"])
        assert cfg.tracker.name in ("flow_chain", "tto")
        OmegaConf.to_container(cfg, resolve=True)


def test_every_component_option_composes(composer, host):
    for kind in KINDS:
        if kind == "tracker":
            continue
        for name in host.registry.names(kind):
            cfg = composer(["+method=omnimotion", f"{kind}={name}"])
            assert cfg[kind].name == name
            host.registry.config_of(kind, cfg[kind])  # validates against the dataclass


@pytest.mark.parametrize("group", ["data", "preset", "trainer"])
def test_every_yaml_option_composes(composer, group):
    options = yaml_options(group)
    assert options, f"conf/{group} has no options"
    for option in options:
        cfg = composer(["+method=flow_chain", f"{group}={option}"])
        OmegaConf.to_container(cfg, resolve=False)


def test_every_experiment_composes(composer):
    for option in yaml_options("experiment"):
        cfg = composer(["+method=surgmotion", f"+experiment={option}"])
        OmegaConf.to_container(cfg, resolve=False)


def test_command_line_choices_win_over_the_method(composer):
    cfg = composer(["+method=surgmotion", "flow=dis", "matcher=sift", "mask=files"])
    assert (cfg.flow.name, cfg.matcher.name, cfg.mask.name) == ("dis", "sift", "files")
    assert cfg.tracker.name == "tto"


def test_surgmotion_is_the_papers_composition(composer, host):
    if "raft" not in host.registry.names("flow"):
        pytest.skip("first-party plugins not installed")
    cfg = composer(["+method=surgmotion"])
    chosen = (cfg.flow.name, cfg.matcher.name, cfg.mask.name, cfg.deformation.name,
              cfg.rigidity.name)
    assert chosen == ("raft", "loftr", "sam", "realnvp", "kmeans_arap")


def test_unknown_option_value_is_rejected(composer):
    with pytest.raises(Exception, match="train"):
        composer(["+method=omnimotion", "train.not_an_option=1"])
