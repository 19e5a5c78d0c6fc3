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
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence

import numpy as np

from tapkit.eval.tapvid import (
    METRIC_NAMES,
    THRESHOLDS,
    compute_tapvid_metrics_masked,
    evaluation_points_for_queries,
)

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

SCORED_FRAME_SIZE = 256
"""Side of the square frame all coordinates are rescaled to before scoring."""

GROUP_LABELS: dict[str, int] = {"tools": 1, "tissue": 0}
"""Value of ``group`` for each named subset; ``all`` takes every point (unknown ones, -1, too)."""


class ScoreProtocol(str, enum.Enum):
    """Which entries count and how occlusion is read; the value is written to metrics.json."""

    TAPVID_FIRST = "tapvid_first"
    """Official TAP-Vid 'first': frames after the query; out-of-view ground truth is occluded."""

    TAPVID_STRIDED = "tapvid_strided"
    """Official TAP-Vid 'strided': all frames but the query; out-of-view ground truth occluded."""

    SURGMOTION_PAPER = "surgmotion_paper"
    """SurgMotion's script: all frames but the query; drops (-,-) GT; ORs an OOB test."""


#: The official rule each TAP-Vid protocol applies (the ``query_mode`` of the official metric).
_TAPVID_QUERY_MODES = {
    ScoreProtocol.TAPVID_FIRST: "first",
    ScoreProtocol.TAPVID_STRIDED: "strided",
}


def protocol_for_query_mode(query_mode: str) -> ScoreProtocol:
    """The official TAP-Vid protocol that scores queries sampled with ``query_mode``.

    Example:
        >>> protocol_for_query_mode('strided').value
        'tapvid_strided'
    """
    for protocol, mode in _TAPVID_QUERY_MODES.items():
        if mode == query_mode:
            return protocol
    raise ValueError(f"unknown query_mode {query_mode!r}; expected 'first' or 'strided'")


class OutOfBoundsRule(str, enum.Enum):
    """How ``surgmotion_paper`` decides that a prediction has left the frame (then occluded)."""

    FIXED = "fixed"
    """Outside ``[0, 256)`` in the 256x256 frame: the intended test (tapkit's default)."""

    REFERENCE = "reference"
    """The reference's comparison of 256-space predictions with the *input* ``W - 1``/``H - 1``:
    for frames larger than 256, exits through the right or bottom edge go unflagged."""


_DESCRIPTIONS = {
    ScoreProtocol.TAPVID_FIRST: (
        "TAP-Vid 'first': frames after the query frame; ground truth out of view counts as "
        "occluded; coordinates rescaled to 256x256"
    ),
    ScoreProtocol.TAPVID_STRIDED: (
        "TAP-Vid 'strided': every frame except the query frame; ground truth out of view counts "
        "as occluded; coordinates rescaled to 256x256"
    ),
    ScoreProtocol.SURGMOTION_PAPER: (
        "SurgMotion evaluation.py: every frame except the query frame; ground truth with x<0 and "
        "y<0 removed; predicted occlusion ORed with an out-of-bounds test; coordinates rescaled "
        "to 256x256"
    ),
}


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


