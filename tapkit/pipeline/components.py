"""Building a run's components: the one place a component is instantiated, with the record
of what ran and every substitution (never silent).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from tapkit.registry import RUNTIME_ARGS, SUPERVISORS, Registry

log = logging.getLogger(__name__)


@dataclass
class StageTimer:
    """Wall time per stage (seconds), written into metrics.json."""

    seconds: dict[str, float] = field(default_factory=dict)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        log.info("stage %s ...", name)
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            self.seconds[name] = self.seconds.get(name, 0.0) + elapsed
            log.info("stage %s done in %.1f s", name, elapsed)


@dataclass
class ComponentRecord:
    """Which components actually ran, and every substitution (never silent)."""

    ran: dict[str, Any] = field(default_factory=dict)

    def record(self, kind: str, info: Any) -> None:
        self.ran[kind] = info

    def substitutions(self) -> list[str]:
        lines = []
        for kind, info in self.ran.items():
            if isinstance(info, dict) and "requested" in info:
                asked = f"{kind}={info['requested']}"
                # The reason usually starts with "<kind>=<requested>:" already.
                reason = str(info["reason"]).removeprefix(f"{asked}: ")
                lines.append(f"{kind}={info['name']} ran instead of {asked}: {reason}")
        return lines


class ComponentBuilder:
    """Builds the components a run's settings name, once each.

    A weighted component whose ``checkpoint: auto`` file is missing is replaced by its
    ``fallback`` (a warning with the download hint, and a record with ``requested`` and
    ``reason`` in metrics.json); with ``fallback: null``, or for a path the user gave, the
    missing-weights error stops the run. Weight-free supervisors are recorded with
    ``checkpoint: "none"``.

    Args:
        registry: the component registry.
        configs: kind -> validated config (:attr:`RunSettings.components`).
        loss_terms: the loss terms' configs (kind ``loss`` builds them all, as a list).
        device: the run's device, given to supervisors whose ``device`` is ``auto``.
        clip_has_masks: the clip came with masks (a ``files`` mask fallback is usable).
    """

    def __init__(self, registry: Registry, configs: dict[str, Any], loss_terms: tuple = (),
                 device: str = "cpu", clip_has_masks: bool = False) -> None:
        self.registry = registry
        self.configs = configs
        self.loss_terms = loss_terms
        self.device = device
        self.clip_has_masks = clip_has_masks
        self.record = ComponentRecord()
        self._built: dict[str, Any] = {}

    def build(self, kind: str, **runtime: Any) -> Any:
        """The ``kind`` component (``None`` for a ``none`` option; kind ``loss``: the list of
        loss terms). ``runtime``: the kind's run-time arguments (:data:`RUNTIME_ARGS`)."""
        from tapkit.components.weights import MissingWeights
        from tapkit.errors import ConfigError

        if kind in self._built:
            return self._built[kind]
        if kind == "loss":
            terms = [self.registry.build("loss", config) for config in self.loss_terms]
            on = {t.name: t.describe() for t in terms if t.enabled()}
            self.record.record("loss", {"name": ",".join(on), "terms": on})
            self._built[kind] = terms
            return terms
        config = self.configs.get(kind)
        if config is None:
            raise ConfigError(f"the config has no {kind!r} node", hint=f"add {kind}=<name>")
        if kind in SUPERVISORS:
            device = getattr(config, "device", "auto")
            runtime.setdefault("device", self.device if device in (None, "auto") else device)
        unknown = sorted(set(runtime) - set(RUNTIME_ARGS.get(kind, ())))
        if unknown:
            raise TypeError(f"{kind} components take no run-time argument {unknown}")
        if not hasattr(config, "__dataclass_fields__"):  # <kind>._target_: the user's class
            return self._keep(kind, self._build_custom(kind, config, runtime))
        try:
            component = self.registry.build(kind, config, **runtime)
            info = self._describe(kind, component, config.name)
        except MissingWeights as missing:
            name = self._first_available_fallback(kind, missing.fallback)
            if name is None:
                raise
            # The message already starts with "<kind>=<name>:".
            log.warning(
                "%s -- running %s=%s instead (set %s.fallback=null to make this an error)"
                "\n  hint: %s", missing.message, kind, name, kind, missing.hint,
            )
            fallback = self.registry.config_of(kind, {"name": name})
            component = self.registry.build(kind, fallback, **runtime)
            info = self._describe(kind, component, fallback.name)
            info.update(requested=config.name, reason=missing.message)
        self.record.record(kind, info)
        return self._keep(kind, component)

    def _keep(self, kind: str, component: Any) -> Any:
        self._built[kind] = component
        return component

    @staticmethod
    def _describe(kind: str, component: Any, name: str) -> dict[str, Any]:
        """The component's ``describe()``; a ``none`` supervisor has no checkpoint either."""
        if component is not None:
            return dict(component.describe())
        info: dict[str, Any] = {"name": name}
        if kind in SUPERVISORS:
            info["checkpoint"] = "none"
        return info

    def _first_available_fallback(self, kind: str, fallback: str | None) -> str | None:
        """The first usable name of a comma-separated fallback list ("files,color"): mask
        files are usable only when the clip came with masks."""
        for name in (n.strip() for n in (fallback or "").split(",")):
            if not name:
                continue
            if kind == "mask" and name == "files" and not self.clip_has_masks:
                continue
            return name
        return None

    def _build_custom(self, kind: str, node: Any, runtime: dict[str, Any]) -> Any:
        """``<kind>._target_=pkg.Class`` with ``allow_custom_targets=true``: the user opted in
        to importing and calling an arbitrary class with the node (as a DictConfig)."""
        from omegaconf import OmegaConf

        from tapkit.registry import resolve_target

        target = str(node["_target_"])
        rest = OmegaConf.create({k: v for k, v in node.items() if k != "_target_"})
        log.warning("%s: building custom target %s (allow_custom_targets=true)", kind, target)
        component = resolve_target(target)(rest, **runtime)
        # The node's name is the option it was composed from (flow: dis), not what ran.
        info = dict(component.describe()) if hasattr(component, "describe") else {"name": target}
        self.record.record(kind, {**info, "target": target})
        return component
