"""One video's tracks as the counting core sees them under a protocol.

:func:`scoring_entries` checks the arrays, rescales both tracks to the 256x256 scoring frame
(:func:`scale_to_scored_frame`), applies the protocol's occlusion rules and builds the mask of
the (point, frame) entries that count: a :class:`ScoringEntries`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from tapkit.eval.rules import (
    SCORED_FRAME_SIZE,
    TAPVID_QUERY_MODES,
    OutOfBoundsRule,
    ScoreProtocol,
    parse_frame_size,
    parse_oob_rule,
    parse_protocol,
)
from tapkit.eval.tapvid import evaluation_points_for_queries

__all__ = [
    "ScoringEntries",
    "check_shape",
    "scale_to_scored_frame",
    "scoring_entries",
]


@dataclasses.dataclass(frozen=True)
class ScoringEntries:
    """One video's arrays as the counting core sees them under a protocol.

    Attributes:
        pred_xy: ``[N, T, 2]`` float64 predictions in the 256x256 frame.
        pred_occluded: ``[N, T]`` bool predicted occlusion, after the protocol's OOB rule.
        gt_xy: ``[N, T, 2]`` float64 ground truth in the 256x256 frame.
        gt_occluded: ``[N, T]`` bool ground-truth occlusion, after the protocol's view rule.
        evaluated: ``[N, T]`` bool, the entries that count.
        labelled: ``[N, T]`` bool, the entries that carry labels (all True without sparse labels).
    """

    pred_xy: np.ndarray
    pred_occluded: np.ndarray
    gt_xy: np.ndarray
    gt_occluded: np.ndarray
    evaluated: np.ndarray
    labelled: np.ndarray


def scale_to_scored_frame(xy: np.ndarray, frame_size: Sequence[float]) -> np.ndarray:
    """Rescale ``(x, y)`` pixels of a ``W x H`` frame to the 256x256 scoring frame.

    ``x * 256 / W`` and ``y * 256 / H`` in float64; bit-identical to the reference's
    ``xy / (W / 256, H / 256)``.

    Args:
        xy: ``[..., 2]`` ``(x, y)`` pixels.
        frame_size: ``(W, H)`` of the frames ``xy`` refers to.

    Returns:
        ``[..., 2]`` float64.

    Example:
        >>> scale_to_scored_frame(np.array([427.0, 240.0]), (854, 480)).tolist()
        [128.0, 128.0]
    """
    size = np.asarray(frame_size, dtype=np.float64)
    return np.asarray(xy, dtype=np.float64) * float(SCORED_FRAME_SIZE) / size


def scoring_entries(
    pred_xy: np.ndarray,
    pred_occluded: np.ndarray,
    gt_xy: np.ndarray,
    gt_occluded: np.ndarray,
    query_points: np.ndarray,
    frame_size: Sequence[float],
    protocol: str | ScoreProtocol = ScoreProtocol.TAPVID_FIRST,
    labelled: np.ndarray | None = None,
    oob_rule: str | OutOfBoundsRule | None = None,
) -> ScoringEntries:
    """Apply a protocol's rules to one video: rescale, fix occlusion, build the evaluation mask.

    Args and raises: as :func:`score_tracks`.

    Returns:
        The :class:`ScoringEntries` that :func:`score_tracks` counts.
    """
    protocol = parse_protocol(protocol)
    pred_xy = np.asarray(pred_xy)
    gt_xy = np.asarray(gt_xy)
    query_points = np.asarray(query_points)
    if gt_xy.ndim != 3 or gt_xy.shape[-1] != 2:
        raise ValueError(f"gt_xy must be [N, T, 2], got shape {gt_xy.shape}")
    num_points, num_frames = gt_xy.shape[:2]
    check_shape("pred_xy", pred_xy, (num_points, num_frames, 2))
    pred_occluded = _as_bool("pred_occluded", pred_occluded, (num_points, num_frames))
    gt_occluded = _as_bool("gt_occluded", gt_occluded, (num_points, num_frames))
    check_shape("query_points", query_points, (num_points, 3))
    scored_query_frame = np.round(query_points[:, 0])
    if not np.all((scored_query_frame >= 0) & (scored_query_frame < num_frames)):
        # The official metric would wrap negative frames around; here it is a caller's bug.
        raise ValueError(f"query frames must round to 0..{num_frames - 1}")
    width, height = parse_frame_size(frame_size)
    labelled_entries = _parse_labelled(labelled, num_points, num_frames)

    pred_scored = scale_to_scored_frame(pred_xy, (width, height))
    gt_scored = scale_to_scored_frame(gt_xy, (width, height))

    if protocol in TAPVID_QUERY_MODES:
        if oob_rule is not None:
            raise ValueError(
                "oob_rule applies to the 'surgmotion_paper' protocol only; "
                f"{protocol.value!r} takes predicted occlusion as it is"
            )
        # Tested in input pixels, so that rounding in the rescale cannot move a point in or out.
        gx, gy = gt_xy[..., 0], gt_xy[..., 1]
        in_view = (gx >= 0) & (gx < width) & (gy >= 0) & (gy < height)  # NaN: not in view
        gt_occluded = gt_occluded | ~in_view
        evaluated = evaluation_points_for_queries(
            query_points, num_frames, TAPVID_QUERY_MODES[protocol]
        )
    else:
        rule = parse_oob_rule(oob_rule)
        px, py = pred_scored[..., 0], pred_scored[..., 1]
        if rule is OutOfBoundsRule.FIXED:
            outside = (px < 0) | (px >= SCORED_FRAME_SIZE) | (py < 0) | (py >= SCORED_FRAME_SIZE)
        else:
            outside = (px < 0) | (px > width - 1) | (py < 0) | (py > height - 1)
        pred_occluded = pred_occluded | outside
        missing_gt = (gt_scored[..., 0] < 0) & (gt_scored[..., 1] < 0)
        evaluated = evaluation_points_for_queries(query_points, num_frames, "strided") & ~missing_gt

    return ScoringEntries(
        pred_xy=pred_scored,
        pred_occluded=pred_occluded,
        gt_xy=gt_scored,
        gt_occluded=gt_occluded,
        evaluated=evaluated & labelled_entries,
        labelled=labelled_entries,
    )


def _parse_labelled(labelled: np.ndarray | None, num_points: int, num_frames: int) -> np.ndarray:
    if labelled is None:
        return np.ones((num_points, num_frames), dtype=bool)
    labelled = np.asarray(labelled)
    if labelled.dtype != bool:
        raise ValueError(f"labelled must be bool, got dtype {labelled.dtype}")
    if labelled.shape == (num_frames,):
        return np.broadcast_to(labelled, (num_points, num_frames))
    if labelled.shape == (num_points, num_frames):
        return labelled
    raise ValueError(
        f"labelled must be [T] = ({num_frames},) or [N, T] = ({num_points}, {num_frames}), "
        f"got shape {labelled.shape}"
    )


def check_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")


def _as_bool(name: str, array: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(array)
    check_shape(name, array, shape)
    return array.astype(bool, copy=False)
