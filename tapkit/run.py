"""One tapkit run: load the clip, build the components, track, score, write the outputs.

:func:`run` is what ``python -m tapkit`` calls with the composed config. A tracker sees the
run through :class:`RunContext`: the clip at working resolution, the registry-backed
:meth:`RunContext.build` (the one place components are instantiated, with weight fallbacks
recorded), the cached supervision, the run dir and a stage timer.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from tapkit.errors import ConfigError
from tapkit.registry import Registry
from tapkit.types import Clip, Queries, Tracks

log = logging.getLogger(__name__)

#: Kinds a run builds from the config node of the same name.
COMPONENT_KINDS = ("flow", "matcher", "mask", "deformation", "rigidity", "tracker")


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

    ran: dict[str, dict[str, Any]] = field(default_factory=dict)

    def record(self, kind: str, info: dict[str, Any]) -> None:
        self.ran[kind] = dict(info)

    def substitutions(self) -> list[str]:
        lines = []
        for kind, info in self.ran.items():
            if "requested" in info:
                asked = f"{kind}={info['requested']}"
                # The reason usually starts with "<kind>=<requested>:" already.
                reason = str(info["reason"]).removeprefix(f"{asked}: ")
                lines.append(f"{kind}={info['name']} ran instead of {asked}: {reason}")
        return lines


@dataclass
class RunContext:
    """Everything a tracker needs about the run.

    Attributes:
        cfg: the full composed configuration.
        clip: the clip at working resolution (what the tracker tracks in).
        registry: the component registry.
        run_dir: the run's output folder (Hydra's run dir).
        cache_dir: the preprocessing cache root.
        device: "cpu" or "cuda[:N]", resolved.
        components: the record of what ran (written into metrics.json).
        timer: wall time per stage.
        runtime: how the process was set up for the work (e.g. ``host_allocator``),
            written into metrics.json.
    """

    cfg: DictConfig
    clip: Clip
    registry: Registry
    run_dir: Path
    cache_dir: Path
    device: str
    components: ComponentRecord = field(default_factory=ComponentRecord)
    timer: StageTimer = field(default_factory=StageTimer)
    runtime: dict[str, Any] = field(default_factory=dict)
    _supervision: Any = None
    _built: dict[str, Any] = field(default_factory=dict)

    def build(self, kind: str, **kwargs: Any) -> Any:
        """Build the ``kind`` component the config names (``None`` for a ``none`` option).

        A weighted component whose ``checkpoint: auto`` file is missing is replaced by its
        ``fallback`` (a warning with the download hint, and a record with ``requested`` and
        ``reason`` in metrics.json); with ``fallback: null``, or for a path the user gave, the
        missing-weights error stops the run. Weight-free supervisors are recorded with
        ``checkpoint: "none"``. Flow, matcher and mask components are built once and reused.
        """
        from tapkit.components.weights import MissingWeights

        if kind in self._built:
            return self._built[kind]
        node = self.cfg.get(kind)
        if node is None:
            raise ConfigError(f"the config has no {kind!r} node", hint=f"add {kind}=<name>")
        if "_target_" in node and self.cfg.get("allow_custom_targets", False):
            return self._build_custom(kind, node, kwargs)
        config = self.registry.config_of(kind, node)
        extra = dict(kwargs)
        if kind in ("flow", "matcher", "mask"):
            device = getattr(config, "device", "auto")
            extra.setdefault("device", self.device if device in (None, "auto") else device)
        try:
            component = self.registry.build(kind, config, **extra)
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
            component = self.registry.build(kind, fallback, **extra)
            info = self._describe(kind, component, fallback.name)
            info.update(requested=config.name, reason=missing.message)
        self.components.record(kind, info)
        if kind in ("flow", "matcher", "mask"):
            self._built[kind] = component
        return component

    @staticmethod
    def _describe(kind: str, component: Any, name: str) -> dict[str, Any]:
        """The component's ``describe()``; a ``none`` supervisor has no checkpoint either."""
        if component is not None:
            return dict(component.describe())
        info: dict[str, Any] = {"name": name}
        if kind in ("flow", "matcher", "mask"):
            info["checkpoint"] = "none"
        return info

    def _first_available_fallback(self, kind: str, fallback: str | None) -> str | None:
        """The first usable name of a comma-separated fallback list ("files,color"): mask
        files are usable only when the clip came with masks."""
        for name in (n.strip() for n in (fallback or "").split(",")):
            if not name:
                continue
            if kind == "mask" and name == "files" and self.clip.masks is None:
                continue
            return name
        return None

    def _build_custom(self, kind: str, node: Any, kwargs: dict[str, Any]) -> Any:
        """``<kind>._target_=pkg.Class`` with ``allow_custom_targets=true``: the user opted in
        to importing and calling an arbitrary class with the node (as a DictConfig)."""
        from tapkit.registry import resolve_target

        target = str(node["_target_"])
        rest = OmegaConf.create({k: v for k, v in node.items() if k != "_target_"})
        log.warning("%s: building custom target %s (allow_custom_targets=true)", kind, target)
        component = resolve_target(target)(rest, **kwargs)
        # The node's name is the option it was composed from (flow: dis), not what ran.
        info = dict(component.describe()) if hasattr(component, "describe") else {"name": target}
        self.components.record(kind, {**info, "target": target})
        if kind in ("flow", "matcher", "mask"):
            self._built[kind] = component
        return component

    def supervision(self) -> Any:
        """The cached preprocessing of the clip (flows, matches, masks), computed once."""
        if self._supervision is None:
            from tapkit.preprocess import PreprocessConfig, preprocess

            config = OmegaConf.to_object(
                OmegaConf.merge(OmegaConf.structured(PreprocessConfig), self.cfg.preprocess)
            )
            flow = self.build("flow")
            matcher = self.build("matcher")
            masks = self.build("mask")
            with self.timer.stage("preprocess"):
                self._supervision = preprocess(
                    self.clip, flow, matcher, masks, config, self.cache_dir,
                    progress=bool(self.cfg.get("progress", True)),
                )
        return self._supervision

    def tool_masks(self) -> np.ndarray | None:
        """bool [T, H, W] tool masks from the mask component (None for mask=none)."""
        provider = self.build("mask")
        if provider is None:
            return None
        return provider(self.clip)


def track(context: RunContext, queries: Queries) -> Tracks:
    """Build the tracker the config names and track ``queries`` (working-resolution pixels)."""
    tracker = context.build("tracker")
    with context.timer.stage("track"):
        return tracker.track(context, queries)
