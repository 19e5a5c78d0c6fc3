"""The test-time-optimisation engine: fit a deformation model to a supervision bundle.

:func:`fit` is the reusable piece. It knows no component by name: it takes a built
deformation model, an optional rigidity prior and the loss terms (registered ``loss``
components), the supervision (flows, matches, masks: :mod:`tapkit.preprocess`) and the
frames, and trains :class:`~tapkit.engine.module.TTOModule` with Lightning for
``train.steps`` steps (``null``: a number proportional to the clip's length, and
``interval_growth: null`` a curriculum that reaches its longest interval near the end:
:meth:`~tapkit.engine.config.TrainConfig.resolved`), with

- the ``trainer`` options (accelerator / devices / strategy / precision; ``precision: auto``
  resolved by :mod:`tapkit.engine.precision`);
- checkpoints every ``train.checkpoint_every`` steps into ``<run dir>/checkpoints``
  (``last.ckpt``, atomic) and resume from it (:mod:`tapkit.engine.checkpoint`);
- CSV logs (and TensorBoard when installed) in ``<run dir>/logs/{csv,tensorboard}``, one
  version per attempt;
- SIGINT / SIGTERM: a checkpoint, then :class:`~tapkit.engine.interrupt.TrainingInterrupted`.

Inference of the trained model is :func:`tapkit.engine.inference.track_points`. The
``tto`` tracker (:mod:`tapkit.trackers.tto`) wires both to a run.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.engine.config import RenderConfig, TrainConfig
from tapkit.errors import ConfigError

log = logging.getLogger(__name__)

#: Trainer options the ``trainer`` config node may set (anything else is a config error).
TRAINER_KEYS = ("accelerator", "devices", "strategy", "num_nodes", "precision")


@dataclass
class FitResult:
    """What :func:`fit` returns.

    Attributes:
        module: the trained :class:`~tapkit.engine.module.TTOModule` (``module.model``).
        steps: the optimisation steps training ended at.
        runtime: how it ran (``precision``: asked, ran, why; ``host_allocator``), for
            metrics.json.
    """

    module: Any
    steps: int
    runtime: dict[str, Any] = field(default_factory=dict)
    train: TrainConfig | None = None  # the options trained with (steps, curriculum resolved)


def longest_flow_interval(supervision: Any) -> int:
    """The largest |i - j| among the supervision's flow pairs (0 without any)."""
    return max((abs(int(i) - int(j)) for i, j in supervision.flow_pairs()), default=0)


def supervision_record(supervision: Any) -> dict[str, Any]:
    """What the training was given, for metrics.json: the flow pairs (and the schedule that
    chose them), the match pairs, and what the preprocessing call computed and how long it
    took (near zero for a cache hit)."""
    manifest = getattr(supervision, "manifest", None) or {}
    record: dict[str, Any] = {
        "frames": int(supervision.num_frames),
        "flow_pairs": len(supervision.flow_pairs()),
        "match_pairs": len(supervision.match_pairs()) if hasattr(supervision, "match_pairs")
        else 0,
    }
    for key in ("schedule", "max_interval", "anchor_intervals"):
        if key in manifest:
            record[key] = manifest[key]
    for key in ("computed", "timings"):
        value = getattr(supervision, key, None)
        if value:
            record[key] = {k: (round(v, 3) if isinstance(v, float) else v)
                           for k, v in value.items()}
    return record


def resolve_train(train: TrainConfig, supervision: Any) -> tuple[TrainConfig, dict[str, Any]]:
    """``train`` with ``steps`` and ``interval_growth`` explicit for this clip
    (:meth:`TrainConfig.resolved`), and the record metrics.json keeps of the choice."""
    num_frames, longest = int(supervision.num_frames), longest_flow_interval(supervision)
    resolved = train.resolved(num_frames, longest)
    record = {
        "steps": resolved.steps,
        "steps_rule": ("explicit" if train.steps is not None
                       else f"steps_per_frame {train.steps_per_frame:g} x {num_frames} frames"),
        "start_interval": resolved.start_interval,
        "interval_growth": resolved.interval_growth,
        "interval_rule": ("explicit" if train.interval_growth is not None
                          else f"reach {longest} at {train.interval_reach:g} of the steps"),
        "longest_interval": longest,
    }
    if resolved != train:
        log.info("train: %d steps (%s), interval growth %g (%s)", resolved.steps,
                 record["steps_rule"], resolved.interval_growth, record["interval_rule"])
    return resolved, record


