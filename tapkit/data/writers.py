"""What a run writes: ``tracks.npz`` and JSON files, atomically.

``tracks.npz`` is one file a user can load with numpy alone::

    tracks            float32 [N, T, 2]  (x, y), pixels of the input frames (origin: top-left
                                         pixel centre)
    occluded          bool    [N, T]
    occlusion_score   float32 [N, T]     higher = more likely occluded
    query_points      float32 [N, 3]     (t, y, x), pixels of the input frames
    group             int8    [N]        1 tool, 0 tissue, -1 unknown
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from tapkit.data.atomic import atomic_open, atomic_write_text
from tapkit.errors import DataError
from tapkit.types import Queries, Tracks

__all__ = ["TRACKS_KEYS", "read_tracks", "to_jsonable", "write_json", "write_tracks"]

#: The keys of tracks.npz, in the order written.
TRACKS_KEYS = ("tracks", "occluded", "occlusion_score", "query_points", "group")


def write_tracks(path: str | os.PathLike, tracks: Tracks, queries: Queries) -> Path:
    """Write ``tracks.npz`` (module doc) atomically.

    Args:
        path: the file to write (``.npz`` is not appended).
        tracks: N tracks over T frames, in pixels of the input frames.
        queries: the N queries they answer, in the same pixels.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: if ``tracks`` and ``queries`` have different N.
        DataError: if the file cannot be written (naming it; the disk may be full).
    """
    path = Path(path)
    if tracks.num_points != len(queries):
        raise ValueError(f"write_tracks: {tracks.num_points} tracks but {len(queries)} queries")
    arrays = {
        "tracks": np.asarray(tracks.xy, dtype=np.float32),
        "occluded": np.asarray(tracks.occluded, dtype=bool),
        "occlusion_score": np.asarray(tracks.occlusion_score, dtype=np.float32),
        "query_points": queries.to_tyx().astype(np.float32),
        "group": np.asarray(queries.group, dtype=np.int8),
    }
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path


def read_tracks(path: str | os.PathLike) -> tuple[Tracks, Queries]:
    """Read a ``tracks.npz`` written by :func:`write_tracks`.

    Returns:
        The tracks and their queries.

    Raises:
        DataError: naming the file, if it is missing, damaged, lacks a key or has a bad shape.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"tracks file {path} does not exist", hint="check the run directory")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except Exception as exc:
        raise DataError(
            f"cannot read tracks file {path}: {type(exc).__name__}: {exc}",
            hint="the file may be truncated; re-run the inference",
        ) from exc
    for key in TRACKS_KEYS:
        if key not in arrays:
            raise DataError(
                f"tracks file {path} has no {key!r} (found {sorted(arrays)})",
                hint=f"a tracks.npz holds {', '.join(TRACKS_KEYS)}",
            )
    xy = arrays["tracks"]
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise DataError(f"tracks file {path}: 'tracks' has shape {xy.shape}; expected [N, T, 2]")
    n, t = xy.shape[:2]
    for key, expected in (
        ("occluded", (n, t)),
        ("occlusion_score", (n, t)),
        ("query_points", (n, 3)),
        ("group", (n,)),
    ):
        if arrays[key].shape != expected:
            raise DataError(
                f"tracks file {path}: {key!r} has shape {arrays[key].shape}; expected {expected}"
            )
    tracks = Tracks(xy, arrays["occluded"], arrays["occlusion_score"])
    return tracks, Queries.from_tyx(arrays["query_points"], group=arrays["group"])


def to_jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays, paths, enums, dataclasses, OmegaConf nodes and
    tuples turned into plain JSON types. Non-finite floats stay ``NaN`` / ``Infinity`` (Python's json reads
    them back).

    Example:
        >>> to_jsonable({"a": np.float32(0.5), "b": np.arange(2), "c": Path("x")})
        {'a': 0.5, 'b': [0, 1], 'c': 'x'}
    """
    if isinstance(obj, dict):
        return {
            str(to_jsonable(k)) if not isinstance(k, str) else k: to_jsonable(v)
            for k, v in obj.items()
        }
    if isinstance(obj, list | tuple | set | frozenset):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, PurePath):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if type(obj).__module__.startswith("omegaconf"):
        from omegaconf import OmegaConf

        return to_jsonable(OmegaConf.to_container(obj, resolve=True))
    return obj


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as pretty JSON (2-space indent, keys in given order), atomically.

    Raises:
        TypeError: for an object JSON cannot represent (after :func:`to_jsonable`).
        DataError: if the file cannot be written.
    """
    path = Path(path)
    text = json.dumps(to_jsonable(obj), indent=2) + "\n"
    atomic_write_text(path, text)
    return path
