"""Plugin discovery, registration, failure isolation and the listing."""

from __future__ import annotations

import importlib.metadata as metadata
import sys
import textwrap
from dataclasses import dataclass

import pytest

from tapkit import plugins
from tapkit.components.base import ComponentConfig
from tapkit.errors import ConfigError
from tapkit.registry import Registry


def _write_module(tmp_path, name: str, body: str) -> None:
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(body))


@pytest.fixture
def fake_plugins(tmp_path, monkeypatch):
    """Modules on sys.path plus fake entry points pointing at them."""
    monkeypatch.syspath_prepend(str(tmp_path))
    entries: list[metadata.EntryPoint] = []

    def add(name: str, body: str) -> None:
        _write_module(tmp_path, f"fake_{name}", body)
        entries.append(metadata.EntryPoint(name, f"fake_{name}", "tapkit"))

    monkeypatch.setattr(plugins, "_entry_points", lambda: list(entries))
    yield add
    for name in list(sys.modules):
        if name.startswith("fake_"):
            del sys.modules[name]


GOOD = """
from dataclasses import dataclass
from tapkit.components.base import ComponentConfig
from tapkit.hookspecs import hookimpl

@dataclass
class GoodConfig(ComponentConfig):
    name: str = "good"
    strength: int = 3

@hookimpl
def tapkit_register_components(registry):
    registry.add("matcher", "good", GoodConfig, "fake_good.GoodConfig", "a fake matcher")
"""


class TestDiscovery:
    def test_builtins_register_through_the_hook(self):
        host = plugins.create_host(autoload=False)
        assert [p.source for p in host.plugins] == ["builtin"]
        assert "dis" in host.registry.names("flow")
        assert host.registry.get("flow", "dis").plugin == "tapkit.builtin.plugin"

    def test_entry_point_plugin_is_found(self, fake_plugins):
        fake_plugins("good", GOOD)
        host = plugins.create_host(autoload=True)
        assert "good" in host.registry.names("matcher")
        assert host.registry.get("matcher", "good").plugin == "good"

    def test_autoload_off_ignores_entry_points(self, fake_plugins):
        fake_plugins("good", GOOD)
        host = plugins.create_host(autoload=False)
        assert "good" not in host.registry.names("matcher")

    def test_env_variable_names_extra_modules(self, tmp_path, monkeypatch):
        monkeypatch.syspath_prepend(str(tmp_path))
        _write_module(tmp_path, "fake_envplugin", GOOD.replace('"good"', '"envgood"'))
        monkeypatch.setenv(plugins.ENV_PLUGINS, "fake_envplugin")
        host = plugins.create_host(autoload=False)
        assert "envgood" in host.registry.names("matcher")
        assert host.plugins[-1].source == "env"


class TestFailureIsolation:
    def test_import_error_is_reported_and_others_work(self, fake_plugins):
        fake_plugins("broken", "import not_a_module_anywhere\n")
        fake_plugins("good", GOOD)
        host = plugins.create_host(autoload=True)
        assert "good" in host.registry.names("matcher")
        (failure,) = host.failures
        assert failure.name == "broken" and "not_a_module_anywhere" in failure.error

    def test_failing_registration_is_rolled_back(self, fake_plugins):
        fake_plugins("halfway", """
            from dataclasses import dataclass
            from tapkit.components.base import ComponentConfig
            from tapkit.hookspecs import hookimpl

            @dataclass
            class HalfConfig(ComponentConfig):
                name: str = "half"

            @hookimpl
            def tapkit_register_components(registry):
                registry.add("flow", "half", HalfConfig, "x.Y")
                raise RuntimeError("boom")
        """)
        fake_plugins("good", GOOD)
        host = plugins.create_host(autoload=True)
        assert "half" not in host.registry.names("flow")
        assert "good" in host.registry.names("matcher")
        assert any(f.name == "halfway" and "boom" in f.error for f in host.failures)

    def test_duplicate_names_both_plugins(self, fake_plugins):
        fake_plugins("dup", GOOD.replace('"good"', '"sift"').replace("GoodConfig", "DupConfig"))
        host = plugins.create_host(autoload=True)
        (failure,) = host.failures
        assert "tapkit.builtin.plugin" in failure.error and "dup" in failure.error
        assert host.registry.get("matcher", "sift").plugin == "tapkit.builtin.plugin"

    def test_misspelt_hook_is_an_error(self, fake_plugins):
        fake_plugins("typo", """
            from tapkit.hookspecs import hookimpl

            @hookimpl
            def tapkit_register_component(registry):  # missing "s"
                pass
        """)
        host = plugins.create_host(autoload=True)
        assert any(f.name == "typo" and "tapkit_register_component" in f.error
                   for f in host.failures)
        assert "typo" not in [p.name for p in host.plugins]


@dataclass
class _Cfg(ComponentConfig):
    name: str = "thing"
    size: int = 2


class TestRegistry:
    def test_unknown_name_lists_available(self):
        host = plugins.create_host(autoload=False)
        with pytest.raises(ConfigError) as info:
            host.registry.get("flow", "nope")
        assert "dis" in str(info.value) and "farneback" in str(info.value)

    def test_unknown_kind(self):
        registry = Registry()
        with pytest.raises(ConfigError, match="unknown kind"):
            registry.add("colour", "x", _Cfg, "a.B")

    def test_config_must_be_a_dataclass(self):
        with pytest.raises(ConfigError, match="dataclass"):
            Registry().add("flow", "x", dict, "a.B")

    def test_config_validation_names_the_bad_field(self):
        registry = Registry()
        registry.add("flow", "thing", _Cfg, "a.B")
        assert registry.config_of("flow", {"name": "thing", "size": 5}).size == 5
        with pytest.raises(ConfigError, match="no option.*colour"):
            registry.config_of("flow", {"name": "thing", "colour": 1})
        with pytest.raises(ConfigError, match="bad value"):
            registry.config_of("flow", {"name": "thing", "size": "big"})

    def test_custom_target_refused(self):
        registry = Registry()
        registry.add("flow", "thing", _Cfg, "a.B")
        with pytest.raises(ConfigError, match="_target_"):
            registry.config_of("flow", {"name": "thing", "_target_": "os.system"})

    def test_none_option_builds_none(self):
        host = plugins.create_host(autoload=False)
        assert host.registry.build("matcher", {"name": "none"}) is None


class TestListing:
    def test_lists_plugins_components_and_failures(self, fake_plugins, capsys):
        from tapkit.__main__ import main

        fake_plugins("broken", "raise ImportError('needs a GPU library')\n")
        fake_plugins("good", GOOD)
        plugins.set_host(plugins.create_host(autoload=True))
        try:
            assert main(["plugins"]) == 0
        finally:
            plugins.set_host(None)
        out = capsys.readouterr().out
        assert "tapkit.builtin.plugin 0.1.0 [builtin]" in out and "flow=dis" in out
        assert "good" in out and "matcher=good" in out
        assert "failed to load" in out and "needs a GPU library" in out
