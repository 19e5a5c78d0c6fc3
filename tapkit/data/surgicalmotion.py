"""The SurgicalMotion dataset layout (the SurgMotion paper's public dataset), read as is.

::

    ROOT/data/<seq>/color/00000.jpg ...    frames (jpg or png)
    ROOT/data/<seq>/mask/00000.png ...     tool masks (0 / 255), matched to frames by stem
    ROOT/Anotation/<seq>.pkl               annotation (the dataset spells the folder this way)
    ROOT/Anotation/<seq>.npz               the same, for users who will not unpickle

The annotation is a dict: ``video`` uint8 ``[1, T, H, W, 3]``; ``tools`` and ``tissue``, each
a dict of ``query_points`` ``[1, N, 3]`` (t, y, x), ``target_points`` ``[1, N, T, 2]``
(x, y), ``occluded`` ``[1, N, T]`` bool and ``trackgroup`` ``[1, N]``. The ``.npz`` holds the
same arrays under flattened keys (``tools_query_points``, ... , ``video`` optional).

Ground truth: tool points (group 1) then tissue points (group 0). An entry at (-1, -1) -- the
dataset's mark for a point out of view -- becomes ``occluded=True`` with NaN position. Whether
it is scored depends on ``out_of_view``: ``"occluded"`` (default) keeps it labelled, so the
official TAP-Vid 'first' protocol counts it as occluded; ``"unlabelled"`` removes it from
scoring as the paper's script does.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.data.files import check_frame_size
from tapkit.data.frames import (
    check_frame_numbering,
    list_frame_files,
    read_frame_files,
    select_indices,
)
from tapkit.data.masks import DEFAULT_MASK_THRESHOLD, read_masks
from tapkit.data.queries import validate_queries
from tapkit.data.safe_pickle import load_npz_arrays, safe_load_pickle
from tapkit.data.truth import check_array, select_truth_frames
from tapkit.data.video import DEFAULT_FPS
from tapkit.errors import DataError
from tapkit.types import TISSUE, TOOL, Clip, GroundTruth, Queries, Tracks

__all__ = [
    "ANNOTATION_FOLDERS",
    "GROUPS",
    "OUT_OF_VIEW_RULES",
    "annotation_to_npz_dict",
    "find_annotation",
    "list_sequences",
    "read_surgicalmotion",
    "read_surgicalmotion_annotation",
]

logger = logging.getLogger(__name__)

#: Annotation folder names looked for under ROOT, the dataset's own spelling first.
ANNOTATION_FOLDERS = ("Anotation", "Annotation", "annotation", "annotations")
#: The annotation's groups, in the order their points are concatenated, with their label.
GROUPS = (("tools", TOOL), ("tissue", TISSUE))
#: Values of ``out_of_view``.
OUT_OF_VIEW_RULES = ("occluded", "unlabelled")
_GROUP_KEYS = ("query_points", "target_points", "occluded", "trackgroup")


def _check_numeric(array: np.ndarray, key: str, source: str) -> np.ndarray:
    """``array`` if it holds booleans, integers or real floats; else a DataError naming ``key``."""
    if array.dtype.kind not in "biuf":
        raise DataError(
            f"{source}: {key!r} holds {array.dtype} values; expected numbers",
            hint="see docs/formats.md for the annotation keys and types",
        )
    return array


def _data_folder(root: Path) -> Path:
    folder = root / "data"
    if not folder.is_dir():
        raise DataError(
            f"{root} is not a SurgicalMotion root: {folder} does not exist",
            hint="give the folder that holds data/<sequence>/color and Anotation/",
        )
    return folder


def list_sequences(root: str | os.PathLike) -> list[str]:
    """The sequence names under ``ROOT/data`` that have a ``color`` folder, sorted.

    Raises:
        DataError: if ``ROOT/data`` does not exist.
    """
    folder = _data_folder(Path(root))
    return sorted(p.name for p in folder.iterdir() if (p / "color").is_dir())


def find_annotation(root: str | os.PathLike, sequence: str) -> Path | None:
    """``ROOT/Anotation/<sequence>.pkl`` or ``.npz`` (npz preferred: no unpickling), if any."""
    root = Path(root)
    for folder in ANNOTATION_FOLDERS:
        for suffix in (".npz", ".pkl"):
            candidate = root / folder / f"{sequence}{suffix}"
            if candidate.is_file():
                return candidate
    return None


def _load_annotation_dict(path: Path) -> dict[str, Any]:
    """The annotation as the nested pkl dict, whichever file format it is in."""
    if path.suffix.lower() == ".npz":
        flat = load_npz_arrays(path, "annotation file",
                               "the file may be truncated; re-create it (docs/formats.md)")
        annotation: dict[str, Any] = {}
        if "video" in flat:
            annotation["video"] = flat["video"]
        for group, _ in GROUPS:
            annotation[group] = {
                key: flat[f"{group}_{key}"] for key in _GROUP_KEYS if f"{group}_{key}" in flat
            }
        return annotation
    annotation = safe_load_pickle(path)
    if not isinstance(annotation, dict):
        raise DataError(
            f"annotation file {path} holds a {type(annotation).__name__}, not a dict",
            hint="see docs/formats.md for the SurgicalMotion annotation layout",
        )
    return annotation


def annotation_to_npz_dict(annotation: dict[str, Any]) -> dict[str, np.ndarray]:
    """Flatten a SurgicalMotion annotation dict to the ``.npz`` keys (for ``np.savez``).

    Example:
        >>> ann = {"tools": {"query_points": np.zeros((1, 0, 3))}}
        >>> sorted(annotation_to_npz_dict(ann))
        ['tools_query_points']
    """
    flat: dict[str, np.ndarray] = {}
    if "video" in annotation:
        flat["video"] = np.asarray(annotation["video"])
    for group, _ in GROUPS:
        for key, value in annotation.get(group, {}).items():
            flat[f"{group}_{key}"] = np.asarray(value)
    return flat


def read_surgicalmotion_annotation(
    path: str | os.PathLike,
    num_frames: int | None = None,
    size: tuple[int, int] | None = None,
    out_of_view: str = "occluded",
) -> tuple[GroundTruth, np.ndarray | None]:
    """Read a SurgicalMotion annotation (``.pkl`` through the restricted unpickler, or ``.npz``).

    Args:
        path: the annotation file.
        num_frames: T of the frames it annotates; a different T in the file is an error.
        size: ``(W, H)`` of the frames; a ``video`` of another size is an error.
        out_of_view: ``"occluded"`` or ``"unlabelled"`` (see the module doc).

    Returns:
        The ground truth (tools then tissue), and the annotation's ``video`` uint8
        ``[T, H, W, 3]`` if it has one (else None).

    Raises:
        DataError: naming the file and the key, for a missing key or a wrong shape; naming
            the file, the group, the query's row and its value, for a query point outside the
            frame (``size``, else the ``video``'s) or outside ``[0, T)``. Target points may
            leave the frame; query points may not.
    """
    path = Path(path)
    if out_of_view not in OUT_OF_VIEW_RULES:
        raise DataError(
            f"out_of_view must be one of {OUT_OF_VIEW_RULES}, got {out_of_view!r}",
            hint="use data.out_of_view=occluded (TAP-Vid) or unlabelled (the paper's script)",
        )
    annotation = _load_annotation_dict(path)
    source = str(path)

    video = None
    if "video" in annotation:
        video = check_array(annotation["video"], "video", source, 5, last=3)
        if video.shape[0] != 1:
            raise DataError(
                f"{source}: 'video' has shape {video.shape}; expected [1, T, H, W, 3]",
                hint="see docs/formats.md",
            )
        video = video[0]
        if video.dtype != np.uint8:
            raise DataError(
                f"{source}: 'video' has dtype {video.dtype}; expected uint8",
                hint="see docs/formats.md",
            )
        if num_frames is None:
            num_frames = video.shape[0]
        elif video.shape[0] != num_frames:
            raise DataError(
                f"{source}: 'video' has {video.shape[0]} frames but the sequence has {num_frames}",
                hint="the annotation belongs to another version of the sequence",
            )
        check_frame_size(
            f"{source}: 'video'",
            video.shape[2],
            video.shape[1],
            size,
            hint="the annotation belongs to frames of another size; check the sequence",
        )
        if size is None:
            size = (video.shape[2], video.shape[1])

    tyx_parts, xy_parts, occ_parts, group_parts = [], [], [], []
    for group, label in GROUPS:
        if group not in annotation:
            raise DataError(
                f"{source}: no {group!r} key (found {sorted(map(str, annotation))})",
                hint="a SurgicalMotion annotation has 'tools' and 'tissue' dicts (docs/formats.md)",
            )
        part = annotation[group]
        if not isinstance(part, dict):
            raise DataError(f"{source}: {group!r} is a {type(part).__name__}, not a dict")
        for key in ("query_points", "target_points", "occluded"):
            if key not in part:
                prefix = f"{group}_" if path.suffix.lower() == ".npz" else f"{group}."
                raise DataError(
                    f"{source}: missing key {prefix}{key}",
                    hint="see docs/formats.md for the annotation keys",
                )
        tyx = check_array(part["query_points"], f"{group}.query_points", source, 3, last=3)
        xy = check_array(part["target_points"], f"{group}.target_points", source, 4, last=2)
        occ = check_array(part["occluded"], f"{group}.occluded", source, 3)
        for array, key in ((tyx, "query_points"), (xy, "target_points"), (occ, "occluded")):
            _check_numeric(array, f"{group}.{key}", source)
        n = tyx.shape[1]
        t_file = xy.shape[2]
        if num_frames is None:
            num_frames = t_file
        if tyx.shape[0] != 1 or xy.shape[:2] != (1, n) or occ.shape != (1, n, t_file):
            raise DataError(
                f"{source}: {group} arrays disagree: query_points {tyx.shape}, target_points "
                f"{xy.shape}, occluded {occ.shape}; expected [1, N, 3], [1, N, T, 2], [1, N, T]",
                hint="see docs/formats.md",
            )
        if t_file != num_frames:
            raise DataError(
                f"{source}: {group}.target_points covers {t_file} frames but the sequence "
                f"has {num_frames}",
                hint="the annotation belongs to another version of the sequence",
            )
        if n and size is not None:
            validate_queries(
                Queries.from_tyx(tyx[0]),
                num_frames,
                size,
                source=f"{source}: {group}.query_points",
                hint="query_points are (t, y, x) in pixels of the frames; the annotation may "
                "belong to frames of another size",
            )
        tyx_parts.append(tyx[0].astype(np.float64))
        xy_parts.append(xy[0].astype(np.float32))
        occ_parts.append(occ[0].astype(bool))
        group_parts.append(np.full(n, label, dtype=np.int8))

    xy = np.concatenate(xy_parts)
    occluded = np.concatenate(occ_parts)
    out = (xy[..., 0] < 0) & (xy[..., 1] < 0)
    xy[out] = np.nan
    occluded = occluded | out
    labelled = ~out if out_of_view == "unlabelled" else np.ones_like(out)
    truth = GroundTruth(
        queries=Queries.from_tyx(np.concatenate(tyx_parts), group=np.concatenate(group_parts)),
        tracks=Tracks(xy, occluded),
        labelled=labelled,
    )
    if len(truth.queries) and num_frames is not None:
        bad = np.flatnonzero((truth.queries.t < 0) | (truth.queries.t >= num_frames))
        if bad.size:
            raise DataError(
                f"{source}: query {bad[0]} is at frame {truth.queries.t[bad[0]]}, outside "
                f"[0, {num_frames})",
                hint="the annotation belongs to another version of the sequence",
            )
    return truth, video


def read_surgicalmotion(
    root: str | os.PathLike,
    sequence: str,
    *,
    annotation: str | os.PathLike | None = None,
    max_frames: int | None = None,
    stride: int = 1,
    mask_threshold: float = DEFAULT_MASK_THRESHOLD,
    out_of_view: str = "occluded",
    fps: float = DEFAULT_FPS,
) -> Clip:
    """Read one sequence of a SurgicalMotion root.

    Args:
        root: the dataset root (holds ``data/`` and ``Anotation/``).
        sequence: the sequence name (a folder of ``ROOT/data``).
        annotation: an annotation file to use instead of ``ROOT/Anotation/<seq>.{npz,pkl}``.
        max_frames: keep at most this many frames (after ``stride``).
        stride: keep every ``stride``-th frame.
        mask_threshold: mask pixels above this (channel sum) are tools.
        out_of_view: ``"occluded"`` or ``"unlabelled"`` (module doc).
        fps: the frame rate to record (the layout has none), divided by ``stride``.

    Returns:
        A :class:`~tapkit.types.Clip` with masks if ``mask/`` exists and ground truth (and
        queries = the truth's queries) if an annotation exists. Without a ``color/`` folder the
        frames are taken from the annotation's ``video``.

    Raises:
        DataError: naming the folder or file at fault.
    """
    root = Path(root)
    seq_folder = _data_folder(root) / sequence
    if not seq_folder.is_dir():
        known = list_sequences(root)
        raise DataError(
            f"no sequence {sequence!r} in {root / 'data'}",
            hint=f"choose one of: {', '.join(known[:20]) or '(none found)'}",
        )
    ann_path = Path(annotation) if annotation is not None else find_annotation(root, sequence)
    if annotation is not None and not ann_path.is_file():
        raise DataError(f"annotation file {ann_path} does not exist", hint="check the path")

    color = seq_folder / "color"
    frame_files = list_frame_files(color) if color.is_dir() else []
    truth: GroundTruth | None = None
    ann_video: np.ndarray | None = None
    if frame_files:
        check_frame_numbering(frame_files, color)
        index = select_indices(len(frame_files), max_frames, stride)
        frames = read_frame_files([frame_files[i] for i in index], source=color)
        total = len(frame_files)
    elif ann_path is not None:
        # Some copies ship only the annotation; its video is the frames then.
        truth, ann_video = read_surgicalmotion_annotation(ann_path, out_of_view=out_of_view)
        if ann_video is None:
            raise DataError(
                f"{color} holds no frames and {ann_path} has no 'video'",
                hint="give the sequence's color/ frames",
            )
        index = select_indices(len(ann_video), max_frames, stride)
        if len(index) < 2:
            raise DataError(f"{ann_path}: fewer than 2 frames after selection")
        frames = np.ascontiguousarray(ann_video[index])
        total = len(ann_video)
    else:
        raise DataError(
            f"sequence folder {seq_folder} has no frames in color/ and no annotation",
            hint="check the dataset copy",
        )

    masks = None
    mask_folder = seq_folder / "mask"
    if mask_folder.is_dir():
        masks = read_masks(
            mask_folder,
            frame_files=frame_files or None,
            num_frames=len(frames),
            size=(frames.shape[2], frames.shape[1]),
            threshold=mask_threshold,
            max_frames=max_frames,
            stride=stride,
        )
    else:
        logger.info("%s: no mask/ folder; the clip has no tool masks", seq_folder)

    if ann_path is not None and truth is None:
        truth, _ = read_surgicalmotion_annotation(
            ann_path,
            num_frames=total,
            size=(frames.shape[2], frames.shape[1]),
            out_of_view=out_of_view,
        )
    if truth is not None:
        truth = select_truth_frames(truth, index, source=str(ann_path))
    elif ann_path is None:
        logger.info("%s: no annotation in %s; the clip has no ground truth", sequence, root)

    return Clip(
        name=sequence,
        frames=frames,
        masks=masks,
        queries=truth.queries if truth is not None else None,
        truth=truth,
        fps=float(fps) / int(stride or 1),
        source=str(seq_folder),
    )
