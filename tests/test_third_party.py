"""A third-party matcher package, installed for real, runs as matcher=orb with no change to
tapkit (examples/tapkit-orb-matcher, the worked example of docs/plugins.md)."""

from __future__ import annotations

import importlib.metadata as metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tapkit import plugins

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "tapkit-orb-matcher"


@pytest.fixture(scope="module")
def installed_example(tmp_path_factory) -> Path:
    """pip-install the example into a private folder (its own dist-info: real metadata)."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--disable-pip-version-check", "--target", str(target), str(EXAMPLE)],
        check=True, capture_output=True,
    )
    return target


@pytest.fixture
def example_host(installed_example, monkeypatch):
    monkeypatch.syspath_prepend(str(installed_example))
    # Discover entry points from the installed example's metadata only (never the developer's
    # own plugins).
    monkeypatch.setattr(plugins, "_entry_points", lambda: [
        ep for dist in metadata.distributions(path=[str(installed_example)])
        for ep in dist.entry_points if ep.group == "tapkit"
    ])
    host = plugins.create_host(autoload=True)
    plugins.set_host(host)
    yield host
    plugins.set_host(None)
    for name in [m for m in sys.modules if m.startswith("tapkit_orb")]:
        del sys.modules[name]


def test_entry_point_is_discovered_with_its_version(example_host):
    info = {p.name: p for p in example_host.plugins}
    assert info["orb"].version == "0.1.0" and info["orb"].source == "entry point"
    assert "orb" in example_host.registry.names("matcher")


def test_runs_as_matcher_orb_through_hydra(example_host):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tapkit.config import conf_dir, register_configs
    from tapkit.testing import textured_pair

    register_configs(example_host)
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=["+method=omnimotion", "matcher=orb",
                                           "matcher.max_features=800"])
    GlobalHydra.instance().clear()
    matcher = example_host.registry.build("matcher", cfg.matcher)
    assert matcher.config.max_features == 800
    a, b, _ = textured_pair(height=160, width=200, shift=(4.0, -3.0))
    matches = matcher(a, b)
    assert len(matches) > 10


def test_the_plugins_own_contract_suite_passes(installed_example):
    env = dict(os.environ, PYTHONPATH=str(installed_example))
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
         "--rootdir", str(EXAMPLE), str(EXAMPLE / "tests")],
        env=env, capture_output=True, text=True, cwd=EXAMPLE,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "passed" in result.stdout
