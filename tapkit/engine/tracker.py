"""Test-time optimisation as a tracker (component ``tracker=tto``): OmniMotion and SurgMotion.

:meth:`TTOTracker.track` runs the whole method on the run's clip:

1. the cached supervision (``context.supervision()``: flows, matches, tool masks);
2. the deformation model and rigidity prior, built through ``context.build`` (the one place
   components are instantiated) after seeding everything with ``train.seed``;
3. Lightning training (:class:`~tapkit.engine.module.TTOModule` on
   :class:`~tapkit.engine.data.PairDataModule`) for ``train.steps`` steps, with the
   ``trainer`` node's accelerator / devices / strategy / precision, checkpoints every
   ``train.checkpoint_every`` steps into ``<run dir>/checkpoints`` (``last.ckpt``), CSV logs
   (and TensorBoard when installed) into ``<run dir>/logs/{csv,tensorboard}/version_<n>``,
   one version per attempt;
4. inference of the queries (:func:`~tapkit.engine.inference.track_points`).

Resume: when ``<run dir>/checkpoints/last.ckpt`` exists (or ``train.resume_from`` names a
checkpoint or run dir), training continues from it, and, because every random draw of a step
is a function of (seed, rank, step), the final tracks equal those of an uninterrupted run
(on the CPU, bit for bit). A checkpoint made with a different configuration is refused. A
finished run resumed is not trained again: only inference runs. Checkpoints are loaded with
``weights_only=True``.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from tapkit.builtin.config import TTOConfig
from tapkit.components.tracker import Tracker
from tapkit.engine.config import LossConfig, RenderConfig, TrainConfig
from tapkit.engine.finite import check_finite_tracks
from tapkit.engine.precision import choose_precision
from tapkit.errors import ConfigError
from tapkit.types import Queries, Tracks

if TYPE_CHECKING:
    from tapkit.run import RunContext

log = logging.getLogger(__name__)

#: Trainer options the ``trainer`` config node may set (anything else is a config error).
TRAINER_KEYS = ("accelerator", "devices", "strategy", "num_nodes", "precision")


def node_to(dataclass_type: type, node: Any) -> Any:
    """A config node (DictConfig, dict, dataclass or None) as ``dataclass_type``, validated."""
    if node is None:
        return dataclass_type()
    if isinstance(node, dataclass_type):
        return node
    # Resolve interpolations (``train.seed: ${seed}``) in the node's own config first.
    merged = OmegaConf.merge(OmegaConf.structured(dataclass_type), _plain(node))
    return OmegaConf.to_object(merged)


def configs_of(cfg: DictConfig) -> tuple[TrainConfig, LossConfig, RenderConfig]:
    """The ``train``, ``loss`` and ``render`` nodes as dataclasses."""
    return (
        node_to(TrainConfig, cfg.get("train")),
        node_to(LossConfig, cfg.get("loss")),
        node_to(RenderConfig, cfg.get("render")),
    )


def fingerprint(cfg: DictConfig, train: TrainConfig, loss: LossConfig, render: RenderConfig,
                num_frames: int, height: int, width: int, clip_hash: str | None = None) -> str:
    """A hash of everything a checkpoint's training depends on (not the options that only
    affect logging, checkpoint frequency, resuming or inference).

    ``clip_hash`` (:func:`clip_content_hash`) stands for the clip's content: frames replaced
    in the same folder, at the same size, make another fingerprint, so a checkpoint trained on
    the old frames is refused rather than resumed."""
    train_part = {k: v for k, v in asdict(train).items()
                  if k not in ("checkpoint_every", "log_every", "resume", "resume_from",
                               "num_workers", "preload_max_mb", "lazy_cache_pairs",
                               "host_allocator")}
    # Inference-only render options do not change what was trained.
    render_part = {k: v for k, v in asdict(render).items()
                   if k not in ("max_weight_inference", "occlusion_epsilon")}
    parts = {
        "train": train_part, "loss": asdict(loss), "render": render_part,
        "deformation": _plain(cfg.get("deformation")), "rigidity": _plain(cfg.get("rigidity")),
        "flow": _plain(cfg.get("flow")), "matcher": _plain(cfg.get("matcher")),
        "mask": _plain(cfg.get("mask")), "preprocess": _plain(cfg.get("preprocess")),
        "clip": [num_frames, height, width],
        "clip_content": clip_hash,
    }
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def clip_content_hash(supervision: Any, clip: Any) -> str:
    """The frames' hash of the preprocessing cache key (the frames the supervision was computed
    from and training samples) and the hash of the clip's own masks."""
    from tapkit.preprocess.cache import array_hash

    key = (getattr(supervision, "manifest", None) or {}).get("key") or {}
    frames = key.get("frames") or array_hash(np.asarray(clip.frames))
    return f"{frames}/{array_hash(None if clip.masks is None else np.asarray(clip.masks))}"


