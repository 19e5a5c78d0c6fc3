"""TAP-Vid pickles (DAVIS, Kinetics, RGB-Stacking), loaded through the restricted unpickler.

The file is a dict ``video_name -> {video, points, occluded}`` (DAVIS) or a list of such dicts
(Kinetics, RGB-Stacking): ``video`` uint8 ``[T, H, W, 3]`` RGB or a list of encoded JPEG / PNG
frames, ``points`` float ``[N, T, 2]`` (x, y) normalised so that (0, 0) is the top-left *corner*
of the image and (1, 1) the bottom-right corner, ``occluded`` bool ``[N, T]``. The ``.npz``
alternative (no unpickling) holds the same arrays under the keys ``<video_name>/video``,
``<video_name>/points``, ``<video_name>/occluded``, videos in file order; ``video`` is then
always uint8 ``[T, H, W, 3]`` (:func:`tapvid_to_npz_dict` decodes encoded frames).

Pixel mapping. tapnet's readers multiply by the frame size (``x * W``), a corner-origin pixel
coordinate. tapkit's origin is the centre of the top-left pixel, half a pixel further in, so::

    x_tapkit = x_norm * W - 0.5        y_tapkit = y_norm * H - 0.5

TAP-Vid metrics compare differences of positions, which this shift does not change, so scores
equal the official ones. Queries are sampled from the pixel tracks with tapkit.eval's
:func:`~tapkit.eval.sample_queries_first` / :func:`~tapkit.eval.sample_queries_strided` (the
official samplers), so ground truth holds one row per query (strided mode repeats tracks).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from tapkit.data.frames import select_indices, to_rgb8
from tapkit.data.queries import validate_queries
from tapkit.data.safe_pickle import load_npz_arrays, safe_load_pickle
from tapkit.data.truth import check_array, select_truth_frames
from tapkit.errors import DataError
from tapkit.types import Clip, GroundTruth, Queries, Tracks

__all__ = [
    "QUERY_MODES",
    "list_tapvid_videos",
    "load_tapvid_file",
    "normalised_to_pixels",
    "pixels_to_normalised",
    "read_tapvid",
    "read_tapvid_all",
    "tapvid_to_npz_dict",
]

#: Query sampling rules (tapnet's names).
QUERY_MODES = ("first", "strided")
#: TAP-Vid's frame rates are not stored; DAVIS is 24 fps, Kinetics clips are resampled to 25.
_TAPVID_FPS = 25.0
#: The keys of one video's entry, in a pkl entry and after ``<video_name>/`` in an npz.
_ENTRY_KEYS = ("video", "points", "occluded")


def normalised_to_pixels(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """TAP-Vid normalised (x, y) -> tapkit pixels (origin at the top-left pixel centre).

    Example:
        >>> normalised_to_pixels(np.array([[0.0, 0.0], [1.0, 1.0]]), (4, 2)).tolist()
        [[-0.5, -0.5], [3.5, 1.5]]
    """
    scale = np.asarray(size, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) * scale - 0.5).astype(np.float32)


def pixels_to_normalised(xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`normalised_to_pixels`."""
    scale = np.asarray(size, dtype=np.float64)
    return ((np.asarray(xy, dtype=np.float64) + 0.5) / scale).astype(np.float32)


def tapvid_to_npz_dict(content: dict | list) -> dict[str, np.ndarray]:
    """Flatten a loaded TAP-Vid pkl (dict or list of entries) to the ``.npz`` keys.

    Encoded frames are decoded, so that the npz needs no pickle.

    Example:
        >>> entry = {"video": np.zeros((2, 1, 1, 3), np.uint8), "points": np.zeros((0, 2, 2)),
        ...          "occluded": np.zeros((0, 2), bool)}
        >>> sorted(tapvid_to_npz_dict({"bear": entry}))
        ['bear/occluded', 'bear/points', 'bear/video']
    """
    items = content.items() if isinstance(content, dict) else enumerate(content)
    flat: dict[str, np.ndarray] = {}
    for name, entry in items:
        for key in _ENTRY_KEYS:
            value = entry[key]
            if key == "video":
                value = _decode_video(value, f"video {name!r}")
            flat[f"{name}/{key}"] = np.asarray(value)
    return flat


