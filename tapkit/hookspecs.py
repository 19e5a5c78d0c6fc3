"""Every hook a tapkit plugin can implement.

A plugin is a module listed under the ``tapkit`` entry-point group (or named in the
``TAPKIT_PLUGINS`` environment variable, comma-separated). It implements any of the hooks
below, decorated with :data:`hookimpl`::

    from tapkit.hookspecs import hookimpl

    @hookimpl
    def tapkit_register_components(registry):
        registry.add("matcher", "orb", OrbConfig, "my_pkg._core.OrbMatcher")

Hooks only discover and register: none of them is called inside a training step. Plugin
modules should import nothing heavy (no torch at import time); the component class lives in
its own module, named by a dotted string, and is imported when a run builds it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from tapkit.registry import Registry

#: The project name of tapkit's hooks and its entry-point group.
PROJECT = "tapkit"

hookspec = pluggy.HookspecMarker(PROJECT)
#: Decorate hook implementations with this.
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def tapkit_register_components(registry: Registry) -> None:
    """Register the plugin's components.

    Called once per plugin manager, after all plugins are loaded: plugin by plugin, built-ins
    first, so that a plugin whose implementation raises is reported and its half-made
    registrations dropped while the others keep theirs. Any implementation pluggy recognises
    counts, e.g. ``@hookimpl(specname="tapkit_register_components") def register(registry)``.

    Args:
        registry: call ``registry.add(kind, name, config_dataclass, "dotted.Target",
            description)`` for each component. ``kind`` is one of ``flow``, ``matcher``,
            ``mask``, ``deformation``, ``rigidity``, ``tracker``, ``loss``; ``name`` is the
            option name used on the command line (``matcher=<name>``; a loss term:
            ``loss.<name>``); the config dataclass holds every
            option with its default and must have a ``name`` field defaulting to ``name``;
            the target is called as ``Target(config, **runtime_args)``.

    Returns:
        Nothing. Registering a (kind, name) that another plugin already registered is an
        error that names both plugins.
    """


@hookspec
def tapkit_config_searchpath() -> list[str] | None:
    """Add Hydra config search paths (e.g. ``"pkg://my_plugin.conf"``).

    Called once when the command line starts. Use it to ship presets, data options,
    methods or experiments as YAML. Components themselves need no YAML: each registered
    component appears as an option of its group, built from its config dataclass.

    Returns:
        A list of search-path strings, or ``None``.
    """