def atomic_checkpoint_io() -> Any:
    """A Lightning ``TorchCheckpointIO`` that never leaves a half-written checkpoint.

    Lightning's own save writes through an fsspec transaction: a temporary file in the system
    temp folder, then ``shutil.move``, a copy when that folder is on another file system (so
    a kill mid-copy truncates ``last.ckpt``). This one writes a temporary file next to the
    checkpoint and renames it into place (:func:`tapkit.data.atomic.atomic_open`); a failed
    save leaves the previous checkpoint as it was, and a full disk is a clear DataError.
    """
    import torch
    from lightning.pytorch.plugins.io import TorchCheckpointIO

    from tapkit.data.atomic import atomic_open

    class AtomicCheckpointIO(TorchCheckpointIO):
        def save_checkpoint(self, checkpoint: dict[str, Any], path: Any,
                            storage_options: Any = None) -> None:
            if storage_options is not None or "://" in str(path):  # remote: Lightning's way
                return super().save_checkpoint(checkpoint, path, storage_options)
            with atomic_open(path, "wb") as handle:
                torch.save(checkpoint, handle)
            return None

    return AtomicCheckpointIO()


def _plain(node: Any) -> Any:
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)
    return node


def trainer_options(cfg: DictConfig, device: str, train: TrainConfig) -> dict[str, Any]:
    """Keyword arguments for ``lightning.Trainer`` from the ``trainer`` node.

    Without a ``trainer`` node (or with ``accelerator: auto``) the run's resolved device
    decides. ``precision`` defaults to ``train.precision``.

    Raises:
        ConfigError: an option Lightning's Trainer is not given by tapkit.
        DeviceError: GPUs asked for that this machine does not have (the command line checks
            this before preprocessing, :func:`~tapkit.components.device.check_devices`).
    """
    from tapkit.components.device import check_trainer

    node = _plain(cfg.get("trainer")) or {}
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


def find_resume_checkpoint(run_dir: Path, train: TrainConfig) -> Path | None:
    """The checkpoint to resume from: ``train.resume_from`` (a file or a run dir), else
    ``<run dir>/checkpoints/last.ckpt`` when ``train.resume``; None to start fresh."""
    if train.resume_from:
        path = Path(str(train.resume_from)).expanduser()
        if path.is_dir():
            path = path / "checkpoints" / "last.ckpt"
        if not path.is_file():
            raise ConfigError(f"train.resume_from: no checkpoint at {path}")
        return path
    last = run_dir / "checkpoints" / "last.ckpt"
    return last if train.resume and last.is_file() else None


def check_checkpoint(path: Path, expected: str) -> None:
    """Refuse a checkpoint made with a different configuration or clip (weights-only load)."""
    import torch

    from tapkit.components.weights import unreadable_reason

    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated by hand, another program's file, ...
        raise ConfigError(
            f"cannot read the checkpoint {path} to resume from: {unreadable_reason(error)}",
            hint="delete it to start afresh, or set train.resume=false",
        ) from None
    found = checkpoint.get("tapkit", {}).get("fingerprint") if isinstance(
        checkpoint, dict) else None
    if found != expected:
        raise ConfigError(
            f"{path} was made with a different configuration or from other frames "
            f"(fingerprint {found}, this run {expected}): cannot resume from it",
            hint="use a new run dir (hydra.run.dir=...), delete the checkpoints folder, or set "
            "train.resume=false",
        )