def _load_tapvid_npz(path: Path) -> dict[str, dict[str, Any]]:
    """The ``name -> entry`` dict of a TAP-Vid ``.npz`` (module doc)."""
    flat = load_npz_arrays(
        path, "TAP-Vid file",
        "the file may be truncated or not an npz; re-create it (docs/formats.md)",
    )
    entries: dict[str, dict[str, Any]] = {}
    for key, array in flat.items():
        name, _, field = key.rpartition("/")
        if not name or field not in _ENTRY_KEYS:
            raise DataError(
                f"TAP-Vid file {path}: key {key!r} is not <video_name>/video, /points or /occluded",
                hint="see docs/formats.md (TAP-Vid npz)",
            )
        entries.setdefault(name, {})[field] = array
    return entries


def load_tapvid_file(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Load a TAP-Vid pkl or npz as an ordered ``name -> entry`` dict.

    A list (Kinetics, RGB-Stacking) is named by position: ``"0"``, ``"1"``, ...

    Raises:
        DataError: for a missing file, a refused pickle, or a top level that is neither a dict
            nor a list of dicts.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"TAP-Vid file {path} does not exist", hint="check data.path")
    content = _load_tapvid_npz(path) if path.suffix.lower() == ".npz" else safe_load_pickle(path)
    if isinstance(content, dict):
        entries = {str(k): v for k, v in content.items()}
    elif isinstance(content, list | tuple):
        entries = {str(i): v for i, v in enumerate(content)}
    else:
        raise DataError(
            f"TAP-Vid file {path} holds a {type(content).__name__}; expected a dict of videos "
            "or a list of videos",
            hint="see docs/formats.md (TAP-Vid)",
        )
    for name, entry in entries.items():
        if not isinstance(entry, dict):
            raise DataError(
                f"TAP-Vid file {path}: video {name!r} is a {type(entry).__name__}, not a dict",
                hint="see docs/formats.md (TAP-Vid)",
            )
    if not entries:
        raise DataError(f"TAP-Vid file {path} holds no video", hint="check the file")
    return entries


def list_tapvid_videos(path: str | os.PathLike) -> list[str]:
    """The video names of a TAP-Vid pkl, in file order."""
    return list(load_tapvid_file(path))


def _decode_video(video: Any, source: str) -> np.ndarray:
    """``video`` as uint8 ``[T, H, W, 3]`` RGB (decoding JPEG / PNG bytes if needed)."""
    import cv2

    if isinstance(video, list | tuple) and video and isinstance(video[0], bytes | bytearray):
        frames = []
        for i, data in enumerate(video):
            image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise DataError(
                    f"{source}: encoded frame {i} of 'video' cannot be decoded",
                    hint="the file may be damaged; re-download it",
                )
            frames.append(to_rgb8(image, f"{source} frame {i}"))
        shapes = {f.shape for f in frames}
        if len(shapes) > 1:
            raise DataError(f"{source}: encoded frames of different sizes: {sorted(shapes)}")
        return np.stack(frames)
    array = check_array(video, "video", source, 4, last=3)
    if array.dtype != np.uint8:
        raise DataError(
            f"{source}: 'video' has dtype {array.dtype}; expected uint8",
            hint="see docs/formats.md (TAP-Vid)",
        )
    return array


