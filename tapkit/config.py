"""Hydra configuration: the schema of the top-level nodes and the component options.

Every registered component appears as an option of its group (``flow=dis``,
``matcher=loftr``...), stored in Hydra's ConfigStore from its config dataclass, so the
dataclass is the single source of its options and an installed plugin's components show up
with no YAML of their own. The YAML tree in ``conf/`` holds what is not a component: the
primary config, methods, data sources, presets, trainers, experiments and Hydra settings.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore

from tapkit.engine.config import LossOptions, RenderConfig, TrainConfig
from tapkit.plugins import PluginHost
from tapkit.registry import BUILT_FROM_NODES, Registry


@dataclass
class EvalConfig:
    """How tracks are scored against ground truth (tapkit.eval.protocol)."""

    protocol: str = "tapvid_first"  # "tapvid_first" (official TAP-Vid) or "surgmotion_paper"
    oob_rule: str = "fixed"  # paper protocol only: "fixed" or "reference" (its buggy OOB test)
    temporal_coherence: bool = True  # also report OmniMotion's temporal coherence


@dataclass
class OutputConfig:
    """What a run writes besides tracks.npz and metrics.json."""

    overlay: bool = True  # overlay.mp4: tracks, trails, occluded points as "+"
    trail: int = 10  # trail length in frames
    contact_sheet: bool = False  # sheet.png: a few frames with tracks
    dense_grid: int = 0  # > 0: also export dense tracks of a grid with this step (pixels)


def _preprocess_schema() -> type:
    from tapkit.preprocess.config import PreprocessConfig

    return PreprocessConfig


def loss_schema(registry: Registry) -> type:
    """The ``loss`` node's dataclass: :class:`LossOptions` plus one field per registered loss
    term (``loss.<term>``, its config dataclass), so a plugin's term is configured like a
    built-in one (``loss.<term>.value=1``) and an unknown key is still a composition error."""
    fields = [(name, registry.get("loss", name).config,
               field(default_factory=registry.get("loss", name).config))
              for name in registry.names_in_order("loss")]
    return dataclasses.make_dataclass("LossSchema", fields, bases=(LossOptions,))


def register_configs(host: PluginHost, store: ConfigStore | None = None) -> None:
    """Put the schema and every registered component into Hydra's ConfigStore."""
    store = store or ConfigStore.instance()
    register_resolvers()
    loss_type = loss_schema(host.registry)

    @dataclass
    class Schema:
        seed: int = 0
        device: str = "auto"
        debug: bool = False
        progress: bool = True
        cache_dir: str = "~/.cache/tapkit"
        size: str = "paper"  # the components' size row (set by preset=: paper, fast, test)
        allow_custom_targets: bool = False
        # Groups: filled by the defaults list (component dataclasses, data YAML).
        data: Any = None
        flow: Any = None
        matcher: Any = None
        mask: Any = None
        deformation: Any = None
        rigidity: Any = None
        tracker: Any = None
        trainer: Any = None
        train: TrainConfig = field(default_factory=TrainConfig)
        render: RenderConfig = field(default_factory=RenderConfig)
        preprocess: _preprocess_schema() = field(  # type: ignore[valid-type]
            default_factory=_preprocess_schema()
        )
        eval: EvalConfig = field(default_factory=EvalConfig)
        output: OutputConfig = field(default_factory=OutputConfig)

    # The loss node's type is made from the registry (a real type, not an annotation string).
    schema = dataclasses.make_dataclass(
        "Schema", [("loss", loss_type, field(default_factory=loss_type))], bases=(Schema,))
    store.store(name="tapkit_schema", node=schema)
    for spec in host.registry.specs():
        if spec.kind in BUILT_FROM_NODES:  # loss terms are fields of the loss node instead
            store.store(group=spec.kind, name=spec.name, node=spec.config, provider=spec.plugin)


def run_name(override_dirname: str) -> str:
    """The last part of a run dir: the overrides, or "default" when there are none (so that
    no run dir is the parent of another)."""
    import hashlib

    name = override_dirname.replace("/", "_") or "default"
    if len(name) > 120:  # file-name limits: keep a readable head and a hash of the rest
        name = name[:100] + "-" + hashlib.sha256(name.encode()).hexdigest()[:12]
    return name


def register_resolvers() -> None:
    """OmegaConf resolvers the config tree uses (idempotent)."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver("tapkit_run_name"):
        OmegaConf.register_new_resolver("tapkit_run_name", run_name)


def conf_dir() -> Path:
    """The primary config folder (``conf/``, shipped inside the package as tapkit/conf)."""
    return Path(__file__).resolve().parent / "conf"
