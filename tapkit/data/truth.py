"""Ground-truth helpers shared by the dataset readers: validation and frame selection."""

from __future__ import annotations

import logging

import numpy as np

from tapkit.errors import DataError
from tapkit.types import GroundTruth, Queries, Tracks

__all__ = ["select_truth_frames", "truth_from_arrays"]

logger = logging.getLogger(__name__)


def truth_from_arrays(
    query_tyx: np.ndarray,
    target_xy: np.ndarray,
    occluded: np.ndarray,
    labelled: np.ndarray | None = None,
    group: np.ndarray | None = None,
) -> GroundTruth:
    """Assemble a :class:`~tapkit.types.GroundTruth` from boundary-format arrays.

    Args:
        query_tyx: ``[N, 3]`` ``(t, y, x)`` pixels.
        target_xy: ``[N, T, 2]`` ``(x, y)`` pixels, NaN where not annotated.
        occluded: ``[N, T]`` bool.
        labelled: ``[N, T]`` bool; None: every entry.
        group: ``[N]`` int; None: unknown.

    Returns:
        The ground truth, ``tracks.occlusion_score`` = ``occluded`` as float.
    """
    target_xy = np.asarray(target_xy, dtype=np.float32)
    occluded = np.asarray(occluded, dtype=bool)
    if labelled is None:
        labelled = np.ones(occluded.shape, dtype=bool)
    return GroundTruth(
        queries=Queries.from_tyx(query_tyx, group=group),
        tracks=Tracks(target_xy, occluded),
        labelled=np.asarray(labelled, dtype=bool),
    )


def select_truth_frames(truth: GroundTruth, index: np.ndarray, source: str = "") -> GroundTruth:
    """Keep the frames ``index`` of a ground truth (``max_frames`` / ``stride`` selection).

    A point whose query frame is kept keeps its query (its ``t`` renumbered). A point whose
    query frame is dropped is re-queried at its first kept frame where it is labelled, visible
    and annotated (finite); a point with no such frame is dropped (logged).

    Args:
        truth: ground truth over the original ``T`` frames.
        index: int ``[T']``, increasing frame indices kept.
        source: for the log message.

    Returns:
        Ground truth over ``T'`` frames.
    """
    index = np.asarray(index, dtype=np.int64)
    num_frames = truth.tracks.num_frames
    if len(index) == num_frames and np.array_equal(index, np.arange(num_frames)):
        return truth
    xy = truth.tracks.xy[:, index]
    occluded = truth.tracks.occluded[:, index]
    score = truth.tracks.occlusion_score[:, index]
    labelled = truth.labelled[:, index]
    position = {int(t): i for i, t in enumerate(index)}
    usable = labelled & ~occluded & np.isfinite(xy).all(axis=-1)

    keep, new_t, new_xy = [], [], []
    for n in range(truth.tracks.num_points):
        t = int(truth.queries.t[n])
        if t in position:
            keep.append(n)
            new_t.append(position[t])
            new_xy.append(truth.queries.xy[n])
            continue
        visible = np.flatnonzero(usable[n])
        if visible.size:
            keep.append(n)
            new_t.append(int(visible[0]))
            new_xy.append(xy[n, visible[0]])
    dropped = truth.tracks.num_points - len(keep)
    if dropped:
        logger.info(
            "%s: %d of %d ground-truth points are not visible in the selected frames; dropped",
            source or "ground truth",
            dropped,
            truth.tracks.num_points,
        )
    keep_index = np.asarray(keep, dtype=np.int64)
    return GroundTruth(
        queries=Queries(
            t=np.asarray(new_t, dtype=np.int64),
            xy=np.asarray(new_xy, dtype=np.float32).reshape(-1, 2),
            group=truth.queries.group[keep_index],
        ),
        tracks=Tracks(xy[keep_index], occluded[keep_index], score[keep_index]),
        labelled=labelled[keep_index],
    )


def check_array(
    value: object,
    key: str,
    source: str,
    ndim: int,
    last: int | None = None,
) -> np.ndarray:
    """``value`` as an array of ``ndim`` dims (and last dim ``last``), or a DataError naming
    ``source`` and ``key``."""
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise DataError(
            f"{source}: {key!r} is not an array ({type(value).__name__})",
            hint="see docs/formats.md for the expected keys and shapes",
        ) from exc
    if array.ndim != ndim or (last is not None and array.shape[-1] != last):
        expected = f"{ndim} dimensions" + (f" with the last of size {last}" if last else "")
        raise DataError(
            f"{source}: {key!r} has shape {array.shape}; expected {expected}",
            hint="see docs/formats.md for the expected keys and shapes",
        )
    return array


def scorable(truth: GroundTruth, source: str = "") -> np.ndarray:
    """bool [N, T]: the labelled entries that can be scored.

    An entry marked visible (``occluded=False``) whose position is NaN or infinite is
    inconsistent: no protocol can score it (the TAP-Vid in-view test would silently read it as
    hidden), so it is excluded, with a warning naming how many and which points. Hidden
    entries without a position are normal and kept.
    """
    labelled = np.asarray(truth.labelled, bool)
    finite = np.isfinite(np.asarray(truth.tracks.xy, np.float64)).all(axis=-1)
    bad = labelled & ~np.asarray(truth.tracks.occluded, bool) & ~finite
    if bad.any():
        points = np.flatnonzero(bad.any(axis=1))
        shown = ", ".join(str(p) for p in points[:10]) + (", ..." if len(points) > 10 else "")
        logger.warning(
            "%s: %d ground-truth entries of %d points (%s) are marked visible but have no "
            "finite position; they are excluded from scoring (fix the annotation: mark them "
            "occluded or give their position)",
            source or "ground truth", int(bad.sum()), len(points), shown,
        )
    return labelled & ~bad
