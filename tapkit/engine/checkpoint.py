"""Checkpoints of test-time optimisation: what identifies a training (the fingerprint), where
a run resumes from, the refusal of a checkpoint made otherwise, and writes that are atomic.

Resume: when ``<run dir>/checkpoints/last.ckpt`` exists (or ``train.resume_from`` names a
checkpoint or run dir), training continues from it, and, because every random draw of a step
is a function of (seed, rank, step), the final tracks equal those of an uninterrupted run
(on the CPU, bit for bit). A checkpoint made with a different configuration is refused.
Checkpoints are loaded with ``weights_only=True``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.engine.config import TrainConfig
from tapkit.errors import ConfigError


def trained_fields(config: Any) -> Any:
    """A config dataclass as a dict without its fields marked ``NOT_TRAINED``
    (:data:`tapkit.engine.config.NOT_TRAINED`), nested dataclasses too; other values as
    they are."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        return config
    return {f.name: trained_fields(getattr(config, f.name)) for f in dataclasses.fields(config)
            if f.metadata.get("trained", True)}


def fingerprint(parts: dict[str, Any]) -> str:
    """A hash of everything a checkpoint's training depends on: the configs in ``parts``
    (dataclasses lose their ``NOT_TRAINED`` fields: logging, checkpoint frequency, resuming,
    inference-only options), the clip's size and content."""
    from tapkit.hashing import digest

    return digest({key: trained_fields(value) for key, value in parts.items()})


def clip_content_hash(supervision: Any, clip: Any) -> str:
    """The frames' hash of the preprocessing cache key (the frames the supervision was computed
    from and training samples) and the hash of the clip's own masks: frames replaced in the
    same folder, at the same size, make another fingerprint, so a checkpoint trained on the old
    frames is refused rather than resumed."""
    from tapkit.hashing import array_hash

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


