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
        return [
            f"{kind}={info['name']} ran instead of {kind}={info['requested']}: {info['reason']}"
            for kind, info in self.ran.items()
            if "requested" in info
        ]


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
    """

    cfg: DictConfig
    clip: Clip
    registry: Registry
    run_dir: Path
    cache_dir: Path
    device: str
    components: ComponentRecord = field(default_factory=ComponentRecord)
    timer: StageTimer = field(default_factory=StageTimer)
    _supervision: Any = None
    _built: dict[str, Any] = field(default_factory=dict)

    def build(self, kind: str, **kwargs: Any) -> Any:
        """Build the ``kind`` component the config names (``None`` for a ``none`` option).

        Weighted components whose checkpoint is missing are replaced by their ``fallback``
        (logged as a warning and recorded); without a fallback the missing-weights error
        stops the run. Flow, matcher and mask components are built once and reused.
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
            info = component.describe() if component is not None else {"name": config.name}
        except MissingWeights as missing:
            name = self._first_available_fallback(kind, missing.fallback)
            if name is None:
                raise
            log.warning(
                "%s=%s: %s -- running %s=%s instead (set %s.fallback=null to make this an error)",
                kind, config.name, missing.message, kind, name, kind,
            )
            fallback = self.registry.config_of(kind, {"name": name})
            component = self.registry.build(kind, fallback, **extra)
            info = component.describe() if component is not None else {"name": fallback.name}
            info.update(requested=config.name, reason=missing.message)
        self.components.record(kind, info)
        if kind in ("flow", "matcher", "mask"):
            self._built[kind] = component
        return component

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
        self.components.record(kind, {"name": str(node.get("name", target)), "target": target})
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
