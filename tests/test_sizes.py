"""Presets set sizes through each component's own size table (``size: fast``), so any
deformation model composes with any preset, and a value set on the component wins."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from tapkit.components.base import ComponentConfig
from tapkit.config import conf_dir, register_configs
from tapkit.pipeline.settings import RunSettings


@dataclass
class ToyDeformationConfig(ComponentConfig):
    """A third-party deformation model's config: no size table, none of realnvp's keys."""

    name: str = "toy"
    width: int = 8  # its own width


@pytest.fixture
def settings_of(host, tmp_path):
    with host.registry.registering("toy-plugin"):
        host.registry.add("deformation", "toy", ToyDeformationConfig, "toy.Model")
    register_configs(host)
    GlobalHydra.instance().clear()

    def make(overrides):
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = compose("config", overrides=overrides)
        GlobalHydra.instance().clear()
        return RunSettings.from_config(cfg, host.registry, run_dir=tmp_path)

    yield make
    GlobalHydra.instance().clear()


@pytest.mark.parametrize("preset", ["fast", "test", "paper"])
def test_a_third_party_deformation_composes_with_every_preset(settings_of, preset):
    settings = settings_of(["+method=omnimotion", "deformation=toy", f"preset={preset}"])
    assert settings.components["deformation"] == ToyDeformationConfig()


@pytest.mark.parametrize(("preset", "hidden", "layers"),
                         [("paper", 256, 3), ("fast", 128, 3), ("test", 32, 2)])
def test_realnvp_takes_its_widths_from_the_size(settings_of, preset, hidden, layers):
    config = settings_of(["+method=omnimotion", f"preset={preset}"]).components["deformation"]
    assert (config.coupling_hidden, config.coupling_layers) == (hidden, layers)


def test_a_width_set_on_the_component_wins_over_the_size(settings_of):
    config = settings_of(["+method=omnimotion", "preset=fast", "deformation.coupling_hidden=64"]
                         ).components["deformation"]
    assert config.coupling_hidden == 64 and config.field_hidden == 128


def test_an_unknown_size_is_an_error_not_the_default(settings_of):
    from tapkit.errors import ConfigError

    with pytest.raises(ConfigError, match="size='fsat' is not allowed: choose one of fast, "
                                          "paper, test"):
        settings_of(["+method=omnimotion", "size=fsat"])
