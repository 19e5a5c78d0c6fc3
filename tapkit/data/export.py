"""Tracks as files people open without tapkit: ``tracks.csv`` and ``tracks.json``.

Both hold exactly what ``tracks.npz`` holds (:mod:`tapkit.data.writers`), in pixels of the
input frames, origin at the centre of the top-left pixel; docs/formats.md describes them.

``tracks.csv``: one row per point and frame, points in order, frames in order::

    point,frame,x,y,occluded,occlusion_score,group,query_frame,query_x,query_y
    0,0,12.5000,40.2500,0,0.012,1,0,12.5000,40.2500

``x, y`` the tracked position at ``frame``; ``occluded`` 0/1; ``group`` 1 tool, 0 tissue,
-1 unknown; the last three columns repeat the point's query (frame, x, y) on every row so that
the file alone rebuilds ``tracks.npz``. A missing position is written ``nan``.

``tracks.json``: ``{"format": "tapkit-tracks", "version": 1, "coordinates": ..., "num_points",
"num_frames", "points": [{"point", "group", "query": {"frame", "x", "y"}, "x": [T], "y": [T],
"occluded": [T], "occlusion_score": [T]}]}``; a missing value is ``null`` (strict JSON).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

import numpy as np

from tapkit.data.atomic import atomic_write_text
from tapkit.data.writers import read_tracks, write_tracks
from tapkit.errors import DataError
from tapkit.types import Queries, Tracks

__all__ = [
    "CSV_COLUMNS",
    "EXPORT_FORMATS",
    "export_main",
    "export_run",
    "read_tracks_csv",
    "read_tracks_json",
    "write_tracks_csv",
    "write_tracks_json",
]

#: The columns of tracks.csv, in order.
CSV_COLUMNS = ("point", "frame", "x", "y", "occluded", "occlusion_score", "group",
               "query_frame", "query_x", "query_y")
#: ``--format`` values of ``python -m tapkit export`` -> the default file name in the run dir.
EXPORT_FORMATS = {"csv": "tracks.csv", "json": "tracks.json", "npz": "tracks.npz"}
#: The ``coordinates`` note written into tracks.json.
COORDINATES = "pixels of the input frames, (x, y), origin at the centre of the top-left pixel"


def _cell(value: float, digits: int) -> str:
    return "nan" if not math.isfinite(value) else f"{value:.{digits}f}"


def write_tracks_csv(path: str | os.PathLike, tracks: Tracks, queries: Queries) -> Path:
    """Write ``tracks.csv`` (module doc) atomically; ``N * T`` rows plus the header.

    Args:
        tracks: N tracks over T frames, ``xy`` [N, T, 2] (x, y) input-frame pixels.
        queries: their N queries (internal order: ``t``, ``xy``), in the same pixels.

    Raises:
        ValueError: if ``tracks`` and ``queries`` have different N.
        DataError: if the file cannot be written.
    """
    if tracks.num_points != len(queries):
        raise ValueError(f"write_tracks_csv: {tracks.num_points} tracks but {len(queries)} queries")
    out = io.StringIO()
    out.write(",".join(CSV_COLUMNS) + "\n")
    xy = np.asarray(tracks.xy, dtype=np.float64)
    score = np.asarray(tracks.occlusion_score, dtype=np.float64)
    occluded = np.asarray(tracks.occluded, dtype=bool)
    for i in range(tracks.num_points):
        # Per point, the query cells are the same on every row: format them once.
        tail = (f"{int(queries.group[i])},{int(queries.t[i])},"
                f"{_cell(float(queries.xy[i, 0]), 4)},{_cell(float(queries.xy[i, 1]), 4)}")
        for t in range(tracks.num_frames):
            out.write(f"{i},{t},{_cell(xy[i, t, 0], 4)},{_cell(xy[i, t, 1], 4)},"
                      f"{int(occluded[i, t])},{_cell(score[i, t], 6)},{tail}\n")
    path = Path(path)
    atomic_write_text(path, out.getvalue())
    return path


def read_tracks_csv(path: str | os.PathLike) -> tuple[Tracks, Queries]:
    """Read a ``tracks.csv`` written by :func:`write_tracks_csv` back into tracks and queries.

    Raises:
        DataError: naming the file, if it is missing, lacks a column, or is not a full
            point x frame table.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"tracks file {path} does not exist", hint="check the run directory")
    with path.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise DataError(f"tracks file {path} lacks the columns {missing}",
                            hint=f"a tracks.csv has the columns {', '.join(CSV_COLUMNS)}")
        rows = list(reader)
    try:
        table = {c: np.array([float(r[c]) for r in rows]) for c in CSV_COLUMNS}
    except (TypeError, ValueError) as exc:
        raise DataError(f"tracks file {path} has a value that is not a number: {exc}") from exc
    n = int(table["point"].max()) + 1 if rows else 0
    t = int(table["frame"].max()) + 1 if rows else 0
    if len(rows) != n * t:
        raise DataError(f"tracks file {path}: {len(rows)} rows, expected points x frames = "
                        f"{n} x {t}", hint="the file may be truncated; export it again")
    point, frame = table["point"].astype(int), table["frame"].astype(int)
    xy = np.full((n, t, 2), np.nan, dtype=np.float32)
    occluded = np.zeros((n, t), dtype=bool)
    score = np.zeros((n, t), dtype=np.float32)
    xy[point, frame, 0], xy[point, frame, 1] = table["x"], table["y"]
    occluded[point, frame] = table["occluded"] != 0
    score[point, frame] = table["occlusion_score"]
    first = np.zeros(n, dtype=int)
    first[point[::-1]] = np.arange(len(rows))[::-1]  # the first row of each point
    queries = Queries(
        t=table["query_frame"][first].astype(np.int64),
        xy=np.stack([table["query_x"][first], table["query_y"][first]], -1).astype(np.float32),
        group=table["group"][first].astype(np.int8),
    )
    return Tracks(xy, occluded, score), queries


