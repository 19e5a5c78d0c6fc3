"""The component registry: (kind, name) -> config dataclass + dotted target.

Plugins fill it through the ``tapkit_register_components`` hook (:mod:`tapkit.hookspecs`);
the engine builds components from it (:func:`Registry.build`), which is the one place a
component class is imported and instantiated. A config node names its component with a
``name`` field; its other fields are validated against the component's dataclass.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, OmegaConf

from tapkit.errors import ConfigError
from tapkit.validate import validate_object

#: The component kinds, with what each one does.
KINDS: dict[str, str] = {
    "flow": "optical-flow supervisor between frame pairs",
    "matcher": "long-range matcher between distant frames",
    "mask": "instrument (tool) mask provider",
    "deformation": "deformation model: frame <-> canonical bijection and canonical field",
    "rigidity": "rigidity prior on lifted 3-D tool points",
    "tracker": "a complete tracking method (test-time optimisation or a direct tracker)",
    "loss": "a loss term of test-time optimisation (its weight schedule, sampling and compute)",
}

#: Kinds built from the config node of the same name (``flow: {name: dis, ...}``); the
#: ``loss`` node holds one node per registered term instead (``loss.<term>``).
BUILT_FROM_NODES = ("flow", "matcher", "mask", "deformation", "rigidity", "tracker")
#: Kinds that supervise test-time optimisation from the clip: built once per run, given the
#: run's device, and recorded with ``checkpoint: "none"`` when weight-free.
SUPERVISORS = ("flow", "matcher", "mask")
#: Run-time arguments each kind's constructor takes besides its config.
RUNTIME_ARGS: dict[str, tuple[str, ...]] = {
    "flow": ("device",), "matcher": ("device",), "mask": ("device",),
    "deformation": ("num_frames",),
}


@dataclass(frozen=True)
class ComponentSpec:
    """One registered component.

    Attributes:
        kind: one of :data:`KINDS`.
        name: the option name (``flow=<name>``).
        config: the config dataclass; its defaults are the component's defaults.
        target: dotted path of the class (or factory) called as ``target(config)``; ``None``
            for the ``none`` option of an optional kind, which builds to ``None``.
        plugin: the name of the plugin that registered it.
        description: one line for listings.
    """

    kind: str
    name: str
    config: type
    target: str | None
    plugin: str
    description: str = ""


class Registry:
    """kind -> name -> :class:`ComponentSpec`."""

    def __init__(self) -> None:
        self._specs: dict[str, dict[str, ComponentSpec]] = {kind: {} for kind in KINDS}
        self._current_plugin = "?"

    # Registration -------------------------------------------------------------------------

    def add(
        self,
        kind: str,
        name: str,
        config: type,
        target: str | None,
        description: str = "",
    ) -> None:
        """Register a component; called from ``tapkit_register_components`` hooks.

        Raises:
            ConfigError: unknown kind, a config that is not a dataclass, or a name already
                taken (naming both plugins).
        """
        if kind not in KINDS:
            raise ConfigError(
                f"plugin {self._current_plugin!r} registers component {name!r} of unknown "
                f"kind {kind!r}",
                hint=f"the kinds are: {', '.join(KINDS)}",
            )
        if not dataclasses.is_dataclass(config):
            raise ConfigError(
                f"plugin {self._current_plugin!r}: the config of {kind}={name} must be a "
                f"dataclass, got {config!r}"
            )
        existing = self._specs[kind].get(name)
        if existing is not None:
            raise ConfigError(
                f"component {kind}={name} is registered twice: by plugin {existing.plugin!r} "
                f"and by plugin {self._current_plugin!r}",
                hint="uninstall one of the two plugins, or rename one component",
            )
        self._specs[kind][name] = ComponentSpec(
            kind, name, config, target, self._current_plugin, description
        )

    @contextlib.contextmanager
    def registering(self, plugin: str) -> Iterator[None]:
        """Registrations inside are ``plugin``'s; if the block raises, everything it added is
        dropped (a failing plugin leaves no half-registered components) and the error goes on.
        """
        self._current_plugin = plugin
        snapshot = {kind: dict(specs) for kind, specs in self._specs.items()}
        try:
            yield
        except BaseException:
            self._specs = snapshot
            raise
        finally:
            self._current_plugin = "?"

    def remove_plugin(self, plugin: str) -> None:
        """Drop every component ``plugin`` registered (it failed after registering)."""
        for specs in self._specs.values():
            for name in [n for n, spec in specs.items() if spec.plugin == plugin]:
                del specs[name]

    # Lookup -------------------------------------------------------------------------------

    def names(self, kind: str) -> list[str]:
        """The registered names of a kind, sorted."""
        self._check_kind(kind)
        return sorted(self._specs[kind])

    def get(self, kind: str, name: str) -> ComponentSpec:
        """The spec of ``kind=name``.

        Raises:
            ConfigError: the name is unknown; the message lists the available ones.
        """
        self._check_kind(kind)
        try:
            return self._specs[kind][name]
        except KeyError:
            available = ", ".join(self.names(kind)) or "(none)"
            raise ConfigError(
                f"unknown {kind} component {name!r}",
                hint=f"available {kind} components: {available}; "
                "`python -m tapkit plugins` lists them with their plugins",
            ) from None

    def names_in_order(self, kind: str) -> list[str]:
        """The registered names of a kind in registration order (built-ins first): the order
        the engine sums loss terms in, which fixes the float sum."""
        self._check_kind(kind)
        return list(self._specs[kind])

    def specs(self) -> list[ComponentSpec]:
        return [spec for kind in KINDS for spec in self._specs[kind].values()]

    def _check_kind(self, kind: str) -> None:
        if kind not in KINDS:
            raise ConfigError(f"unknown component kind {kind!r}", hint=f"kinds: {', '.join(KINDS)}")

    # Building -----------------------------------------------------------------------------

    def config_of(self, kind: str, node: Any, key: str | None = None,
                  size: str | None = None) -> Any:
        """Validate a config node (dict, DictConfig or dataclass) into its dataclass.

        The node's ``name`` selects the component. Unknown fields and wrong types are
        reported with the component and field named; ``key`` is the node's place in the
        composed config (default: the kind, e.g. ``flow``; a loss term: ``loss.<term>``).
        ``size`` is the run's size: the fields the component leaves ``None`` are filled from
        its size table (:meth:`~tapkit.components.base.ComponentConfig.sized`).
        """
        key = key or kind
        if dataclasses.is_dataclass(node) and not isinstance(node, type):
            return node
        if isinstance(node, DictConfig):
            node = OmegaConf.to_container(node, resolve=True)
        if not isinstance(node, dict) or "name" not in node:
            raise ConfigError(f"the {kind} config must be a mapping with a 'name' field, got {node!r}")
        node = dict(node)
        if "_target_" in node:
            node.pop("_target_")
            raise ConfigError(
                f"{kind}._target_ is set: tapkit builds only registered components",
                hint=f"register your class as a {kind} component in a plugin (docs/plugins.md)",
            )
        spec = self.get(kind, node["name"])
        fields = {f.name for f in dataclasses.fields(spec.config)}
        unknown = sorted(set(node) - fields)
        if unknown:
            raise ConfigError(
                f"{kind}={spec.name} has no option(s) {', '.join(unknown)}",
                hint=f"its options are: {', '.join(sorted(fields))}",
            )
        try:
            merged = OmegaConf.merge(OmegaConf.structured(spec.config), node)
            config = OmegaConf.to_object(merged)
        except Exception as exc:  # omegaconf's validation errors
            message = str(getattr(exc, "msg", exc)).splitlines()[0]
            raise ConfigError(f"bad value in the {kind}={spec.name} config: {message}",
                              hint=f"its options are: {', '.join(sorted(fields))}") from None
        if hasattr(config, "sized"):
            config = config.sized(size)
        # The same checks for every component, a plugin's included: its rules and its
        # dataclass's validate() (tapkit.validate).
        validate_object(config, key)
        return config

    def build(self, kind: str, node: Any, **kwargs: Any) -> Any:
        """Instantiate the component a config node names; ``None`` for a ``none`` option.

        Args:
            kind: the component kind.
            node: the config node (its ``name`` selects the component).
            **kwargs: run-time arguments the kind's constructor takes besides its config
                (e.g. ``num_frames`` for a deformation model).
        """
        config = self.config_of(kind, node)
        spec = self.get(kind, config.name)
        if spec.target is None:
            return None
        return resolve_target(spec.target)(config, **kwargs)


def resolve_target(dotted: str) -> Any:
    """Import ``package.module.Attribute`` and return the attribute."""
    module_name, _, attr = dotted.rpartition(".")
    try:
        module = importlib.import_module(module_name)
        return getattr(module, attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(
            f"cannot import component class {dotted!r}: {exc}",
            hint="is the plugin that provides it installed in this environment?",
        ) from exc
