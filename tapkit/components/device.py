"""Choosing a component's device, and refusing devices this machine does not have.

A run resolves its ``device`` (:func:`resolve_device`, in
:meth:`~tapkit.pipeline.settings.RunSettings.from_config`) and checks its ``trainer``
(:func:`check_trainer`) before any work (reading the clip, preprocessing): a device the machine
cannot serve is one :class:`~tapkit.errors.DeviceError` up front, not a torch or Lightning
traceback after minutes of preprocessing.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

from tapkit.errors import DeviceError

#: The forms of a ``device`` option.
DEVICE_FORMS = "auto (CUDA when present), cpu, cuda or cuda:N"
#: ``trainer.accelerator`` values tapkit trains with.
ACCELERATORS = ("auto", "cpu", "gpu", "cuda")


def resolve_device(requested: str | None, option: str = "device") -> str:
    """``"auto"`` (or None) → ``"cuda"`` when available, else ``"cpu"``.

    Args:
        requested: "auto", "cpu", "cuda" or "cuda:N".
        option: the config option that asked, named in the error (e.g. ``"flow.device"``).

    Raises:
        DeviceError: not one of those forms, CUDA asked for but not available, or ``cuda:N``
            beyond the machine's CUDA devices.
    """
    import torch

    name = str(requested or "auto")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return name
    cuda = re.fullmatch(r"cuda(?::(\d+))?", name)
    if cuda is None:
        raise DeviceError(f"{option}={name} is not a device tapkit can use",
                          hint=f"use {option}={DEVICE_FORMS}")
    if not torch.cuda.is_available():
        raise DeviceError(
            f"{option}={name} was asked for, but CUDA is not available on this machine",
            hint=f"use {option}=cpu (or {option}=auto to take CUDA only when present)",
        )
    count = torch.cuda.device_count()
    if cuda[1] is not None and int(cuda[1]) >= count:
        raise DeviceError(
            f"{option}={name} was asked for, but this machine has {count} CUDA device(s) "
            f"(cuda:0 to cuda:{count - 1})",
            hint=f"use {option}=cuda:0 .. cuda:{count - 1}, or check CUDA_VISIBLE_DEVICES",
        )
    return name


def check_trainer(node: Mapping[str, Any] | None) -> None:
    """Refuse a ``trainer`` node (``trainer=gpu``, ``trainer=ddp``, ...) that this machine
    cannot run: an accelerator tapkit does not train with, GPUs without CUDA, or more GPUs (or
    other indices) than there are.

    Raises:
        DeviceError: naming the option and what to use instead.
    """
    node = node or {}
    accelerator = str(node.get("accelerator") or "auto")
    if accelerator not in ACCELERATORS:
        raise DeviceError(
            f"trainer.accelerator={accelerator} is not one tapkit trains with",
            hint="use trainer=cpu, trainer=gpu or trainer=ddp (accelerator auto, cpu or gpu)",
        )
    if accelerator in ("auto", "cpu"):
        return
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    strategy = node.get("strategy") or "auto"
    asked = f"trainer.accelerator={accelerator}" + (
        f" with strategy={strategy}" if strategy != "auto" else "")
    if count == 0:
        raise DeviceError(
            f"{asked} (trainer=gpu / trainer=ddp) trains on CUDA GPUs, but CUDA is not "
            "available on this machine",
            hint="use trainer=cpu (the default), or run on a machine with a CUDA GPU",
        )
    devices = node.get("devices", 1)
    wanted = _gpu_request(devices)
    if isinstance(wanted, int) and wanted > count:
        raise DeviceError(
            f"trainer.devices={devices} asks for {wanted} GPUs, but this machine has {count}",
            hint=f"set trainer.devices to at most {count}",
        )
    if isinstance(wanted, list) and any(index >= count for index in wanted):
        raise DeviceError(
            f"trainer.devices={devices} names GPU indices this machine does not have "
            f"({count} CUDA device(s): 0 to {count - 1})",
            hint=f"use indices 0 to {count - 1}, or a count (trainer.devices=1)",
        )


def _gpu_request(devices: Any) -> int | list[int] | None:
    """Lightning's ``devices``: a count (int or digits), indices (a list, or "0,2"), or all
    (-1, "-1", "auto": None)."""
    if not isinstance(devices, (str, int)) and hasattr(devices, "__iter__"):  # list, ListConfig
        return [int(index) for index in devices]
    text = str(devices).strip()
    if text in ("auto", "-1"):
        return None
    if "," in text:
        return [int(index) for index in text.split(",") if index.strip()]
    try:
        return int(text)
    except ValueError:
        raise DeviceError(f"trainer.devices={devices} is not a device count or a list of "
                          "GPU indices", hint="e.g. trainer.devices=1 or trainer.devices=[0,1]"
                          ) from None
