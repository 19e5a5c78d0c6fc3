"""Scoring protocols for tapkit runs, built on the official TAP-Vid counting core.

A run hands :func:`score_tracks` one video's predictions and ground truth in pixels of the input
frames; it rescales both to a 256x256 frame, decides which (point, frame) entries count under the
chosen protocol, and scores tools, tissue and all points separately.

Protocols (:class:`ScoreProtocol`; the value is what metrics.json records):

``tapvid_first`` (default)
    The official TAP-Vid "first" rule: only frames after the query frame (``np.round(t)``) are
    scored. Ground truth out of view -- (-1, -1), any position outside ``[0, W) x [0, H)``, or NaN
    -- counts as occluded. Predictions are taken as they are.

``tapvid_strided``
    The official TAP-Vid "strided" rule, for queries sampled with
    :func:`~tapkit.eval.tapvid.sample_queries_strided`: every frame except the query frame is
    scored, frames before the query included. Ground truth and predictions as in
    ``tapvid_first``. A run whose clip was sampled strided (``data.query_mode=strided``) is
    scored with it.

``surgmotion_paper``
    What SurgMotion's ``evaluation.py`` does: every frame except the query frame is scored (the
    "strided" rule, with ``np.round(t)``, whatever the query sampling was); ground-truth entries
    with x < 0 and y < 0 are removed from the evaluation; predicted occlusion is ORed with an
    out-of-bounds test on the 256-space prediction (:class:`OutOfBoundsRule`). Ground truth
    occlusion is used as given. The reference *queries* the model at ``int(t)`` (truncation)
    while it scores with ``round(t)``; :func:`query_frame_index` gives the frame to query at.

Excluded entries (the protocol's removals, and frames ``labelled`` marks unlabelled) are removed
from every count through an explicit evaluation mask, passed to
:func:`tapkit.eval.tapvid.compute_tapvid_metrics_masked`, the same core the official function uses.

The protocols and rules are named in :mod:`tapkit.eval.rules`; the entries that count are built
in :mod:`tapkit.eval.entries`; this module counts them per group.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tapkit.eval.entries import ScoringEntries, check_shape, scale_to_scored_frame, scoring_entries
from tapkit.eval.rules import (
    SCORED_FRAME_SIZE,
    OutOfBoundsRule,
    ScoreProtocol,
    describe_protocol,
    parse_protocol,
    protocol_for_query_mode,
    query_frame_index,
)
from tapkit.eval.tapvid import METRIC_NAMES, compute_tapvid_metrics_masked

__all__ = [
    "GROUP_LABELS",
    "SCORED_FRAME_SIZE",
    "OutOfBoundsRule",
    "ScoreProtocol",
    "ScoringEntries",
    "protocol_for_query_mode",
    "query_frame_index",
    "scale_to_scored_frame",
    "score_tracks",
    "scoring_entries",
    "temporal_coherence",
]

GROUP_LABELS: dict[str, int] = {"tools": 1, "tissue": 0}
"""Value of ``group`` for each named subset; ``all`` takes every point (unknown ones, -1, too)."""


def temporal_coherence(pred_xy: np.ndarray, gt_xy: np.ndarray, gt_occluded: np.ndarray) -> float:
    """OmniMotion's temporal coherence: mean acceleration error over visible frame triplets.

    For every track and every triplet (t-1, t, t+1) visible in the ground truth in all three
    frames, the L2 norm of ``(p[t+1] - 2 p[t] + p[t-1])`` predicted minus the same for the ground
    truth; the mean over all such triplets of all tracks (lower is better). Every frame counts,
    the query frame included. Give coordinates in the scoring frame (256x256) to compare with
    published numbers.

    Args:
        pred_xy: ``[..., N, T, 2]`` predictions.
        gt_xy: ``[..., N, T, 2]`` ground truth.
        gt_occluded: ``[..., N, T]`` bool; True entries break every triplet they are in.

    Returns:
        The mean error, ``nan`` if there is no fully visible triplet.

    Example:
        >>> gt = np.stack([np.arange(4.0), np.zeros(4)], axis=-1)[None]  # [1, 4, 2]
        >>> pred = gt.copy(); pred[0, 2, 0] += 1.0
        >>> temporal_coherence(pred, gt, np.zeros((1, 4), dtype=bool))
        1.5
    """
    pred_xy = np.asarray(pred_xy)
    gt_xy = np.asarray(gt_xy)
    occluded = np.asarray(gt_occluded, dtype=bool)
    triplet_visible = ~(occluded[..., :-2] | occluded[..., 1:-1] | occluded[..., 2:])
    count = int(np.sum(triplet_visible))
    if count == 0:
        return float("nan")

    def acceleration(xy: np.ndarray) -> np.ndarray:
        # (x[t+1] - x[t]) - (x[t] - x[t-1]), in the order the reference subtracts.
        return (xy[..., 2:, :] - xy[..., 1:-1, :]) - (xy[..., 1:-1, :] - xy[..., :-2, :])

    error = np.linalg.norm(acceleration(pred_xy) - acceleration(gt_xy), axis=-1)
    return float(np.sum(error[triplet_visible]) / count)


def score_tracks(
    pred_xy: np.ndarray,
    pred_occluded: np.ndarray,
    gt_xy: np.ndarray,
    gt_occluded: np.ndarray,
    query_points: np.ndarray,
    frame_size: Sequence[float],
    group: np.ndarray | None = None,
    protocol: str | ScoreProtocol = ScoreProtocol.TAPVID_FIRST,
    labelled: np.ndarray | None = None,
    oob_rule: str | OutOfBoundsRule | None = None,
    include_temporal_coherence: bool = False,
) -> dict:
    """Score one video's tracks under a protocol, for tools, tissue and all points.

    Counts are pooled over the points of a group (TAP-Vid's per-video pooling, with the group
    as the video); ``all`` pools every point, so it is not the mean of ``tools`` and ``tissue``.

    Args:
        pred_xy: ``[N, T, 2]`` predicted ``(x, y)``, pixels of the input frames.
        pred_occluded: ``[N, T]`` bool predicted occlusion.
        gt_xy: ``[N, T, 2]`` ground-truth ``(x, y)``, same pixels; (-1, -1) or NaN where missing.
        gt_occluded: ``[N, T]`` bool ground-truth occlusion.
        query_points: ``[N, 3]`` ``(t, y, x)``; only ``t`` is used.
        frame_size: ``(W, H)`` of the input frames.
        group: ``[N]`` ints, 1 tool, 0 tissue, -1 unknown; None: all unknown.
        protocol: a :class:`ScoreProtocol` or its value.
        labelled: ``[T]`` or ``[N, T]`` bool, the entries that carry labels (sparse annotation);
            the others are excluded from every count. None: all labelled.
        oob_rule: ``surgmotion_paper`` only: an :class:`OutOfBoundsRule` or its value
            (default ``'fixed'``).
        include_temporal_coherence: also report :func:`temporal_coherence` (256-space pixels;
            ground truth that is occluded under the protocol, or unlabelled, breaks triplets).

    Returns:
        ``{'tools': ..., 'tissue': ..., 'all': ..., 'counts': ..., 'protocol': ...}``. Each
        group is a dict of the 13 :data:`~tapkit.eval.tapvid.METRIC_NAMES` as Python floats in
        [0, 1] (``nan`` where a denominator is zero, e.g. no visible ground truth), or ``None``
        when the group has no point. ``counts[group]`` has ``points``, ``evaluated`` and
        ``gt_visible`` (entries). ``protocol`` is a JSON-ready description of the rules used.
        With ``include_temporal_coherence``, also ``'temporal_coherence'``: group -> the error
        in pixels of the 256x256 frame (not a fraction, so not among a group's metrics;
        ``nan`` without a visible triplet, ``None`` for a group without points).

    Raises:
        ValueError: on shapes that do not match, a query frame outside the video, a
            non-positive frame size, an unknown protocol or out-of-bounds rule, a group value other than -1, 0 and 1, or an ``oob_rule``
            given with a TAP-Vid protocol.

    Example:
        A tool point tracked perfectly, queried at frame 0 of 3:

        >>> gt = np.array([[[10.0, 20.0], [11.0, 20.0], [12.0, 20.0]]])
        >>> occ = np.zeros((1, 3), dtype=bool)
        >>> s = score_tracks(gt, occ, gt, occ, np.array([[0.0, 20.0, 10.0]]), (64, 64),
        ...                  group=np.array([1]))
        >>> s['tools']['average_jaccard'], s['tissue'], s['counts']['all']
        (1.0, None, {'points': 1, 'evaluated': 2, 'gt_visible': 2})
        >>> s['protocol']['name'], s['protocol']['query_mode']
        ('tapvid_first', 'first')
    """
    protocol = parse_protocol(protocol)
    entries = scoring_entries(
        pred_xy,
        pred_occluded,
        gt_xy,
        gt_occluded,
        query_points,
        frame_size,
        protocol=protocol,
        labelled=labelled,
        oob_rule=oob_rule,
    )
    num_points = entries.gt_xy.shape[0]
    group = _parse_group(group, num_points)

    selections = {name: group == label for name, label in GROUP_LABELS.items()}
    selections["all"] = np.ones(num_points, dtype=bool)

    result: dict = {}
    counts: dict = {}
    for name, rows in selections.items():
        counts[name] = {
            "points": int(rows.sum()),
            "evaluated": int(entries.evaluated[rows].sum()),
            "gt_visible": int((entries.evaluated & ~entries.gt_occluded)[rows].sum()),
        }
        result[name] = _score_rows(entries, rows)
    result["counts"] = counts
    if include_temporal_coherence:
        # Every labelled frame counts, the query frame included.
        unusable = entries.gt_occluded | ~entries.labelled
        result["temporal_coherence"] = {
            name: temporal_coherence(entries.pred_xy[rows], entries.gt_xy[rows], unusable[rows])
            if rows.any()
            else None
            for name, rows in selections.items()
        }
    result["protocol"] = describe_protocol(protocol, frame_size, labelled, oob_rule)
    return result


def _score_rows(entries: ScoringEntries, rows: np.ndarray) -> dict | None:
    if not rows.any():
        return None
    with np.errstate(invalid="ignore", divide="ignore"):  # documented nan for empty counts
        metrics = compute_tapvid_metrics_masked(
            entries.gt_occluded[rows][None],
            entries.gt_xy[rows][None],
            entries.pred_occluded[rows][None],
            entries.pred_xy[rows][None],
            entries.evaluated[rows][None],
        )
    return {name: float(metrics[name][0]) for name in METRIC_NAMES}


def _parse_group(group: np.ndarray | None, num_points: int) -> np.ndarray:
    if group is None:
        return np.full(num_points, -1)
    group = np.asarray(group)
    check_shape("group", group, (num_points,))
    if not np.isin(group, (-1, 0, 1)).all():
        raise ValueError(f"group values must be -1, 0 or 1, got {np.unique(group).tolist()}")
    return group
