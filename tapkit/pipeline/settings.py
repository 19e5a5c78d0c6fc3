"""The edge of a run: the composed config becomes typed settings once.

Everything after :meth:`RunSettings.from_config` reads these objects, never the DictConfig:
the validation (:func:`tapkit.validate.validate_run`) and the conversion are one pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tapkit.validate import validate_run


def run_dir_of(cfg: Any) -> Path:
    """Hydra's output dir for this job (the current dir outside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except (ValueError, ImportError):
        return Path.cwd()


def method_name(cfg: Any) -> str:
    """The ``+method=`` choice of a Hydra run, else the tracker's name."""
    try:
        from hydra.core.hydra_config import HydraConfig

        choice = HydraConfig.get().runtime.choices.get("method")
        if choice:
            return str(choice)
    except (ValueError, ImportError):
        pass
    tracker = cfg.get("tracker")
    return str(tracker.get("name", "?")) if tracker is not None else "?"


@dataclass(frozen=True)
class RunSettings:
    """One run's settings, typed and validated.

    Attributes:
        method: the method's name (``+method=`` or the tracker's).
        seed: the run seed (numpy, torch and Python's RNGs; train.seed draws the batches).
        device: "cpu" or "cuda[:N]", resolved.
        cache_dir: the cache root (``<cache_dir>/preprocess``: the supervision cache).
        run_dir: the run's output folder.
        progress: show progress bars.
        debug: show tracebacks of tapkit errors.
        allow_custom_targets: ``<kind>._target_`` nodes may name arbitrary classes.
        components: kind -> config dataclass (see :class:`~tapkit.validate.ValidConfig`).
        loss_terms: the loss terms' configs, in registration order.
        drop_max: ``loss.drop_max``.
        data, train, render, preprocess, eval, output: those nodes' dataclasses.
        trainer: the ``trainer`` node's options.
        config: the composed config itself, only to be saved with the run (config.yaml).
    """

    method: str
    seed: int
    device: str
    cache_dir: Path
    run_dir: Path
    progress: bool
    debug: bool
    allow_custom_targets: bool
    components: dict[str, Any]
    loss_terms: tuple[Any, ...]
    drop_max: bool
    data: Any
    train: Any
    render: Any
    preprocess: Any
    eval: Any
    output: Any
    trainer: dict[str, Any]
    config: Any

    @classmethod
    def from_config(cls, cfg: Any, registry: Any, run_dir: Path | None = None) -> RunSettings:
        """Validate ``cfg`` and make it typed (no data is read, nothing is written).

        Raises:
            ConfigError: the first bad setting, named (:func:`tapkit.validate.validate_run`).
        """
        from tapkit.components.device import resolve_device

        valid = validate_run(cfg, registry)
        return cls(
            method=method_name(cfg),
            seed=int(cfg.seed),
            device=resolve_device(str(cfg.get("device", "auto"))),
            cache_dir=Path(str(cfg.cache_dir)).expanduser(),
            run_dir=Path(run_dir) if run_dir is not None else run_dir_of(cfg),
            progress=bool(cfg.get("progress", True)),
            debug=bool(cfg.get("debug", False)),
            allow_custom_targets=bool(cfg.get("allow_custom_targets", False)),
            components=valid.components, loss_terms=valid.loss_terms, drop_max=valid.drop_max,
            data=valid.data, train=valid.train, render=valid.render,
            preprocess=valid.preprocess, eval=valid.eval, output=valid.output,
            trainer=valid.trainer, config=cfg,
        )

    @property
    def preprocess_cache(self) -> Path:
        """The supervision cache's folder."""
        return self.cache_dir / "preprocess"
