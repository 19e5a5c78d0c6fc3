"""Choosing a component's device."""

from __future__ import annotations

from tapkit.errors import DeviceError


def resolve_device(requested: str | None, option: str = "device") -> str:
    """``"auto"`` (or None) → ``"cuda"`` when available, else ``"cpu"``.

    Args:
        requested: "auto", "cpu", "cuda" or "cuda:N".
        option: the config option that asked, named in the error (e.g. ``"flow.device"``).

    Raises:
        DeviceError: CUDA was asked for but is not available.
    """
    import torch

    name = str(requested or "auto")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError(
            f"{option}={name} was asked for, but CUDA is not available on this machine",
            hint=f"use {option}=cpu (or {option}=auto to take CUDA only when present)",
        )
    return name