class TTOTracker(Tracker):
    """Test-time optimisation of a quasi-3-D canonical volume, then point tracking.

    Args:
        config: :class:`~tapkit.builtin.config.TTOConfig` (occlusion threshold, query batch).
    """

    #: The ``mask_occlusion`` modes.
    MASK_OCCLUSION = ("off", "tissue", "all")

    def __init__(self, config: TTOConfig) -> None:
        super().__init__(config)
        if config.mask_occlusion not in self.MASK_OCCLUSION:
            raise ConfigError(
                f"tracker.mask_occlusion={config.mask_occlusion!r} is not a mode",
                hint=f"choose one of {', '.join(self.MASK_OCCLUSION)}",
            )
        if int(config.mask_occlusion_px) < 0:
            raise ConfigError(
                f"tracker.mask_occlusion_px={config.mask_occlusion_px} must be >= 0 (pixels)"
            )
        #: Extra Lightning callbacks for the next :meth:`track` (tests use it to interrupt).
        self.callbacks: list[Any] = []
        #: The trained module of the last :meth:`track` (for inspection and tests).
        self.module: Any = None
        #: The optimisation steps the last :meth:`fit` ended at.
        self.trained_steps = 0

    def track(self, context: RunContext, queries: Queries) -> Tracks:
        """Train on ``context.clip`` and track ``queries`` (working-resolution pixels)."""
        import torch

        train, loss, render = configs_of(context.cfg)
        supervision = context.supervision()
        module = self.fit(context, supervision, train, loss, render)
        model = module.model.to(context.device).eval()
        with context.timer.stage("inference"), torch.no_grad():
            xy, score = self._infer(model, queries, supervision, render, context.device,
                                    self._query_layers(queries, supervision, loss, render),
                                    progress=bool(context.cfg.get("progress", True)))
        check_finite_tracks(xy, score, step=self.trained_steps, steps=int(train.steps),
                            precision=str(context.runtime.get("precision", {}).get(
                                "ran", train.precision)))
        occluded = score > self.config.occlusion_threshold
        occluded |= self._mask_occlusion(xy, queries, supervision)
        return Tracks(xy=xy, occluded=occluded, occlusion_score=score)

    def _mask_occlusion(self, xy: np.ndarray, queries: Queries, supervision: Any) -> np.ndarray:
        """bool [N, T]: what ``mask_occlusion`` adds (all False when it is off)."""
        from tapkit.engine.occlusion import mask_occlusion

        mode = self.config.mask_occlusion
        if mode == "off" or len(queries) == 0:
            return np.zeros(xy.shape[:2], bool)
        masks = getattr(supervision, "masks", None)
        if masks is None:
            raise ConfigError(
                f"tracker.mask_occlusion={mode} needs tool masks, but this run has none "
                "(mask=none)",
                hint="choose a mask provider (mask=files, mask=color, mask=sam) or set "
                "tracker.mask_occlusion=off",
            )
        return mask_occlusion(xy, queries.xy, queries.t, masks,
                              tolerance=int(self.config.mask_occlusion_px), tools=mode == "all")

    def _query_layers(self, queries: Queries, supervision: Any, loss: LossConfig,
                      render: RenderConfig) -> tuple[np.ndarray, float] | None:
        """(layer int [N]: 1 tool, -1 tissue; split depth) for ``layered_lift``, else None."""
        from tapkit.engine.occlusion import query_on_tool

        if not self.config.layered_lift or len(queries) == 0:
            return None
        masks = getattr(supervision, "masks", None)
        if masks is None:
            raise ConfigError(
                "tracker.layered_lift=true needs tool masks, but this run has none (mask=none)",
                hint="choose a mask provider (mask=files, mask=color, mask=sam) or set "
                "tracker.layered_lift=false",
            )
        split = loss.layer_split
        if split is None:
            split = (render.min_depth + render.max_depth) / 2
        on_tool = query_on_tool(queries.xy, queries.t, masks)
        return np.where(on_tool, 1, -1).astype(np.int64), float(split)

    def _infer(self, model, queries: Queries, supervision, render: RenderConfig, device: str,
               layers: tuple[np.ndarray, float] | None = None, progress: bool = False):
        import torch

        from tapkit.engine.inference import track_points

        if len(queries) == 0:
            t = int(supervision.num_frames)
            return np.zeros((0, t, 2), np.float32), np.zeros((0, t), np.float32)
        xy, score = track_points(
            model,
            torch.as_tensor(queries.xy, dtype=torch.float32, device=device),
            torch.as_tensor(queries.t, dtype=torch.long, device=device),
            int(supervision.num_frames), int(supervision.height), int(supervision.width),
            render, occlusion_threshold=self.config.occlusion_threshold,
            batch_size=int(self.config.query_batch),
            query_layer=None if layers is None else torch.as_tensor(layers[0], device=device),
            layer_split=None if layers is None else layers[1],
            progress=progress,
        )
        return xy.cpu().numpy(), score.cpu().numpy()

    def fit(self, context: RunContext, supervision: Any, train: TrainConfig, loss: LossConfig,
            render: RenderConfig) -> Any:
        """Build the model and train it (or resume), returning the trained TTOModule."""
        import lightning as L
        import torch

        from tapkit.engine.data import PairDataModule
        from tapkit.engine.interrupt import InterruptGuard
        from tapkit.engine.module import TTOModule
        from tapkit.engine.progress import TrainProgress
        from tapkit.engine.sampling import PairSampler

        options = trainer_options(context.cfg, context.device, train)
        # ``auto`` (and the trainer node's copy of it) becomes the precision this machine
        # runs fastest (tapkit.engine.precision); the resolved one is fingerprinted, since
        # the arithmetic differs.
        choice = choose_precision(str(options["precision"]), options["accelerator"],
                                  context.device, cache_dir=Path(context.cache_dir).parent)
        options["precision"] = choice.precision
        train = replace(train, precision=choice.precision)
        context.runtime["precision"] = {"requested": choice.requested,
                                        "ran": choice.precision, "reason": choice.reason,
                                        "probe": choice.probe}
        log.info("precision %s (%s)", choice.precision, choice.reason)
        if train.tf32 and options["accelerator"] in ("gpu", "cuda"):
            torch.set_float32_matmul_precision("high")
        context.runtime["host_allocator"] = host_allocator(train, options["accelerator"])
        num_frames = int(supervision.num_frames)
        L.seed_everything(train.seed, workers=True, verbose=False)

        # context.build records each component's describe() in context.components.
        model = context.build("deformation", num_frames=num_frames)
        rigidity = context.build("rigidity")
        frames = context.clip.frames
        stamp = fingerprint(context.cfg, train, loss, render, num_frames,
                            int(supervision.height), int(supervision.width),
                            clip_hash=clip_content_hash(supervision, context.clip))
        with context.timer.stage("train_setup"):
            sampler = PairSampler(supervision, frames, train, loss)
        datamodule = PairDataModule(sampler, num_workers=train.num_workers)
        module = TTOModule(model, rigidity, train, loss, render, fingerprint=stamp)
        self.module = module

        run_dir = Path(context.run_dir)
        ckpt_path = find_resume_checkpoint(run_dir, train)
        if ckpt_path is not None:
            check_checkpoint(ckpt_path, stamp)
            log.info("resuming from %s", ckpt_path)

        # SIGINT / SIGTERM: checkpoint, stop, and no tracks (tapkit.engine.interrupt).
        guard = InterruptGuard(run_dir / "checkpoints" / "last.ckpt")
        trainer = L.Trainer(
            **options,
            max_steps=int(train.steps),
            max_epochs=-1,
            logger=self._loggers(run_dir),
            callbacks=[self._checkpointing(run_dir, train), guard.callback(), *self.callbacks,
                       TrainProgress(bool(context.cfg.get("progress", True)))],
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
        with context.timer.stage("train"), guard:
            try:
                trainer.fit(module, datamodule=datamodule,
                            ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)
            except BaseException as error:
                if not guard.stopped_early(error):
                    raise
        guard.check(trainer, int(train.steps))
        self.trained_steps = int(trainer.global_step)
        if module.nan_skipped:
            log.warning("%d training steps were skipped for a non-finite loss",
                        module.nan_skipped)
        return module

    @staticmethod
    def _checkpointing(run_dir: Path, train: TrainConfig) -> Any:
        from lightning.pytorch.callbacks import ModelCheckpoint

        return ModelCheckpoint(
            dirpath=str(run_dir / "checkpoints"),
            every_n_train_steps=max(1, int(train.checkpoint_every)),
            save_top_k=0,  # only last.ckpt: the resume source
            save_last=True,
            enable_version_counter=False,
        )

    @staticmethod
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

    def describe(self) -> dict[str, Any]:
        return {"name": self.config.name, "occlusion_threshold": self.config.occlusion_threshold,
                "mask_occlusion": self.config.mask_occlusion,
                "mask_occlusion_px": self.config.mask_occlusion_px,
                "layered_lift": self.config.layered_lift}
