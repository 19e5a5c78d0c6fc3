"""TAP-Vid metrics and query sampling, with the semantics of the official implementation.

The functions here re-implement, with the same argument names, argument order, outputs and
numerical behaviour, three functions of google-deepmind/tapnet
(``tapnet/tapvid/evaluation_datasets.py``): :func:`compute_tapvid_metrics`,
:func:`sample_queries_first` and :func:`sample_queries_strided`. The rules they encode, all taken
from that source:

* Query points are ``(t, y, x)``; tracks are ``(x, y)``. The query frame is ``np.round(t)``
  (round half to even) cast to int32, and it indexes a ``T x T`` table, so a negative frame wraps
  around like any numpy index and a frame ``>= T`` raises ``IndexError``.
* ``'first'``: only frames strictly after the query frame are scored. ``'strided'``: every frame
  except the query frame. The query frame itself is never scored.
* "Within" is ``squared distance < thresh**2`` (strict), computed in the inputs' dtype.
* Counts are pooled over all points and frames of a video (or of a track with
  ``get_trackwise_metrics``); every ratio is a plain numpy division, so a video with no evaluated
  entry (or no visible one) gives ``nan`` together with numpy's ``RuntimeWarning``.
* The two averages are means over the five thresholds, ``nan`` if any term is ``nan``.

One counting core, :func:`compute_tapvid_metrics_masked`, takes an explicit evaluation mask;
:func:`compute_tapvid_metrics` only builds the official mask and calls it. Protocols that must
exclude individual entries (sparse labels, missing ground truth) call the core directly.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "QUERY_MODES",
    "THRESHOLDS",
    "compute_tapvid_metrics",
    "compute_tapvid_metrics_masked",
    "evaluation_points_for_queries",
    "sample_queries_first",
    "sample_queries_strided",
]

THRESHOLDS: tuple[int, ...] = (1, 2, 4, 8, 16)
"""Distance thresholds in pixels of a 256x256 frame."""

QUERY_MODES: tuple[str, ...] = ("first", "strided")
"""The query modes the official metric accepts."""

METRIC_NAMES: tuple[str, ...] = (
    "occlusion_accuracy",
    *(f"{kind}_{t}" for t in THRESHOLDS for kind in ("pts_within", "jaccard")),
    "average_jaccard",
    "average_pts_within_thresh",
)
"""The 13 outputs, in the order the official function inserts them into its dict."""


def evaluation_points_for_queries(
    query_points: np.ndarray, num_frames: int, query_mode: str
) -> np.ndarray:
    """Which (point, frame) entries the official rule scores.

    Args:
        query_points: ``[..., N, 3]`` query points ``(t, y, x)``; only ``t`` is read.
        num_frames: T, the number of frames of the tracks.
        query_mode: ``'first'`` (frames after the query frame) or ``'strided'`` (all frames but
            the query frame).

    Returns:
        Boolean ``[..., N, T]``, True where the entry is scored.

    Raises:
        ValueError: for an unknown ``query_mode``.

    Example:
        >>> q = np.array([[[1.0, 0.0, 0.0], [2.5, 0.0, 0.0]]])
        >>> evaluation_points_for_queries(q, 4, 'first').astype(int)
        array([[[0, 0, 1, 1],
                [0, 0, 0, 1]]])
        >>> evaluation_points_for_queries(q, 4, 'strided').astype(int)
        array([[[1, 0, 1, 1],
                [1, 1, 0, 1]]])
    """
    if query_mode == "first":
        # Row q is True exactly for the frames after q.
        scored_given_query = np.triu(np.ones((num_frames, num_frames), dtype=bool), k=1)
    elif query_mode == "strided":
        scored_given_query = ~np.eye(num_frames, dtype=bool)
    else:
        raise ValueError("Unknown query mode " + str(query_mode))
    # np.round rounds half to even (2.5 -> 2); the official code relies on it too.
    query_frame = np.round(query_points[..., 0]).astype(np.int32)
    return scored_given_query[query_frame]


def compute_tapvid_metrics_masked(
    gt_occluded: np.ndarray,
    gt_tracks: np.ndarray,
    pred_occluded: np.ndarray,
    pred_tracks: np.ndarray,
    evaluation_points: np.ndarray,
    get_trackwise_metrics: bool = False,
) -> dict[str, np.ndarray]:
    """TAP-Vid metrics over an explicit set of evaluated entries (the shared counting core).

    Every count the official metric makes is restricted to ``evaluation_points``; entries outside
    it contribute nothing at all, whatever their values (NaN positions included).

    Args:
        gt_occluded: ``[B, N, T]`` bool, True where the ground truth is occluded.
        gt_tracks: ``[B, N, T, 2]`` ground-truth ``(x, y)``, in 256x256-frame pixels for the
            paper's thresholds.
        pred_occluded: ``[B, N, T]`` bool predicted occlusion.
        pred_tracks: ``[B, N, T, 2]`` predicted ``(x, y)``.
        evaluation_points: ``[B, N, T]`` bool, True where an entry is scored.
        get_trackwise_metrics: if True, one value per track (``[B, N]``) instead of per video.

    Returns:
        Dict with the keys of :data:`METRIC_NAMES` (in that order), each float64 ``[B]`` (or
        ``[B, N]``). ``nan`` where a denominator is zero.
    """
    axis = (2,) if get_trackwise_metrics else (1, 2)
    evaluated = np.asarray(evaluation_points, dtype=bool)

    gt_visible = np.logical_not(gt_occluded)
    pred_visible = np.logical_not(pred_occluded)
    gt_visible_evaluated = gt_visible & evaluated
    pred_visible_evaluated = pred_visible & evaluated
    num_gt_visible = np.sum(gt_visible_evaluated, axis=axis)

    metrics: dict[str, np.ndarray] = {}
    occlusion_agrees = np.equal(pred_occluded, gt_occluded) & evaluated
    metrics["occlusion_accuracy"] = np.sum(occlusion_agrees, axis=axis) / np.sum(
        evaluated, axis=axis
    )

    # Same arithmetic (and so the same dtype and rounding) as the official expression.
    squared_distance = np.sum(np.square(pred_tracks - gt_tracks), axis=-1)
    fractions_within = []
    jaccards = []
    for thresh in THRESHOLDS:
        within = squared_distance < np.square(thresh)
        correct = within & gt_visible  # close enough, and there is something to be close to
        num_correct = np.sum(correct & evaluated, axis=axis)
        fraction_within = num_correct / num_gt_visible
        # A predicted-visible entry is a true positive if correct, else a false positive (ground
        # truth occluded, or too far). TP + FN is simply the number of visible ground truths.
        true_positives = np.sum(correct & pred_visible_evaluated, axis=axis)
        false_positives = np.sum(~correct & pred_visible_evaluated, axis=axis)
        jaccard = true_positives / (num_gt_visible + false_positives)
        metrics[f"pts_within_{thresh}"] = fraction_within
        metrics[f"jaccard_{thresh}"] = jaccard
        fractions_within.append(fraction_within)
        jaccards.append(jaccard)

    metrics["average_jaccard"] = np.mean(np.stack(jaccards, axis=1), axis=1)
    metrics["average_pts_within_thresh"] = np.mean(np.stack(fractions_within, axis=1), axis=1)
    return metrics


def compute_tapvid_metrics(
    query_points: np.ndarray,
    gt_occluded: np.ndarray,
    gt_tracks: np.ndarray,
    pred_occluded: np.ndarray,
    pred_tracks: np.ndarray,
    query_mode: str,
    get_trackwise_metrics: bool = False,
) -> Mapping[str, np.ndarray]:
    """TAP-Vid metrics (Jaccard, points within threshold, occlusion accuracy), per video.

    Same signature and outputs as tapnet's ``compute_tapvid_metrics``. Coordinates are raster
    pixels; the published numbers assume a 256x256 frame. The benchmark number is the plain mean
    of the per-video values.

    Args:
        query_points: ``[B, N, 3]`` queries ``(t, y, x)``; only ``t`` is used.
        gt_occluded: ``[B, N, T]`` bool, True where the ground truth is occluded.
        gt_tracks: ``[B, N, T, 2]`` ground-truth ``(x, y)``.
        pred_occluded: ``[B, N, T]`` bool predicted occlusion.
        pred_tracks: ``[B, N, T, 2]`` predicted ``(x, y)``.
        query_mode: ``'first'``: only frames after the query frame are scored (the prior that a
            point is occluded before its first visible frame); ``'strided'``: every frame but the
            query frame.
        get_trackwise_metrics: if True, every output is ``[B, N]`` (one value per track).

    Returns:
        Dict: ``occlusion_accuracy``, then ``pts_within_{x}`` and ``jaccard_{x}`` for x in
        1, 2, 4, 8, 16, then ``average_jaccard`` and ``average_pts_within_thresh``; each float64
        ``[B]`` (or ``[B, N]``), ``nan`` (with a numpy ``RuntimeWarning``) where nothing counts.

    Raises:
        ValueError: for an unknown ``query_mode``.

    Example:
        One point queried at frame 0, predicted exactly except at frame 2, where it is 1 px off:
        exactly 1 px is *not* within 1 px, and frame 0 (the query) is not scored.

        >>> q = np.array([[[0.0, 5.0, 5.0]]])
        >>> gt = np.full((1, 1, 3, 2), 5.0)
        >>> pred = gt.copy(); pred[0, 0, 2, 0] += 1.0
        >>> occ = np.zeros((1, 1, 3), dtype=bool)
        >>> m = compute_tapvid_metrics(q, occ, gt, occ, pred, 'first')
        >>> float(m['pts_within_1'][0]), float(m['pts_within_2'][0])
        (0.5, 1.0)
        >>> round(float(m['average_jaccard'][0]), 3)
        0.867
    """
    mask = evaluation_points_for_queries(query_points, gt_tracks.shape[2], query_mode)
    return compute_tapvid_metrics_masked(
        gt_occluded, gt_tracks, pred_occluded, pred_tracks, mask, get_trackwise_metrics
    )


def _query_rows(
    target_points: np.ndarray, track: np.ndarray, frame: np.ndarray, dtype: np.dtype
) -> np.ndarray:
    """``(t, y, x)`` query rows [M, 3] in ``dtype``: track ``track[m]`` at frame ``frame[m]``
    of ``target_points`` [N, T, 2] (x, y)."""
    return np.stack(
        [
            frame.astype(dtype),
            target_points[track, frame, 1].astype(dtype),
            target_points[track, frame, 0].astype(dtype),
        ],
        axis=-1,
    )


def sample_queries_strided(
    target_occluded: np.ndarray,
    target_points: np.ndarray,
    frames: np.ndarray,
    query_stride: int = 5,
) -> Mapping[str, np.ndarray]:
    """Queries on every ``query_stride``-th frame, one per track visible there.

    As tapnet's ``sample_queries_strided``: at frames 0, stride, 2*stride, ... every track whose
    ``target_occluded`` is 0 there becomes a query; a track visible at several of those frames
    is repeated, once per frame. Queries are ordered by query frame, then by track index.
    Coordinates are copied as given, not rescaled: the official DAVIS/Kinetics readers multiply
    the normalised points by ``(width, height)`` *before* calling it (its docstring's "[-1, 1]"
    is not what the code does).

    Args:
        target_occluded: ``[N, T]`` bool, True where occluded.
        target_points: ``[N, T, 2]`` ``(x, y)``.
        frames: ``[T, H, W, 3]`` video (any dtype; only given a batch axis).
        query_stride: spacing of the query frames.

    Returns:
        Dict with ``video`` ``[1, T, H, W, 3]``; ``query_points`` ``[1, Q, 3]`` ``(t, y, x)``
        (float64 for float32 or float64 points); ``target_points`` ``[1, Q, T, 2]``;
        ``occluded`` ``[1, Q, T]``; ``trackgroup`` ``[1, Q]`` (index of the source track).

    Example:
        >>> occ = np.array([[False, True, False], [True, False, False]])
        >>> pts = np.arange(12, dtype=np.float32).reshape(2, 3, 2)
        >>> s = sample_queries_strided(occ, pts, np.zeros((3, 1, 1, 3)), query_stride=2)
        >>> s['query_points'][0].tolist()
        [[0.0, 1.0, 0.0], [2.0, 5.0, 4.0], [2.0, 11.0, 10.0]]
        >>> s['trackgroup'].tolist()
        [[0, 0, 1]]
    """
    query_frames = np.arange(0, target_occluded.shape[1], query_stride)
    if query_frames.size == 0:
        raise ValueError("need at least one frame to sample strided queries from")
    # nonzero on [frames, tracks] yields frame-major, track-ascending order.
    frame_slot, track = np.nonzero(target_occluded[:, query_frames].T == 0)
    frame = query_frames[frame_slot]
    query_dtype = np.result_type(np.float64, target_points.dtype)
    query_points = _query_rows(target_points, track, frame, query_dtype)
    return {
        "video": frames[np.newaxis, ...],
        "query_points": query_points[np.newaxis, ...],
        "target_points": target_points[track][np.newaxis, ...],
        "occluded": target_occluded[track][np.newaxis, ...],
        "trackgroup": np.arange(target_occluded.shape[0])[track][np.newaxis, ...],
    }


def sample_queries_first(
    target_occluded: np.ndarray,
    target_points: np.ndarray,
    frames: np.ndarray,
) -> Mapping[str, np.ndarray]:
    """One query per track, at its first visible frame.

    As tapnet's ``sample_queries_first``: tracks that are never visible (``~target_occluded``
    sums to 0) are dropped; every other track is queried at the first frame where
    ``target_occluded`` is 0, at the position it has there. Coordinates are copied as given, not
    rescaled (see :func:`sample_queries_strided`).

    Args:
        target_occluded: ``[N, T]`` bool, True where occluded.
        target_points: ``[N, T, 2]`` ``(x, y)``.
        frames: ``[T, H, W, 3]`` video.

    Returns:
        Dict with ``video`` ``[1, T, H, W, 3]``; ``query_points`` ``[1, M, 3]`` ``(t, y, x)``
        (float64 for float32 or float64 points); ``target_points`` ``[1, M, T, 2]``;
        ``occluded`` ``[1, M, T]``, where M is the number of tracks visible at least once.

    Raises:
        ValueError: if no track is ever visible (the official code fails there too, in
            ``np.stack``).

    Example:
        >>> occ = np.array([[True, False, False], [True, True, True], [False, True, False]])
        >>> pts = np.arange(18, dtype=np.float32).reshape(3, 3, 2)
        >>> s = sample_queries_first(occ, pts, np.zeros((3, 1, 1, 3)))
        >>> s['query_points'][0].tolist()
        [[1.0, 3.0, 2.0], [0.0, 13.0, 12.0]]
        >>> s['occluded'].shape
        (1, 2, 3)
    """
    ever_visible = np.sum(~target_occluded, axis=1) > 0
    target_points = target_points[ever_visible, :]
    target_occluded = target_occluded[ever_visible, :]
    if target_points.shape[0] == 0:
        raise ValueError("no track is visible in any frame: nothing to query")
    # argmax returns the first True: the first frame marked visible.
    first_visible = np.argmax(target_occluded == 0, axis=1)
    rows = np.arange(target_points.shape[0])
    query_dtype = np.result_type(np.intp, target_points.dtype)
    query_points = _query_rows(target_points, rows, first_visible, query_dtype)
    return {
        "video": frames[np.newaxis, ...],
        "query_points": query_points[np.newaxis, ...],
        "target_points": target_points[np.newaxis, ...],
        "occluded": target_occluded[np.newaxis, ...],
    }