def trainer_options(trainer: dict[str, Any], device: str, train: TrainConfig) -> dict[str, Any]:
    """Keyword arguments for ``lightning.Trainer`` from the ``trainer`` node's options.

    Without options (or with ``accelerator: auto``) the run's resolved device decides.
    ``precision`` defaults to ``train.precision``.

    Raises:
        ConfigError: an option Lightning's Trainer is not given by tapkit.
        DeviceError: GPUs asked for that this machine does not have (the run checks this
            before preprocessing, :func:`~tapkit.components.device.check_trainer`).
    """
    from tapkit.components.device import check_trainer

    node = dict(trainer or {})
    unknown = sorted(set(node) - set(TRAINER_KEYS))
    if unknown:
        raise ConfigError(
            f"trainer has no option(s) {', '.join(unknown)}",
            hint=f"the trainer options are: {', '.join(TRAINER_KEYS)}",
        )
    check_trainer(node)
    options = {"accelerator": "auto", "devices": 1, "strategy": "auto", "num_nodes": 1,
               "precision": train.precision}
    options.update({k: v for k, v in node.items() if v is not None})
    if options["accelerator"] == "auto":
        options["accelerator"] = "gpu" if device.startswith("cuda") else "cpu"
        if device.startswith("cuda:") and options["devices"] == 1:
            options["devices"] = [int(device.split(":")[1])]
    elif options["accelerator"] == "cpu" and device.startswith("cuda"):
        log.warning("trainer=cpu: training on the CPU although %s is available (use "
                    "trainer=gpu)", device)
    return options


def host_allocator(train: TrainConfig, accelerator: str) -> str:
    """Apply ``train.host_allocator`` when training on the CPU; what was done, in words.

    On a GPU the step's buffers live in PyTorch's CUDA caching allocator, so malloc is left
    as it is (:mod:`tapkit.engine.allocator` says why the CPU needs it).

    Raises:
        ConfigError: ``train.host_allocator`` is not a mode.
    """
    from tapkit.engine.allocator import MODES, tune_host_allocator

    if train.host_allocator not in MODES:
        raise ConfigError(f"train.host_allocator={train.host_allocator!r} is not a mode",
                          hint=f"choose one of {', '.join(MODES)}")
    if accelerator != "cpu":
        return f"system (training on {accelerator})"
    return tune_host_allocator(train.host_allocator)


