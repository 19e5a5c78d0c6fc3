"""docs/plugins.md's worked example runs: its file blocks are written out as a package, loaded
through tapkit's plugin host (TAPKIT_PLUGINS, as the page says), built, validated, and its own
contract test file is run by pytest. An edit that breaks the example breaks this test."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tapkit import plugins
from tapkit.components import Matcher, Matches
from tapkit.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "plugins.md"
#: A fenced block headed ```<lang> file=<path>: that file of the example package, complete.
FILE_BLOCK = re.compile(r"^```[a-z]+ file=(\S+)\n(.*?)^```$", re.MULTILINE | re.DOTALL)
#: The files the walk-through promises (section 1 of the page).
EXPECTED = {
    "pyproject.toml", "tapkit_orb/__init__.py", "tapkit_orb/config.py", "tapkit_orb/plugin.py",
    "tapkit_orb/_core.py", "tests/test_orb_contract.py",
}


def documented_files() -> dict[str, str]:
    return {path: body for path, body in FILE_BLOCK.findall(PAGE.read_text())}


@pytest.fixture
def example_package(tmp_path, monkeypatch) -> Path:
    """The page's files under tmp_path, importable, and no stale ``tapkit_orb`` in the way."""
    root = tmp_path / "tapkit-orb-matcher"
    for path, body in documented_files().items():
        (root / path).parent.mkdir(parents=True, exist_ok=True)
        (root / path).write_text(body)
    for name in [m for m in sys.modules if m == "tapkit_orb" or m.startswith("tapkit_orb.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(str(root))
    yield root
    for name in [m for m in sys.modules if m == "tapkit_orb" or m.startswith("tapkit_orb.")]:
        del sys.modules[name]


def test_the_page_holds_the_whole_package():
    assert set(documented_files()) == EXPECTED


def test_the_entry_point_names_the_plugin_module():
    tomllib = pytest.importorskip("tomllib", reason="tomllib is in the stdlib from Python 3.11")
    project = tomllib.loads(documented_files()["pyproject.toml"])["project"]
    assert project["entry-points"]["tapkit"] == {"orb": "tapkit_orb.plugin"}


def test_the_example_loads_registers_and_builds(example_package, monkeypatch):
    monkeypatch.setenv(plugins.ENV_PLUGINS, "tapkit_orb.plugin")
    host = plugins.create_host(autoload=False)
    assert not host.failures, host.failures
    (info,) = [p for p in host.plugins if p.module == "tapkit_orb.plugin"]
    assert info.source == "env"
    spec = host.registry.get("matcher", "orb")
    assert spec.plugin == "tapkit_orb.plugin" and spec.target == "tapkit_orb._core.ORBMatcher"
    # Registering imported only the light modules; the class comes when a run builds it.
    assert "tapkit_orb._core" not in sys.modules

    matcher = host.registry.build("matcher", {"name": "orb", "max_features": 800})
    assert isinstance(matcher, Matcher) and matcher.config.max_features == 800
    from tapkit.testing import textured_pair

    matches = matcher(*textured_pair(height=96, width=128)[:2])
    assert isinstance(matches, Matches) and len(matches) > 0
    # describe() records every option, as the page asks (metrics.json and cache keys).
    assert matcher.describe() == {"name": "orb", "max_features": 800, "max_hamming": 48,
                                  "checkpoint": "none"}

    # Both documented ways of checking values run before anything is built.
    with pytest.raises(ConfigError, match="max_hamming=300"):
        host.registry.build("matcher", {"name": "orb", "max_hamming": 300})
    with pytest.raises(ConfigError, match="max_features"):
        host.registry.build("matcher", {"name": "orb", "max_features": 0})
    with pytest.raises(ConfigError, match="its options are"):
        host.registry.build("matcher", {"name": "orb", "max_featurs": 10})


def test_the_documented_contract_tests_pass(example_package):
    # Run as a plugin author would: pytest on the package's test file, from its folder (so
    # none of tapkit's conftest or settings apply), tapkit importable from this checkout.
    env = {"PYTHONPATH": f"{example_package}:{REPO}", "PATH": "/usr/bin:/bin",
           "OMP_NUM_THREADS": "1", "TAPKIT_DISABLE_PLUGIN_AUTOLOAD": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
         "tests/test_orb_contract.py"],
        cwd=example_package, env=env, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    from tapkit.testing import MatcherContract

    inherited = [name for name in dir(MatcherContract) if name.startswith("test_")]
    passed = int(re.search(r"(\d+) passed", result.stdout).group(1))
    assert passed == len(inherited) + 1, result.stdout  # the suite plus the accuracy test


#: The "Loss terms" section's example: the one ```python block under its heading.
LOSS_BLOCK = re.compile(r"^## Loss terms\n.*?^```python\n(.*?)^```$", re.MULTILINE | re.DOTALL)


def test_the_documented_loss_term_runs_and_passes_the_contract(monkeypatch):
    """The page's loss-term example, executed as written, is a term the engine can use: it
    passes the ``loss`` kind's contract suite with its weight switched on, and registers."""
    from dataclasses import replace

    from tapkit.registry import Registry
    from tapkit.testing.contracts import LossTermContract

    match = LOSS_BLOCK.search(PAGE.read_text())
    assert match, "docs/plugins.md lost its loss-term example"
    import types

    module = types.ModuleType("documented_term")  # dataclasses look their module up
    monkeypatch.setitem(sys.modules, "documented_term", module)
    exec(compile(match.group(1), "docs/plugins.md", "exec"), module.__dict__)  # noqa: S102
    config_cls, term_cls = module.DepthSmoothConfig, module.DepthSmooth

    class Contract(LossTermContract):
        def make_component(self):
            return term_cls(replace(config_cls(), value=1.0))

    contract = Contract()
    for name in dir(contract):
        if name.startswith("test_"):
            getattr(contract, name)()
    registry = Registry()
    registry.add("loss", "depth_smooth", config_cls, "documented_term.DepthSmooth")
    assert registry.config_of("loss", {"name": "depth_smooth", "value": 1.0}).value == 1.0
