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
        # The components, then the engine's loss terms: two built-in plugins.
        assert [(p.module, p.source) for p in host.plugins] == [
            ("tapkit.builtin.plugin", "builtin"), ("tapkit.engine.plugin", "builtin")]
        assert "dis" in host.registry.names("flow")
        assert host.registry.get("flow", "dis").plugin == "tapkit.builtin.plugin"
        assert host.registry.get("loss", "flow").plugin == "tapkit.engine.plugin"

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


SPECNAME = """
from dataclasses import dataclass
from tapkit.components.base import ComponentConfig
from tapkit.hookspecs import hookimpl

@dataclass
class AliasConfig(ComponentConfig):
    name: str = "alias"

@hookimpl(specname="tapkit_register_components")
def register(registry):
    registry.add("matcher", "alias", AliasConfig, "fake_alias.AliasConfig", "named by specname")
"""


class TestRegistrationThroughPluggy:
    def test_specname_implementation_registers(self, fake_plugins):
        fake_plugins("alias", SPECNAME)
        host = plugins.create_host(autoload=True)
        assert "alias" in host.registry.names("matcher")
        assert host.registry.get("matcher", "alias").plugin == "alias"
        assert not host.failures

    def test_specname_components_are_attributed_to_the_listed_plugin(self, fake_plugins):
        # The listing finds a plugin's components by the name each spec records.
        fake_plugins("alias", SPECNAME)
        host = plugins.create_host(autoload=True)
        (info,) = [p for p in host.plugins if p.module == "fake_alias"]
        owned = [f"{s.kind}={s.name}" for s in host.registry.specs() if s.plugin == info.name]
        assert owned == ["matcher=alias"]

    def test_implementation_may_take_no_argument(self, fake_plugins):
        # pluggy lets an implementation accept a subset of the spec's arguments.
        fake_plugins("noargs", """
            from tapkit.hookspecs import hookimpl

            @hookimpl
            def tapkit_register_components():
                pass
        """)
        host = plugins.create_host(autoload=True)
        assert not host.failures and "noargs" in [p.name for p in host.plugins]

    def test_failing_specname_implementation_is_isolated_and_attributed(self, fake_plugins):
        fake_plugins("badalias", SPECNAME.replace(
            'registry.add("matcher", "alias"', 'registry.add("flow", "half", AliasConfig, "x.Y")\n'
            '    raise RuntimeError("kaput")\n    registry.add("matcher", "alias"'))
        fake_plugins("good", GOOD)
        host = plugins.create_host(autoload=True)
        assert "half" not in host.registry.names("flow")
        assert host.registry.get("matcher", "good").plugin == "good"
        (failure,) = host.failures
        assert (failure.name, failure.source) == ("badalias", "register")
        assert "kaput" in failure.error

    def test_each_plugin_is_called_once_in_loading_order(self, fake_plugins, monkeypatch):
        calls: list[str] = []
        monkeypatch.setattr(Registry, "add", lambda self, *a, **k: calls.append(
            self._current_plugin))
        fake_plugins("good", GOOD)
        fake_plugins("alias", SPECNAME)
        plugins.create_host(autoload=True)
        builtin = [c for c in calls if c in plugins.BUILTIN_PLUGINS]
        assert calls == builtin + ["good", "alias"]
        # Each built-in plugin once, in order: the components, then the loss terms.
        assert list(dict.fromkeys(builtin)) == list(plugins.BUILTIN_PLUGINS)
        assert builtin == sorted(builtin, key=plugins.BUILTIN_PLUGINS.index)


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