def fit(
    model: Any,
    rigidity: Any,
    terms: Sequence[Any],
    supervision: Any,
    frames: np.ndarray,
    *,
    train: TrainConfig,
    render: RenderConfig,
    run_dir: Path,
    drop_max: bool = True,
    device: str = "cpu",
    trainer: dict[str, Any] | None = None,
    identity: dict[str, Any] | None = None,
    cache_dir: Path | None = None,
    progress: bool = False,
    callbacks: Sequence[Any] = (),
    stage: Callable[[str], contextlib.AbstractContextManager[None]] = (
        lambda name: contextlib.nullcontext()),
) -> FitResult:
    """Train ``model`` on ``supervision`` (or resume), returning the trained module.

    Args:
        model: the deformation model (:class:`~tapkit.components.deformation.DeformationModel`).
        rigidity: the rigidity prior, or None.
        terms: the loss terms (:class:`~tapkit.components.loss.LossTerm`), summed in order.
        supervision: the preprocessing result (``num_frames``, ``flow(i, j)`` ...).
        frames: uint8 [T, H, W, 3], the frames the supervision was computed from.
        train: optimisation and sampling options.
        render: rays and compositing.
        run_dir: checkpoints and logs go below it.
        drop_max: robust means drop the largest residual.
        device: the run's device ("cpu", "cuda[:N]").
        trainer: the ``trainer`` node's options (:data:`TRAINER_KEYS`).
        identity: what else the training depends on (component configs, the clip's content
            hash ...), fingerprinted with the options above: a checkpoint made with another
            identity is refused.
        cache_dir: where the precision probe's result is kept (None: not cached).
        progress: show a progress bar with ETA.
        callbacks: extra Lightning callbacks (tests use one to interrupt).
        stage: a stage timer (``with stage("train"):``).
    """
    import lightning as L
    import torch

    from tapkit.components.loss import combined_sampling
    from tapkit.engine.checkpoint import (
        atomic_checkpoint_io,
        check_checkpoint,
        find_resume_checkpoint,
        fingerprint,
    )
    from tapkit.engine.datamodule import PairDataModule
    from tapkit.engine.interrupt import InterruptGuard
    from tapkit.engine.module import TTOModule
    from tapkit.engine.precision import choose_precision
    from tapkit.engine.progress import TrainProgress
    from tapkit.engine.sampling import PairSampler

    # steps: null / interval_growth: null follow the clip's length (TrainConfig.resolved).
    train, schedule_record = resolve_train(train, supervision)
    options = trainer_options(trainer or {}, device, train)
    # ``auto`` (and the trainer node's copy of it) becomes the precision this machine runs
    # fastest (tapkit.engine.precision); the resolved one is fingerprinted, since the
    # arithmetic differs.
    choice = choose_precision(str(options["precision"]), options["accelerator"], device,
                              cache_dir=cache_dir)
    options["precision"] = choice.precision
    train = replace(train, precision=choice.precision)
    runtime: dict[str, Any] = {"precision": {"requested": choice.requested,
                                             "ran": choice.precision, "reason": choice.reason,
                                             "probe": choice.probe}}
    log.info("precision %s (%s)", choice.precision, choice.reason)
    if train.tf32 and options["accelerator"] in ("gpu", "cuda"):
        torch.set_float32_matmul_precision("high")
    runtime["host_allocator"] = host_allocator(train, options["accelerator"])
    runtime["train_schedule"] = schedule_record
    runtime["supervision"] = supervision_record(supervision)

    stamp = fingerprint({
        "train": train, "render": render, "drop_max": drop_max,
        "loss": {term.name: term.config for term in terms if term.enabled()},
        "clip": [int(supervision.num_frames), int(supervision.height), int(supervision.width)],
        **(identity or {}),
    })
    with stage("train_setup"):
        sampler = PairSampler(supervision, frames, train, combined_sampling(list(terms)))
    datamodule = PairDataModule(sampler, num_workers=train.num_workers)
    module = TTOModule(model, rigidity, list(terms), train, render, drop_max=drop_max,
                       fingerprint=stamp)

    run_dir = Path(run_dir)
    ckpt_path = find_resume_checkpoint(run_dir, train)
    if ckpt_path is not None:
        check_checkpoint(ckpt_path, stamp)
        log.info("resuming from %s", ckpt_path)

    # SIGINT / SIGTERM: checkpoint, stop, and no tracks (tapkit.engine.interrupt).
    guard = InterruptGuard(run_dir / "checkpoints" / "last.ckpt")
    trainer_ = L.Trainer(
        **options,
        max_steps=int(train.steps),
        max_epochs=-1,
        logger=_loggers(run_dir),
        callbacks=[_checkpointing(run_dir, train), guard.callback(), *callbacks,
                   TrainProgress(progress)],
        plugins=[atomic_checkpoint_io()],
        log_every_n_steps=max(1, int(train.log_every)),
        enable_progress_bar=False,  # TrainProgress: Lightning's bar has no total (no ETA)
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        gradient_clip_val=float(train.grad_clip) if train.grad_clip > 0 else None,
        gradient_clip_algorithm="norm",
        deterministic=False,
        default_root_dir=str(run_dir),
    )
    with stage("train"), guard:
        try:
            trainer_.fit(module, datamodule=datamodule,
                         ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)
        except BaseException as error:
            if not guard.stopped_early(error):
                raise
    guard.check(trainer_, int(train.steps))
    if module.nan_skipped:
        log.warning("%d training steps were skipped for a non-finite loss", module.nan_skipped)
    return FitResult(module=module, steps=int(trainer_.global_step), runtime=runtime,
                     train=train)


def _checkpointing(run_dir: Path, train: TrainConfig) -> Any:
    from lightning.pytorch.callbacks import ModelCheckpoint

    return ModelCheckpoint(
        dirpath=str(run_dir / "checkpoints"),
        every_n_train_steps=max(1, int(train.checkpoint_every)),
        save_top_k=0,  # only last.ckpt: the resume source
        save_last=True,
        enable_version_counter=False,
    )


def _loggers(run_dir: Path) -> list[Any]:
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    # One version folder per attempt, so a resumed run keeps the logs of the first.
    loggers: list[Any] = [CSVLogger(str(run_dir / "logs"), name="csv")]
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return loggers
    loggers.append(TensorBoardLogger(str(run_dir / "logs"), name="tensorboard"))
    return loggers
