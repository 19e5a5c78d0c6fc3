"""Finding checkpoints on disk, never on the network.

No model weights are downloaded by tapkit. A weighted component names the file it needs and
where the library it wraps would cache it; :func:`find_checkpoint` looks there (or at the
user's path) and raises :class:`MissingWeights`, naming the exact path and where to get the
file, when it is absent. Only a missing ``checkpoint: auto`` file may be replaced by the
component's weight-free ``fallback``: a path the user gave that does not exist is an error.
:func:`load_checkpoint` reads a file with ``torch.load(weights_only=True)`` and turns torch's
long failure texts into one line naming the file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from tapkit.errors import WeightsError


class MissingWeights(WeightsError):
    """The checkpoint file is not on disk.

    Attributes:
        path: where it was looked for.
        fallback: the weight-free component the run may substitute, if any (never for a path
            the user gave: that is a mistake to report, not to work around).
        auto: whether ``path`` is the library's cache location (``checkpoint: auto``).
    """

    def __init__(self, message: str, hint: str, path: Path, fallback: str | None,
                 auto: bool = True) -> None:
        super().__init__(message, hint)
        self.path = path
        self.fallback = fallback if auto else None
        self.auto = auto


def torch_hub_dir() -> Path:
    """``$TORCH_HOME/hub`` (default ``~/.cache/torch/hub``), without importing torch."""
    torch_home = os.environ.get("TORCH_HOME")
    if torch_home is None:
        xdg = os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache"))
        torch_home = os.path.join(xdg, "torch")
    return Path(torch_home).expanduser() / "hub"


def torch_hub_checkpoint(url: str) -> Path:
    """Where ``torch.hub.load_state_dict_from_url(url)`` caches its file."""
    return torch_hub_dir() / "checkpoints" / Path(url.split("?")[0]).name


def find_checkpoint(
    checkpoint: str | None,
    *,
    component: str,
    auto_path: Path,
    source: str,
    fallback: str | None = None,
) -> Path | None:
    """Resolve a component's ``checkpoint`` option to a file on disk.

    Args:
        checkpoint: ``"auto"``, a path, or ``None`` for random weights.
        component: e.g. ``"flow=raft"``, for messages.
        auto_path: the library's usual cache location for ``"auto"``.
        source: where to obtain the file (a URL or a project page), for messages.
        fallback: the weight-free substitute the run may use when the ``"auto"`` file is
            missing (passed on in the error; dropped for a path the user gave).

    Returns:
        The file, or ``None`` when random weights were asked for.

    Raises:
        MissingWeights: the file does not exist.
    """
    if checkpoint is None or str(checkpoint).lower() in ("none", "null", "random"):
        return None
    auto = checkpoint == "auto"
    path = auto_path if auto else Path(os.path.expanduser(str(checkpoint)))
    if path.is_file():
        return path
    where = "its default location" if auto else f"given as {component.split('=')[0]}.checkpoint"
    raise MissingWeights(
        f"{component}: no checkpoint at {path} ({where})",
        hint=(
            f"download it from {source} and put it at {path}, or pass "
            f"{component.split('=')[0]}.checkpoint=/path/to/file; "
            f"{component.split('=')[0]}.checkpoint=null builds random weights (tests only)"
        ),
        path=path,
        fallback=fallback,
        auto=auto,
    )


def load_checkpoint(path: Path, *, component: str, hint: str) -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True)``, with a short error.

    Args:
        path: the checkpoint file.
        component: e.g. ``"flow=raft"``, for messages.
        hint: what the file should be (printed with the error).

    Returns:
        What the file holds (tensors and plain containers only).

    Raises:
        WeightsError: the file cannot be read, is not a PyTorch checkpoint, or holds Python
            objects that a weights-only load refuses; the message names the file.
    """
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(
            f"{component}: cannot read the checkpoint {path}: {unreadable_reason(exc)}",
            hint=hint,
        ) from exc


def unreadable_reason(exc: BaseException) -> str:
    """One line on why ``torch.load(..., weights_only=True)`` failed (torch's own texts run to
    several paragraphs about changing ``weights_only``, which tapkit never does)."""
    if isinstance(exc, OSError):
        return exc.strerror or str(exc)
    text = str(exc)
    refused = re.search(r"unsupported GLOBAL (\S+)", text)
    if refused:
        return (f"it holds a Python object ({refused[1]}) besides tensors and plain "
                "containers, which tapkit does not load (weights_only=True)")
    return "not a PyTorch checkpoint, or a truncated one"
