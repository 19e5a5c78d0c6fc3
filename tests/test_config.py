"""The Hydra composition: every option of every group, every method and experiment."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from tapkit.config import conf_dir, register_configs
from tapkit.registry import BUILT_FROM_NODES, KINDS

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
        assert cfg.tracker.name in ("flow_chain", "mft", "tool_chain", "tto")
        OmegaConf.to_container(cfg, resolve=True)


def test_every_component_option_composes(composer, host):
    # Loss terms are not a group (one chosen); they are all fields of the loss node (below).
    assert set(KINDS) - set(BUILT_FROM_NODES) == {"loss"}
    for kind in BUILT_FROM_NODES:
        if kind == "tracker":
            continue
        for name in host.registry.names(kind):
            cfg = composer(["+method=omnimotion", f"{kind}={name}"])
            assert cfg[kind].name == name
            host.registry.config_of(kind, cfg[kind])  # validates against the dataclass


def test_every_loss_term_is_a_node_of_the_loss_config(composer, host):
    cfg = composer(["+method=omnimotion"])
    names = host.registry.names_in_order("loss")
    assert set(cfg.loss) == {"drop_max", *names}
    for name in names:
        config = host.registry.config_of("loss", cfg.loss[name], key=f"loss.{name}")
        assert config.name == name
    cfg = composer(["+method=omnimotion", "loss.scene_flow.points=3", "loss.mask.value=2"])
    assert cfg.loss.scene_flow.points == 3 and cfg.loss.mask.value == 2
    assert cfg.loss.mask.form == "distance"  # the rest of the node keeps its defaults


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


FAKE_CONF_PLUGIN = {
    "__init__.py": '''
from tapkit.hookspecs import hookimpl


@hookimpl
def tapkit_config_searchpath():
    return ["pkg://fake_confplugin.conf"]
''',
    "conf/__init__.py": "",
    "conf/data/plugin_scene.yaml": '''# @package data
# A data option shipped by a plugin: a tiny one-instrument demo scene.
kind: demo
seed: 2
num_frames: 6
width: 96
height: 80
difficulty: easy
num_instruments: 1
''',
}


@pytest.fixture
def conf_plugin(tmp_path, monkeypatch):
    """A plugin package on sys.path whose tapkit_config_searchpath adds a `data` option."""
    import sys

    for relative, text in FAKE_CONF_PLUGIN.items():
        path = tmp_path / "fake_confplugin" / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in [m for m in sys.modules if m.startswith("fake_confplugin")]:
        del sys.modules[name]


class TestPluginSearchPath:
    def test_plugin_yaml_option_composes(self, conf_plugin):
        from hydra.core.global_hydra import GlobalHydra

        from tapkit.plugins import create_host

        host = create_host(autoload=False, extra=("fake_confplugin",))
        assert host.searchpaths() == ["pkg://fake_confplugin.conf"]
        register_configs(host)
        GlobalHydra.instance().clear()
        try:
            with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
                # What the command line adds for the plugins' search paths.
                overrides = [f"hydra.searchpath=[{','.join(host.searchpaths())}]"]
                cfg = compose("config", overrides=[*overrides, "+method=flow_chain",
                                                   "data=plugin_scene"])
                with pytest.raises(Exception, match="plugin_scene"):
                    compose("config", overrides=["+method=flow_chain", "data=plugin_scene"])
        finally:
            GlobalHydra.instance().clear()
        assert (cfg.data.kind, cfg.data.num_frames, cfg.data.width) == ("demo", 6, 96)
        assert cfg.tracker.name == "flow_chain"

    def test_plugin_yaml_option_runs_from_the_command_line(self, conf_plugin, tmp_path):
        import json
        import os
        import subprocess
        import sys

        env = dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", TAPKIT_PLUGINS="fake_confplugin",
                   PYTHONPATH=os.pathsep.join([str(conf_plugin), os.environ.get("PYTHONPATH", "")]))
        run_dir = tmp_path / "run"
        result = subprocess.run(
            [sys.executable, "-m", "tapkit", "+method=flow_chain", "data=plugin_scene",
             "output.overlay=false", f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'c'}"],
            capture_output=True, text=True, env=env, timeout=300,
        )
        assert result.returncode == 0, result.stderr
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert metrics["sequence"] == "synthetic_seed2_easy"
        assert (metrics["frames"], metrics["frame_size"]) == (6, [96, 80])
