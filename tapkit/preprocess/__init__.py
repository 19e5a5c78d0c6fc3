"""The cached preprocessing stage: pairwise flow, cycle filtering, chaining, counts, matches
and masks, computed once per clip and kept on disk (docs/preprocessing.md).

Example::

    from tapkit.preprocess import PreprocessConfig, preprocess

    supervision = preprocess(clip, flow, matcher, masks, PreprocessConfig(), cache_root)
    pair = supervision.flow(0, 5)  # PairFlow: flow [H, W, 2], cycle_valid, occluded_reliable
"""

from tapkit.preprocess.config import PreprocessConfig
from tapkit.preprocess.stage import preprocess
from tapkit.preprocess.supervision import MissingPairError, PairFlow, Supervision

__all__ = ["MissingPairError", "PairFlow", "PreprocessConfig", "Supervision", "preprocess"]
