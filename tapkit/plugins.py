"""The plugin manager: built-ins, then entry points, then modules named in TAPKIT_PLUGINS.

One broken plugin never breaks the others: a plugin that fails to import or to register is
recorded in :attr:`PluginHost.failures` (shown by ``python -m tapkit plugins``) and the rest
keep working.
"""

from __future__ import annotations

import importlib
import importlib.metadata as metadata
import logging
import os
from dataclasses import dataclass, field
from types import ModuleType

import pluggy

from tapkit import hookspecs
from tapkit.registry import Registry

log = logging.getLogger(__name__)

#: Modules of built-in components, registered through the same hooks as any plugin.
BUILTIN_PLUGINS: tuple[str, ...] = (
    "tapkit.builtin.plugin",
    "tapkit.engine.plugin",  # the loss terms
)

#: Environment variable: comma-separated extra plugin modules to load.
ENV_PLUGINS = "TAPKIT_PLUGINS"
#: Environment variable: set to 1 to skip entry-point discovery (as tests do).
ENV_DISABLE_AUTOLOAD = "TAPKIT_DISABLE_PLUGIN_AUTOLOAD"


@dataclass
class PluginInfo:
    """What the listing shows of one plugin."""

    name: str
    module: str
    version: str
    source: str  # "builtin", "entry point", or "env"


@dataclass
class PluginFailure:
    """A plugin that could not be loaded or could not register, and why."""

    name: str
    module: str
    source: str
    error: str


@dataclass
class PluginHost:
    """A plugin manager with its registry, loaded plugins and failures."""

    manager: pluggy.PluginManager
    registry: Registry
    plugins: list[PluginInfo] = field(default_factory=list)
    failures: list[PluginFailure] = field(default_factory=list)

    def searchpaths(self) -> list[str]:
        """Every plugin's extra Hydra config folders; a plugin whose hook fails is recorded in
        :attr:`failures` and skipped (once: its hook is not called again)."""
        paths: list[str] = []
        hook = self.manager.hook.tapkit_config_searchpath
        for impl in reversed(hook.get_hookimpls()):  # pluggy's call order
            name = self.manager.get_name(impl.plugin) or str(impl.plugin)
            try:
                result = impl.function()
            except KeyboardInterrupt:
                raise
            except BaseException as exc:
                log.warning("tapkit plugin %r failed to give its config search path: %s",
                            name, exc)
                self.failures.append(PluginFailure(name, name, "searchpath", _describe(exc)))
                self.manager.unregister(impl.plugin)
                self.plugins = [p for p in self.plugins if p.name != name]
                self.registry.remove_plugin(name)  # its components go with it
                continue
            paths.extend(result or [])
        return paths


def _entry_points() -> list[metadata.EntryPoint]:
    return list(metadata.entry_points(group=hookspecs.PROJECT))


def _distribution_version(entry_point: metadata.EntryPoint) -> str:
    dist = getattr(entry_point, "dist", None)
    return dist.version if dist is not None else "?"


def create_host(
    *,
    builtins: tuple[str, ...] = BUILTIN_PLUGINS,
    autoload: bool | None = None,
    extra: tuple[str, ...] = (),
) -> PluginHost:
    """Load every plugin and fill a fresh registry.

    Args:
        builtins: modules of built-in components.
        autoload: discover entry points of the ``tapkit`` group; default: unless
            ``TAPKIT_DISABLE_PLUGIN_AUTOLOAD=1``.
        extra: more plugin modules (besides ``TAPKIT_PLUGINS``).
    """
    import tapkit

    manager = pluggy.PluginManager(hookspecs.PROJECT)
    manager.add_hookspecs(hookspecs)
    host = PluginHost(manager=manager, registry=Registry())
    if autoload is None:
        autoload = os.environ.get(ENV_DISABLE_AUTOLOAD, "") not in ("1", "true", "yes")

    candidates: list[tuple[str, str, str, object]] = []  # name, module, source, loader
    for module in builtins:
        candidates.append((module, module, "builtin", module))
    if autoload:
        for ep in _entry_points():
            candidates.append((ep.name, ep.value, "entry point", ep))
    env_modules = [m.strip() for m in os.environ.get(ENV_PLUGINS, "").split(",") if m.strip()]
    for module in [*extra, *env_modules]:
        candidates.append((module, module, "env", module))

    loaded: list[tuple[str, ModuleType]] = []
    for name, module_name, source, loader in candidates:
        try:
            if isinstance(loader, metadata.EntryPoint):
                module = loader.load()
                version = _distribution_version(loader)
            else:
                module = importlib.import_module(str(loader))
                version = tapkit.__version__ if source == "builtin" else getattr(
                    module, "__version__", "?"
                )
            if manager.is_registered(module):
                continue
            manager.register(module, name=name)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # a broken plugin (even one calling sys.exit at import)
            # must not break the others
            log.warning("tapkit plugin %r (%s) failed to load: %s", name, module_name, exc)
            host.failures.append(PluginFailure(name, module_name, source, _describe(exc)))
            continue
        host.plugins.append(PluginInfo(name, module_name, version, source))
        loaded.append((name, module))

    while True:  # a misspelt hook name is an error of that plugin alone
        try:
            manager.check_pending()
            break
        except pluggy.PluginValidationError as exc:
            bad = exc.plugin
            name = manager.get_name(bad) or str(bad)
            manager.unregister(bad)
            log.warning("tapkit plugin %r failed to load: %s", name, exc)
            host.plugins = [p for p in host.plugins if p.name != name]
            host.failures.append(PluginFailure(name, name, "hook", _describe(exc)))

    _register_components(host, [module for _, module in loaded])
    return host


def _register_components(host: PluginHost, order: list[ModuleType]) -> None:
    """Call every ``tapkit_register_components`` implementation pluggy knows, plugin by plugin
    in loading order (built-ins first), so that a failure is attributed and isolated.

    The implementations are the hook's (so ``@hookimpl(specname=...)``, ``tryfirst`` and the
    like count), each called through pluggy with only the plugins' own implementations, and
    attributed to the name the plugin was registered under.
    """
    manager = host.manager
    hook = "tapkit_register_components"
    implementers = {id(impl.plugin) for impl in getattr(manager.hook, hook).get_hookimpls()}
    for module in order:
        if not manager.is_registered(module) or id(module) not in implementers:
            continue
        name = manager.get_name(module) or module.__name__
        others = [p for p in manager.get_plugins() if p is not module]
        try:
            # A plugin that raises leaves nothing half-registered (Registry.registering).
            with host.registry.registering(name):
                manager.subset_hook_caller(hook, remove_plugins=others)(registry=host.registry)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # SystemExit included: isolate the plugin
            log.warning("tapkit plugin %r failed to register its components: %s", name, exc)
            host.failures.append(PluginFailure(name, module.__name__, "register", _describe(exc)))
            host.plugins = [p for p in host.plugins if p.name != name]


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


_default_host: PluginHost | None = None


def get_host() -> PluginHost:
    """The process-wide plugin host, created on first use."""
    global _default_host
    if _default_host is None:
        _default_host = create_host()
    return _default_host


def set_host(host: PluginHost | None) -> None:
    """Replace the process-wide host (tests use a fresh one each)."""
    global _default_host
    _default_host = host
