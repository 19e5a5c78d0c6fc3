"""The named scoring protocols and out-of-bounds rules, and what each one means.

:class:`ScoreProtocol` names which (point, frame) entries count and how occlusion is read
(:mod:`tapkit.eval.protocol` explains each); :class:`OutOfBoundsRule` names how
``surgmotion_paper`` decides that a prediction left the frame. :func:`describe_protocol` is the
record of the rules a run wrote to ``metrics.json``.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence

import numpy as np

from tapkit.eval.tapvid import THRESHOLDS

__all__ = [
    "SCORED_FRAME_SIZE",
    "TAPVID_QUERY_MODES",
    "OutOfBoundsRule",
    "ScoreProtocol",
    "describe_protocol",
    "parse_frame_size",
    "parse_oob_rule",
    "parse_protocol",
    "protocol_for_query_mode",
    "query_frame_index",
]


SCORED_FRAME_SIZE = 256
"""Side of the square frame all coordinates are rescaled to before scoring."""


class ScoreProtocol(str, enum.Enum):
    """Which entries count and how occlusion is read; the value is written to metrics.json."""

    TAPVID_FIRST = "tapvid_first"
    """Official TAP-Vid 'first': frames after the query; out-of-view ground truth is occluded."""

    TAPVID_STRIDED = "tapvid_strided"
    """Official TAP-Vid 'strided': all frames but the query; out-of-view ground truth occluded."""

    SURGMOTION_PAPER = "surgmotion_paper"
    """SurgMotion's script: all frames but the query; drops (-,-) GT; ORs an OOB test."""


#: The official rule each TAP-Vid protocol applies (the ``query_mode`` of the official metric).
TAPVID_QUERY_MODES = {
    ScoreProtocol.TAPVID_FIRST: "first",
    ScoreProtocol.TAPVID_STRIDED: "strided",
}


def protocol_for_query_mode(query_mode: str) -> ScoreProtocol:
    """The official TAP-Vid protocol that scores queries sampled with ``query_mode``.

    Example:
        >>> protocol_for_query_mode('strided').value
        'tapvid_strided'
    """
    for protocol, mode in TAPVID_QUERY_MODES.items():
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
    if parse_protocol(protocol) is ScoreProtocol.SURGMOTION_PAPER:
        return t.astype(int)
    return np.round(t).astype(int)


def describe_protocol(
    protocol: ScoreProtocol,
    frame_size: Sequence[float],
    labelled: np.ndarray | None,
    oob_rule: str | OutOfBoundsRule | None,
) -> dict:
    """The JSON-ready description of the rules a video was scored with (``metrics.json``)."""
    width, height = parse_frame_size(frame_size)
    paper = protocol is ScoreProtocol.SURGMOTION_PAPER
    return {
        "name": protocol.value,
        "description": _DESCRIPTIONS[protocol],
        "query_mode": "strided" if paper else TAPVID_QUERY_MODES[protocol],
        "query_frame": "round(t)",
        "scored_frame_size": [SCORED_FRAME_SIZE, SCORED_FRAME_SIZE],
        "input_frame_size": [width, height],
        "thresholds_px": list(THRESHOLDS),
        "gt_out_of_view": "dropped where x<0 and y<0" if paper else "occluded",
        "pred_out_of_bounds": parse_oob_rule(oob_rule).value if paper else None,
        "sparse_labels": labelled is not None,
    }


def parse_protocol(protocol: str | ScoreProtocol) -> ScoreProtocol:
    try:
        return ScoreProtocol(protocol)
    except ValueError:
        valid = ", ".join(repr(p.value) for p in ScoreProtocol)
        raise ValueError(
            f"unknown scoring protocol {protocol!r}; expected one of {valid}"
        ) from None


def parse_oob_rule(rule: str | OutOfBoundsRule | None) -> OutOfBoundsRule:
    if rule is None:
        return OutOfBoundsRule.FIXED
    try:
        return OutOfBoundsRule(rule)
    except ValueError:
        valid = ", ".join(repr(r.value) for r in OutOfBoundsRule)
        raise ValueError(f"unknown oob_rule {rule!r}; expected one of {valid}") from None


def parse_frame_size(frame_size: Sequence[float]) -> tuple[float, float]:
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
