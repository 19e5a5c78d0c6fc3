"""Evaluation: the official TAP-Vid metrics and the scoring protocols tapkit runs use.

:mod:`tapkit.eval.tapvid` re-implements tapnet's ``compute_tapvid_metrics`` and query samplers
with their exact semantics; :mod:`tapkit.eval.protocol` scores a run's tracks (256x256 rescale,
tools / tissue / all, sparse labels) under a named :class:`ScoreProtocol`
(:mod:`tapkit.eval.rules`), counting the entries :mod:`tapkit.eval.entries` builds. numpy only.
"""

from tapkit.eval.protocol import (
    SCORED_FRAME_SIZE,
    OutOfBoundsRule,
    ScoreProtocol,
    protocol_for_query_mode,
    query_frame_index,
    score_tracks,
    temporal_coherence,
)
from tapkit.eval.tapvid import (
    METRIC_NAMES,
    THRESHOLDS,
    compute_tapvid_metrics,
    compute_tapvid_metrics_masked,
    sample_queries_first,
    sample_queries_strided,
)

__all__ = [
    "METRIC_NAMES",
    "SCORED_FRAME_SIZE",
    "THRESHOLDS",
    "OutOfBoundsRule",
    "ScoreProtocol",
    "compute_tapvid_metrics",
    "compute_tapvid_metrics_masked",
    "protocol_for_query_mode",
    "query_frame_index",
    "sample_queries_first",
    "sample_queries_strided",
    "score_tracks",
    "temporal_coherence",
]
