"""tapkit: track any point through surgical video.

From Python: ``tapkit.track(video, queries=..., method=...)`` -> :class:`tapkit.api.Result`,
``tapkit.evaluate(result, truth)`` and ``tapkit.load(run_dir)`` (:mod:`tapkit.api`). They are
imported on first use, so ``import tapkit`` stays light (no torch, Hydra or Lightning).
"""

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = ["Result", "__version__", "evaluate", "load", "track"]

_API = ("Result", "evaluate", "load", "track")

if TYPE_CHECKING:  # pragma: no cover
    from tapkit.api import Result, evaluate, load, track


def __getattr__(name: str) -> Any:
    if name in _API:
        from tapkit import api

        return getattr(api, name)
    raise AttributeError(f"module 'tapkit' has no attribute {name!r}")