def query_frame_index(query_points: np.ndarray, protocol: str | ScoreProtocol) -> np.ndarray:
    """The frame a tracker should be queried at, as each protocol's reference does.

    Scoring always uses ``np.round(t)`` (both the official metric and SurgMotion's script do);
    SurgMotion's script queries its model at ``t.astype(int)`` (truncation), so with a
    non-integer ``t`` the frame it queries at may be scored and the one it skips not queried.

    Args:
        query_points: ``[..., 3]`` ``(t, y, x)``.
        protocol: a :class:`ScoreProtocol` or its value.

    Returns:
        ``[...]`` int array.

    Example:
        >>> q = np.array([[2.6, 0.0, 0.0]])
        >>> query_frame_index(q, 'tapvid_first').tolist()
        [3]
        >>> query_frame_index(q, 'surgmotion_paper').tolist()
        [2]
    """
    t = np.asarray(query_points)[..., 0]
    if _parse_protocol(protocol) is ScoreProtocol.SURGMOTION_PAPER:
        return t.astype(int)
    return np.round(t).astype(int)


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
    protocol = _parse_protocol(protocol)
    pred_xy = np.asarray(pred_xy)
    gt_xy = np.asarray(gt_xy)
    query_points = np.asarray(query_points)
    if gt_xy.ndim != 3 or gt_xy.shape[-1] != 2:
        raise ValueError(f"gt_xy must be [N, T, 2], got shape {gt_xy.shape}")
    num_points, num_frames = gt_xy.shape[:2]
    _check_shape("pred_xy", pred_xy, (num_points, num_frames, 2))
    pred_occluded = _as_bool("pred_occluded", pred_occluded, (num_points, num_frames))
    gt_occluded = _as_bool("gt_occluded", gt_occluded, (num_points, num_frames))
    _check_shape("query_points", query_points, (num_points, 3))
    scored_query_frame = np.round(query_points[:, 0])
    if not np.all((scored_query_frame >= 0) & (scored_query_frame < num_frames)):
        # The official metric would wrap negative frames around; here it is a caller's bug.
        raise ValueError(f"query frames must round to 0..{num_frames - 1}")
    width, height = _parse_frame_size(frame_size)
    labelled_entries = _parse_labelled(labelled, num_points, num_frames)

    pred_scored = scale_to_scored_frame(pred_xy, (width, height))
    gt_scored = scale_to_scored_frame(gt_xy, (width, height))

    if protocol in _TAPVID_QUERY_MODES:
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
            query_points, num_frames, _TAPVID_QUERY_MODES[protocol]
        )
    else:
        rule = _parse_oob_rule(oob_rule)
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
    protocol = _parse_protocol(protocol)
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
    result["protocol"] = _describe(protocol, entries, frame_size, labelled, oob_rule)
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


def _describe(
    protocol: ScoreProtocol,
    entries: ScoringEntries,
    frame_size: Sequence[float],
    labelled: np.ndarray | None,
    oob_rule: str | OutOfBoundsRule | None,
) -> dict:
    width, height = _parse_frame_size(frame_size)
    paper = protocol is ScoreProtocol.SURGMOTION_PAPER
    return {
        "name": protocol.value,
        "description": _DESCRIPTIONS[protocol],
        "query_mode": "strided" if paper else _TAPVID_QUERY_MODES[protocol],
        "query_frame": "round(t)",
        "scored_frame_size": [SCORED_FRAME_SIZE, SCORED_FRAME_SIZE],
        "input_frame_size": [width, height],
        "thresholds_px": list(THRESHOLDS),
        "gt_out_of_view": "dropped where x<0 and y<0" if paper else "occluded",
        "pred_out_of_bounds": _parse_oob_rule(oob_rule).value if paper else None,
        "sparse_labels": labelled is not None,
    }


def _parse_protocol(protocol: str | ScoreProtocol) -> ScoreProtocol:
    try:
        return ScoreProtocol(protocol)
    except ValueError:
        valid = ", ".join(repr(p.value) for p in ScoreProtocol)
        raise ValueError(
            f"unknown scoring protocol {protocol!r}; expected one of {valid}"
        ) from None


def _parse_oob_rule(rule: str | OutOfBoundsRule | None) -> OutOfBoundsRule:
    if rule is None:
        return OutOfBoundsRule.FIXED
    try:
        return OutOfBoundsRule(rule)
    except ValueError:
        valid = ", ".join(repr(r.value) for r in OutOfBoundsRule)
        raise ValueError(f"unknown oob_rule {rule!r}; expected one of {valid}") from None


def _parse_frame_size(frame_size: Sequence[float]) -> tuple[float, float]:
    if len(frame_size) != 2:
        raise ValueError(f"frame_size must be (W, H), got {frame_size!r}")
    width, height = (float(v) for v in frame_size)
    if not (width > 0 and height > 0):
        raise ValueError(f"frame_size must be positive (W, H), got {frame_size!r}")
    # Integers stay integers in metrics.json.
    return (
        int(width) if width.is_integer() else width,
        int(height) if height.is_integer() else height,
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


def _parse_group(group: np.ndarray | None, num_points: int) -> np.ndarray:
    if group is None:
        return np.full(num_points, -1)
    group = np.asarray(group)
    _check_shape("group", group, (num_points,))
    if not np.isin(group, (-1, 0, 1)).all():
        raise ValueError(f"group values must be -1, 0 or 1, got {np.unique(group).tolist()}")
    return group


def _check_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")


def _as_bool(name: str, array: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(array)
    _check_shape(name, array, shape)
    return array.astype(bool, copy=False)
