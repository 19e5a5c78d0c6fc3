"""Sparse real labels: a frame folder with point tracks labelled on some frames only.

Layout (e.g. ``shared/data/real/horsejump-high``)::

    FOLDER/color/00000.jpg ...   frames
    FOLDER/masks/00000.png ...   optional masks (``mask/`` is accepted too)
    FOLDER/tracks.npz            target_points [N, T, 2] (x, y), NaN where unlabelled or hidden
                                 occluded [N, T] bool (meaningful where annotated)
                                 annotated [T] bool, the frames that carry labels
                                 query_points [N, 3] (t, y, x)

``labelled`` is ``annotated[None] & (finite | occluded)``: on an annotated frame a hidden point
is labelled *as hidden* (its position is NaN, which every protocol reads as occluded), so
occlusion accuracy counts it; an entry that is neither finite nor occluded carries no label.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tapkit.data.frames import (
    check_frame_numbering,
    list_frame_files,
    read_frame_files,
    select_indices,
)
from tapkit.data.masks import DEFAULT_MASK_THRESHOLD, read_masks
from tapkit.data.queries import validate_queries
from tapkit.data.safe_pickle import load_npz_arrays
from tapkit.data.truth import check_array, select_truth_frames
from tapkit.data.video import DEFAULT_FPS
from tapkit.errors import DataError
from tapkit.types import UNKNOWN, Clip, GroundTruth, Queries, Tracks

__all__ = ["SPARSE_KEYS", "read_sparse", "read_sparse_tracks"]

#: Keys of a sparse-label tracks.npz.
SPARSE_KEYS = ("target_points", "occluded", "annotated", "query_points")


def read_sparse_tracks(path: str | os.PathLike, num_frames: int | None = None) -> GroundTruth:
    """Read a sparse-label ``tracks.npz`` as ground truth (group unknown).

    Args:
        path: the npz file.
        num_frames: T of the frames; a different T in the file is an error.

    Raises:
        DataError: naming the file and key, for a missing key or wrong shape.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"sparse label file {path} does not exist", hint="check data.path")
    arrays = load_npz_arrays(path, "sparse label file",
                             "the file may be truncated or not an npz")
    for key in SPARSE_KEYS:
        if key not in arrays:
            raise DataError(
                f"{path}: missing key {key!r} (found {sorted(arrays)})",
                hint=f"a sparse label file holds {', '.join(SPARSE_KEYS)} (docs/formats.md)",
            )
    source = str(path)
    xy = check_array(arrays["target_points"], "target_points", source, 3, last=2)
    occluded = check_array(arrays["occluded"], "occluded", source, 2).astype(bool)
    annotated = check_array(arrays["annotated"], "annotated", source, 1).astype(bool)
    tyx = check_array(arrays["query_points"], "query_points", source, 2, last=3)
    n, t = xy.shape[:2]
    for key, shape, expected in (
        ("occluded", occluded.shape, (n, t)),
        ("annotated", annotated.shape, (t,)),
        ("query_points", tyx.shape, (n, 3)),
    ):
        if shape != expected:
            raise DataError(
                f"{path}: {key!r} has shape {shape}; expected {expected} to match "
                f"target_points {xy.shape}",
                hint="see docs/formats.md (sparse labels)",
            )
    if num_frames is not None and t != num_frames:
        raise DataError(
            f"{path}: target_points covers {t} frames but the folder has {num_frames} frames",
            hint="the labels belong to another version of the clip",
        )
    xy = xy.astype(np.float32)
    finite = np.isfinite(xy).all(axis=-1)
    labelled = annotated[None, :] & (finite | occluded)
    queries = Queries.from_tyx(tyx, group=np.full(n, UNKNOWN, dtype=np.int8))
    bad = np.flatnonzero((queries.t < 0) | (queries.t >= t) | ~np.isfinite(queries.xy).all(-1))
    if bad.size:
        raise DataError(
            f"{path}: query_points[{bad[0]}] = {tyx[bad[0]].tolist()} is not a frame of the "
            f"clip (t in [0, {t})) or is not finite",
            hint="check the file",
        )
    return GroundTruth(queries=queries, tracks=Tracks(xy, occluded), labelled=labelled)


def _mask_folder(folder: Path) -> Path | None:
    for name in ("masks", "mask"):
        if (folder / name).is_dir():
            return folder / name
    return None


def read_sparse(
    folder: str | os.PathLike,
    *,
    tracks: str | os.PathLike | None = None,
    max_frames: int | None = None,
    stride: int = 1,
    mask_threshold: float = DEFAULT_MASK_THRESHOLD,
    fps: float = DEFAULT_FPS,
) -> Clip:
    """Read a sparse-label clip folder (module doc).

    Args:
        folder: holds ``color/``, ``tracks.npz`` and optionally ``masks/``.
        tracks: a label file to use instead of ``FOLDER/tracks.npz``.
        max_frames: keep at most this many frames (after ``stride``).
        stride: keep every ``stride``-th frame.
        mask_threshold: mask pixels above this (channel sum) are True.
        fps: the frame rate to record, divided by ``stride``.

    Returns:
        A clip with ground truth (queries = the truth's queries) and masks if present.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"sparse-label folder {folder} does not exist", hint="check data.path")
    color = folder / "color"
    frame_files = list_frame_files(color)
    if not frame_files:
        raise DataError(f"frame folder {color} holds no images", hint="check data.path")
    check_frame_numbering(frame_files, color)
    index = select_indices(len(frame_files), max_frames, stride)
    frames = read_frame_files([frame_files[i] for i in index], source=color)
    tracks_path = Path(tracks) if tracks is not None else folder / "tracks.npz"
    truth = read_sparse_tracks(tracks_path, num_frames=len(frame_files))
    if len(truth.queries):
        validate_queries(
            truth.queries,
            len(frame_files),
            (frames.shape[2], frames.shape[1]),
            source=f"{tracks_path}: query_points",
            hint="query_points are (t, y, x) in pixels of the frames in color/",
        )
    truth = select_truth_frames(truth, index, source=str(tracks_path))
    masks = None
    mask_folder = _mask_folder(folder)
    if mask_folder is not None:
        masks = read_masks(
            mask_folder,
            frame_files=frame_files,
            num_frames=len(frames),
            size=(frames.shape[2], frames.shape[1]),
            threshold=mask_threshold,
            max_frames=max_frames,
            stride=stride,
        )
    return Clip(
        name=folder.name,
        frames=frames,
        masks=masks,
        queries=truth.queries,
        truth=truth,
        fps=float(fps) / int(stride or 1),
        source=str(folder),
    )