def _entry_to_clip(
    name: str,
    entry: dict[str, Any],
    source: str,
    query_mode: str,
    query_stride: int,
    max_frames: int | None,
    stride: int,
) -> Clip:
    from tapkit.eval import sample_queries_first, sample_queries_strided

    for key in ("video", "points", "occluded"):
        if key not in entry:
            raise DataError(
                f"{source}: video {name!r} has no {key!r} (found {sorted(map(str, entry))})",
                hint="a TAP-Vid entry has 'video', 'points' and 'occluded'",
            )
    where = f"{source} [{name}]"
    frames = _decode_video(entry["video"], where)
    points = check_array(entry["points"], "points", where, 3, last=2)
    occluded = check_array(entry["occluded"], "occluded", where, 2)
    for key, array in (("points", points), ("occluded", occluded)):
        if array.dtype.kind not in "biuf":  # numeric strings would otherwise be parsed
            raise DataError(
                f"{where}: {key!r} holds {array.dtype} values; expected numbers",
                hint="see docs/formats.md (TAP-Vid)",
            )
    occluded = occluded.astype(bool)
    num_frames, height, width = frames.shape[:3]
    if points.shape[1] != num_frames or occluded.shape != points.shape[:2]:
        raise DataError(
            f"{where}: 'points' {points.shape} and 'occluded' {occluded.shape} do not match "
            f"the {num_frames} frames of 'video'; expected [N, T, 2] and [N, T]",
            hint="see docs/formats.md (TAP-Vid)",
        )
    pixels = normalised_to_pixels(points, (width, height))
    try:
        if query_mode == "first":
            sampled = sample_queries_first(occluded, pixels, frames)
        else:
            sampled = sample_queries_strided(occluded, pixels, frames, query_stride=query_stride)
    except ValueError as exc:  # e.g. no track visible in any frame
        raise DataError(f"{where}: cannot sample queries: {exc}", hint="check the file") from exc
    truth = GroundTruth(
        queries=Queries.from_tyx(sampled["query_points"][0]),
        tracks=Tracks(sampled["target_points"][0], sampled["occluded"][0]),
        labelled=np.ones(sampled["occluded"][0].shape, dtype=bool),
    )
    if len(truth.queries):  # tracks may leave the frame; a query point may not
        validate_queries(
            truth.queries,
            num_frames,
            (width, height),
            source=f"{where}: query sampled from 'points'",
            hint="'points' are (x, y) normalised to [0, 1]; a visible point outside it is a "
            "damaged entry (mark it occluded or fix the file)",
        )
    index = select_indices(num_frames, max_frames, stride)
    if len(index) < 2:
        raise DataError(f"{where}: fewer than 2 frames after selection", hint="check max_frames")
    truth = select_truth_frames(truth, index, source=where)
    return Clip(
        name=name,
        frames=np.ascontiguousarray(frames[index]),
        queries=truth.queries,
        truth=truth,
        fps=_TAPVID_FPS / int(stride or 1),
        source=f"{source}:{name}",
    )


def _check_query_mode(query_mode: str) -> None:
    if query_mode not in QUERY_MODES:
        raise DataError(
            f"unknown query_mode {query_mode!r}; choose one of {QUERY_MODES}",
            hint="data.query_mode=first (one query per track) or strided (every 5th frame)",
        )


def read_tapvid(
    path: str | os.PathLike,
    video: str | int | None = None,
    *,
    query_mode: str = "first",
    query_stride: int = 5,
    max_frames: int | None = None,
    stride: int = 1,
) -> Clip:
    """Read one video of a TAP-Vid pkl as a clip with ground truth and queries.

    Args:
        path: the ``.pkl`` file (e.g. ``tapvid_davis.pkl``), or its ``.npz`` form (module doc).
        video: the video's name, or its position in the file (int or digit string that is not
            itself a name); None: the first video.
        query_mode: ``"first"`` or ``"strided"`` (tapnet's samplers).
        query_stride: the spacing of ``strided`` query frames.
        max_frames: keep at most this many frames (after ``stride``); queries are sampled on
            the full video first, then re-queried where their frame is dropped.
        stride: keep every ``stride``-th frame.

    Returns:
        The clip, coordinates in tapkit pixels (module doc), group unknown (-1).

    Raises:
        DataError: for an unknown video, bad keys or shapes, naming the file and video.
    """
    _check_query_mode(query_mode)
    path = Path(path)
    entries = load_tapvid_file(path)
    names = list(entries)
    if video is None:
        name = names[0]
    elif str(video) in entries:
        name = str(video)
    elif isinstance(video, int) or str(video).lstrip("-").isdigit():
        position = int(video)
        if not -len(names) <= position < len(names):
            raise DataError(
                f"TAP-Vid file {path} has {len(names)} videos; index {position} is out of range",
                hint=f"use a name ({', '.join(names[:10])}...) or an index below {len(names)}",
            )
        name = names[position]
    else:
        raise DataError(
            f"TAP-Vid file {path} has no video {video!r}",
            hint=f"choose one of: {', '.join(names[:30])}",
        )
    return _entry_to_clip(
        name, entries[name], str(path), query_mode, query_stride, max_frames, stride
    )


def read_tapvid_all(
    path: str | os.PathLike,
    *,
    query_mode: str = "first",
    query_stride: int = 5,
    max_frames: int | None = None,
    stride: int = 1,
) -> list[Clip]:
    """Every video of a TAP-Vid pkl as clips (see :func:`read_tapvid`)."""
    _check_query_mode(query_mode)
    path = Path(path)
    entries = load_tapvid_file(path)
    return [
        _entry_to_clip(name, entry, str(path), query_mode, query_stride, max_frames, stride)
        for name, entry in entries.items()
    ]
