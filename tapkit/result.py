"""What a tracking run produced, as arrays: :class:`Result`, and :func:`load` of a run dir.

Coordinates: ``tracks`` are ``(x, y)`` pixels of the input frames; ``query_points`` are
TAP-Vid's ``(t, y, x)`` (tracks.npz's layout, docs/formats.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.errors import DataError

__all__ = ["Result", "load"]


@dataclass
class Result:
    """What one tracking run produced, in pixels of the input frames.

    Attributes:
        tracks: float32 ``[N, T, 2]``, ``(x, y)``.
        occluded: bool ``[N, T]``.
        occlusion_score: float32 ``[N, T]``, higher = more likely occluded.
        query_points: float32 ``[N, 3]``, ``(t, y, x)`` (TAP-Vid order).
        group: int8 ``[N]``, 1 tool, 0 tissue, -1 unknown.
        components: the components that actually ran (metrics.json ``components``).
        metrics: per group (``tools`` / ``tissue`` / ``all``) the TAP-Vid metrics and the
            ``protocol``, when the run had ground truth or :func:`evaluate` was called; else
            None.
        run_dir: the folder the run wrote (None for a Result built in memory).
        info: the whole metrics.json (sequence, method, frame_size, timing ...).
    """

    tracks: np.ndarray
    occluded: np.ndarray
    occlusion_score: np.ndarray
    query_points: np.ndarray
    group: np.ndarray
    components: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] | None = None
    run_dir: Path | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """``(W, H)`` of the input frames, as the run recorded it."""
        size = self.info.get("frame_size")
        return (int(size[0]), int(size[1])) if size else None

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write the tracks as ``tracks.csv`` (docs/formats.md) to ``path``."""
        from tapkit.data.export import write_tracks_csv

        tracks, queries = self._as_types()
        return write_tracks_csv(path, tracks, queries)

    def _as_types(self):  # -> tuple[Tracks, Queries]
        from tapkit.types import Queries, Tracks

        return (Tracks(self.tracks, self.occluded, self.occlusion_score),
                Queries.from_tyx(self.query_points, group=self.group))


#: metrics.json keys that are scores (copied into Result.metrics).
_SCORE_KEYS = ("tools", "tissue", "all", "protocol")


def load(run_dir: str | os.PathLike) -> Result:
    """Read a finished run dir (what ``python -m tapkit`` or :func:`track` wrote).

    Raises:
        DataError: naming the folder or file, if the folder or its tracks.npz is missing or
            damaged.
    """
    import json

    from tapkit.data.writers import read_tracks

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise DataError(f"run directory {run_dir} does not exist",
                        hint="give the folder a tapkit run wrote (it holds tracks.npz)")
    tracks, queries = read_tracks(run_dir / "tracks.npz")
    info: dict[str, Any] = {}
    metrics_file = run_dir / "metrics.json"
    if metrics_file.is_file():
        try:
            info = json.loads(metrics_file.read_text(encoding="utf-8"))
        except ValueError as exc:
            raise DataError(f"cannot read {metrics_file}: {exc}",
                            hint="the file may be truncated; re-run the inference") from exc
    scores = {k: info[k] for k in _SCORE_KEYS if k in info}
    return Result(
        tracks=tracks.xy, occluded=tracks.occluded, occlusion_score=tracks.occlusion_score,
        query_points=queries.to_tyx(), group=queries.group,
        components=dict(info.get("components", {})),
        metrics=scores or None, run_dir=run_dir, info=info,
    )