def _finite_or_none(values: np.ndarray, digits: int) -> list[float | None]:
    return [round(float(v), digits) if math.isfinite(v) else None for v in values]


def write_tracks_json(path: str | os.PathLike, tracks: Tracks, queries: Queries) -> Path:
    """Write ``tracks.json`` (module doc) atomically."""
    if tracks.num_points != len(queries):
        raise ValueError(f"write_tracks_json: {tracks.num_points} tracks but {len(queries)} "
                         "queries")
    points = []
    for i in range(tracks.num_points):
        points.append({
            "point": i,
            "group": int(queries.group[i]),
            "query": {"frame": int(queries.t[i]), "x": float(queries.xy[i, 0]),
                      "y": float(queries.xy[i, 1])},
            "x": _finite_or_none(tracks.xy[i, :, 0], 4),
            "y": _finite_or_none(tracks.xy[i, :, 1], 4),
            "occluded": [bool(v) for v in tracks.occluded[i]],
            "occlusion_score": _finite_or_none(tracks.occlusion_score[i], 6),
        })
    document = {"format": "tapkit-tracks", "version": 1, "coordinates": COORDINATES,
                "num_points": tracks.num_points, "num_frames": tracks.num_frames,
                "points": points}
    path = Path(path)
    atomic_write_text(path, json.dumps(document) + "\n")
    return path


def read_tracks_json(path: str | os.PathLike) -> tuple[Tracks, Queries]:
    """Read a ``tracks.json`` written by :func:`write_tracks_json`.

    Raises:
        DataError: naming the file, if it is missing or not a tapkit tracks document.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"tracks file {path} does not exist", hint="check the run directory")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        points = document["points"]
        n, t = int(document["num_points"]), int(document["num_frames"])

        def floats(key: str) -> np.ndarray:
            rows = [[np.nan if v is None else v for v in p[key]] for p in points]
            return np.asarray(rows, dtype=np.float32).reshape(n, t)

        xy = np.stack([floats("x"), floats("y")], axis=-1)
        occluded = np.asarray([p["occluded"] for p in points], dtype=bool).reshape(n, t)
        queries = Queries(
            t=np.asarray([p["query"]["frame"] for p in points], dtype=np.int64),
            xy=np.asarray([[p["query"]["x"], p["query"]["y"]] for p in points],
                          dtype=np.float32).reshape(n, 2),
            group=np.asarray([p["group"] for p in points], dtype=np.int8),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"tracks file {path} is not a tapkit tracks.json: "
                        f"{type(exc).__name__}: {exc}",
                        hint="export it again with python -m tapkit export RUN_DIR --format json"
                        ) from exc
    return Tracks(xy, occluded, floats("occlusion_score")), queries


def export_run(run_dir: str | os.PathLike, fmt: str, out: str | os.PathLike | None = None) -> Path:
    """Convert a run's ``tracks.npz`` into ``fmt`` (csv, json or npz).

    Args:
        run_dir: a folder a tapkit run wrote (holding ``tracks.npz``).
        fmt: a key of :data:`EXPORT_FORMATS`.
        out: the file to write; None: ``RUN_DIR/tracks.<fmt>``.

    Returns:
        The file written.

    Raises:
        DataError: a missing run dir or tracks.npz, an unknown format, or a failed write.
    """
    run_dir = Path(run_dir)
    if fmt not in EXPORT_FORMATS:
        raise DataError(f"unknown export format {fmt!r}",
                        hint=f"use --format {' | '.join(EXPORT_FORMATS)}")
    if not run_dir.is_dir():
        raise DataError(f"run directory {run_dir} does not exist",
                        hint="give the folder a tapkit run wrote (it holds tracks.npz)")
    tracks, queries = read_tracks(run_dir / "tracks.npz")
    target = Path(out) if out is not None else run_dir / EXPORT_FORMATS[fmt]
    writer = {"csv": write_tracks_csv, "json": write_tracks_json, "npz": write_tracks}[fmt]
    if fmt == "npz" and target.resolve() == (run_dir / "tracks.npz").resolve():
        return target  # the run's own file: nothing to convert
    return writer(target, tracks, queries)


def export_main(argv: list[str]) -> int:
    """``python -m tapkit export RUN_DIR --format csv|json|npz [--out PATH]``; returns 0.

    Raises:
        DataError: a missing run dir or tracks.npz, or an unknown format (the CLI prints it
            and exits 2).
    """
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m tapkit export",
        description="Convert a run's tracks.npz into tracks.csv, tracks.json or a copy.")
    parser.add_argument("run_dir", help="the folder a tapkit run wrote (holds tracks.npz)")
    # Checked by export_run, not argparse's choices, so a bad value is one tapkit error.
    parser.add_argument("--format", default="csv", help="csv (default), json or npz")
    parser.add_argument("--out", help="the file to write (default RUN_DIR/tracks.<format>)")
    args = parser.parse_args(argv)
    print(export_run(args.run_dir, args.format, args.out))
    return 0
