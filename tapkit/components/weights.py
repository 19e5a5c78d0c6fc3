"""Finding checkpoints on disk, never on the network.

No model weights are downloaded by tapkit. A weighted component names the file it needs and
where the library it wraps would cache it; :func:`find_checkpoint` looks there (or at the
user's path) and raises :class:`MissingWeights`, naming the exact path and where to get the
file, when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

from tapkit.errors import WeightsError


class MissingWeights(WeightsError):
    """The checkpoint file is not on disk.

    Attributes:
        path: where it was looked for.
        fallback: the weight-free component the run may substitute, if any.
    """

    def __init__(self, message: str, hint: str, path: Path, fallback: str | None) -> None:
        super().__init__(message, hint)
        self.path = path
        self.fallback = fallback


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
        fallback: the weight-free substitute the run may use (passed on in the error).

    Returns:
        The file, or ``None`` when random weights were asked for.

    Raises:
        MissingWeights: the file does not exist.
    """
    if checkpoint is None or str(checkpoint).lower() in ("none", "null", "random"):
        return None
    path = auto_path if checkpoint == "auto" else Path(os.path.expanduser(str(checkpoint)))
    if path.is_file():
        return path
    where = "its default location" if checkpoint == "auto" else "the path given"
    raise MissingWeights(
        f"{component}: no checkpoint at {path} ({where})",
        hint=(
            f"download it from {source} and put it at {path}, or pass "
            f"{component.split('=')[0]}.checkpoint=/path/to/file; "
            f"{component.split('=')[0]}.checkpoint=null builds random weights (tests only)"
        ),
        path=path,
        fallback=fallback,
    )
