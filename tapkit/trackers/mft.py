"""MFT: long-term tracking by the best of several flow chains (Neoral et al., WACV 2024).

For every frame t and every query, MFT has one candidate position per reference frame
r = t - delta (delta in ``deltas``, 1, 2, 4, 8, ... by default, plus the query frame itself):
the track already chosen at r, moved by the flow r -> t. Each candidate carries the occlusion
and uncertainty accumulated along its chain; MFT keeps, per point, the candidate of lowest
uncertainty among those not occluded. A point hidden for a few frames is thus re-acquired when
it reappears, from a reference frame before the occlusion, where a plain chain of adjacent
flows (flow_chain) has drifted with the occluder.

The original learns occlusion and uncertainty heads on RAFT. tapkit has no such weights, so
both come from the flow itself, for any ``flow`` component:

- a step r -> t at point p, with f = f_rt(p) and b = f_tr(p + f), is **occluded** when
  ``|f + b| > occlusion_threshold + relative_threshold * (|f| + |b|)`` (flow_chain's test) or
  p + f leaves the frame; a chain is occluded when any of its steps is (the occlusion score, the
  ratio of error to allowance, accumulates as a maximum; above 1 is occluded);
- its **uncertainty** is a variance in px^2: ``|f + b|^2 + step_variance`` per step, summed
  along the chain, as MFT sums its predicted variances.

Three safeguards stand in for what the learned heads know and the cycle check cannot see,
flows that are wrong alike in both directions (a tool sliding along its shaft, matched to where
it was; a point that has left the view, matched to what is now there):

- **appearance** (``appearance_threshold``): a step is occluded where the zero-mean normalised
  cross-correlation of grey patches at its two ends is low (two flat patches pass: no evidence);
- **agreement** (``max_disagreement``): while the step from the previous frame is not
  occluded, a far candidate must land within this many px of it (an occluded step from the
  previous frame, the case MFT is for, lifts the rule, so re-acquisition still works);
- **out of view**: once the track has left the image, only the step from the previous frame
  continues it (a flow cannot point outside the image, so a far one could only be wrong).

Two options change what MFT does once every chain has passed through an occlusion (both off
by default, MFT's behaviour; docs/results.md measures them):

- ``recover_frames``: such a chain is reported visible again once its steps have been visible
  for that many frames (hysteresis: a chain riding an occluder passes its checks at once), and
  ranks after the clean candidates and before those occluded now; null keeps it occluded;
- ``fallback``: with no clean candidate, ``previous`` takes the chain from the previous frame
  (flow_chain's answer) instead of the least uncertain one (``variance``).

The tracker sweeps forwards from each query's frame to the end, then backwards to the start,
all queries at once. Flows come from the preprocessing cache: a ``window`` schedule with
``deltas`` as its intervals, no chaining (the 2 sum_d (T - d) pairs with d in ``deltas``, so
O(T x |deltas|)), plus the query-frame pairs (2 (T - 1) per distinct query frame) in the
``query/`` folder beside it. A rerun on the same clip and flow component computes nothing.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import cv2
import numpy as np

from tapkit.components.tracker import Tracker, TrackInputs
from tapkit.engine.occlusion import OUT_OF_FRAME_SCORE, outside_frame
from tapkit.errors import ConfigError
from tapkit.trackers.config import MFTConfig
from tapkit.trackers.flow_chain import sample_flow
from tapkit.types import Queries, Tracks

log = logging.getLogger(__name__)

#: ``pair_flow(i, j)`` -> float32 [H, W, 2], the (dx, dy) flow from frame i to frame j.
PairFlow = Callable[[int, int], np.ndarray]

#: Added to the uncertainty of occluded candidates: any visible candidate beats them.
_OCCLUDED_PENALTY = 1e12


def needed_pairs(query_frames: np.ndarray, num_frames: int, config: MFTConfig) -> set[tuple[int, int]]:
    """The ordered frame pairs the two sweeps read.

    Args:
        query_frames: int [N], each query's frame.
        num_frames: T.
        config: ``deltas`` and ``from_query``.

    Returns:
        (i, j) pairs: both directions of every |i - j| in ``deltas`` (below T), and, with
        ``from_query``, of every (query frame, t).
    """
    pairs = {
        (i, i + d) for d in config.deltas for i in range(num_frames - d)
    }
    if config.from_query:
        for q in np.unique(query_frames).tolist():
            pairs |= {(q, t) for t in range(num_frames) if t != q}
    return pairs | {(j, i) for i, j in pairs}


def patch_similarity(
    gray_a: np.ndarray, xy_a: np.ndarray, gray_b: np.ndarray, xy_b: np.ndarray,
    config: MFTConfig,
) -> np.ndarray:
    """Zero-mean normalised cross-correlation of square grey patches at matching points.

    Args:
        gray_a: float32 [H, W], grey levels in [0, 1].
        xy_a: float [K, 2] (x, y) patch centres in ``gray_a``.
        gray_b: float32 [H, W].
        xy_b: float [K, 2] in ``gray_b``.
        config: ``appearance_patch`` and ``appearance_flat_std``.

    Returns:
        float32 [K] in [-1, 1]; 1 where both patches are flat (no evidence either way).
    """
    half = config.appearance_patch // 2
    offsets = np.stack(np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1)), -1)
    offsets = offsets.reshape(-1, 2).astype(np.float32)  # [P, 2]

    def patches(gray: np.ndarray, xy: np.ndarray) -> np.ndarray:
        where = (xy[:, None, :] + offsets[None]).astype(np.float32)  # [K, P, 2]
        values = cv2.remap(gray, where[..., 0], where[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        return values - values.mean(axis=1, keepdims=True)

    a, b = patches(gray_a, xy_a), patches(gray_b, xy_b)
    var_a, var_b = (a * a).mean(axis=1), (b * b).mean(axis=1)
    flat = float(config.appearance_flat_std) ** 2
    zncc = (a * b).mean(axis=1) / np.sqrt(np.maximum(var_a, flat) * np.maximum(var_b, flat))
    return np.where((var_a < flat) & (var_b < flat), 1.0, zncc).astype(np.float32)


def _step(
    xy: np.ndarray, flow_rt: np.ndarray, flow_tr: np.ndarray, size: tuple[int, int],
    config: MFTConfig, gray: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One flow step r -> t from positions ``xy`` [K, 2] (x, y) of frame r.

    ``gray``: frames r and t, float32 [H, W] in [0, 1], for the appearance check (None: off).

    Returns:
        positions [K, 2] in frame t, the step's variance [K] (px^2) and its occlusion score [K]
        (error over allowance; at least 2 where the point leaves the frame).
    """
    width, height = size
    f = sample_flow(flow_rt, xy)
    moved = xy + f
    b = sample_flow(flow_tr, moved)
    error = np.hypot(*(f + b).T)
    allowed = config.occlusion_threshold + config.relative_threshold * (
        np.hypot(*f.T) + np.hypot(*b.T)
    )
    score = error / allowed
    outside = outside_frame(moved, width, height)
    if gray is not None and config.appearance_threshold is not None:
        # Scored like the cycle check: 1 at the threshold, so above 1 is occluded.
        similarity = patch_similarity(gray[0], xy, gray[1], moved, config)
        score = np.maximum(score, (1.0 - similarity) / (1.0 - config.appearance_threshold))
    score = np.where(outside, np.maximum(score, OUT_OF_FRAME_SCORE), score)
    return moved, error**2 + config.step_variance, score


@dataclasses.dataclass
class SweepState:
    """What the sweeps read at reference frames and write at later ones, per point and frame.

    Attributes:
        xy: float32 [N, T, 2] (x, y) positions.
        variance: float32 [N, T], the chosen chain's accumulated variance (px^2).
        chain: float32 [N, T], the chosen chain's occlusion score accumulated as a maximum
            over its steps (MFT's): above 1, the chain has passed through an occlusion.
        score: float32 [N, T], the reported occlusion score (above 1 is occluded).
        reference: int64 [N, T], the reference frame each position came from (-1: query).
        run: int64 [N, T], frames since the chosen chain's last occluded step.
    """

    xy: np.ndarray
    variance: np.ndarray
    chain: np.ndarray
    score: np.ndarray
    reference: np.ndarray
    run: np.ndarray

    @classmethod
    def start(cls, queries: Queries, num_frames: int) -> SweepState:
        """The state before the sweeps: each query at its frame, clean, never occluded."""
        count = len(queries)
        xy = np.zeros((count, num_frames, 2), np.float32)
        xy[np.arange(count), np.asarray(queries.t, np.int64)] = queries.xy
        zeros = np.zeros((count, num_frames), np.float32)
        never = np.full((count, num_frames), num_frames, np.int64)  # the query: never occluded
        return cls(xy, zeros, zeros.copy(), zeros.copy(), np.full((count, num_frames), -1), never)


def sweep(
    query_t: np.ndarray,
    state: SweepState,
    pair_flow: PairFlow,
    size: tuple[int, int],
    config: MFTConfig,
    step: int,
    gray: np.ndarray | None = None,
) -> None:
    """Fill the frames after (``step=1``) or before (``step=-1``) each query's frame, in place.

    Args:
        query_t: int [N], the query frames.
        state: read at each query frame, written after it (in the sweep's order).
        pair_flow: the flows.
        size: (width, height).
        config: deltas, thresholds.
        step: the sweep direction.
        gray: float32 [T, H, W] grey frames in [0, 1] for the appearance check, or None.
    """
    num_frames = state.xy.shape[1]
    deltas = sorted({int(d) for d in config.deltas})
    frames = range(num_frames) if step > 0 else range(num_frames - 1, -1, -1)
    recover_after, fallback = config.recover_frames, config.fallback
    for t in frames:
        active = step * (t - query_t) > 0
        if not active.any():
            continue
        # References: t - step * delta, and each active query frame not already among them.
        references = [t - step * d for d in deltas if 0 <= t - step * d < num_frames]
        if config.from_query:
            references += sorted(set(query_t[active].tolist()) - set(references))
        best_key = np.full(len(query_t), np.inf)
        local_xy = np.zeros((len(query_t), 2), np.float32)
        local_visible = np.zeros(len(query_t), bool)
        # A flow cannot point out of the image, so once the track has left the view a far
        # reference would bring it back at a wrong place in view: only the chain from the
        # previous frame may (the flow sampled at the border carries it back in).
        previous = state.xy[:, t - step]
        gone = (previous[:, 0] < -0.5) | (previous[:, 0] > size[0] - 0.5)
        gone |= (previous[:, 1] < -0.5) | (previous[:, 1] > size[1] - 0.5)
        local_rows, local = np.zeros(0, np.int64), None
        for r in references:
            # A reference serves the points tracked there already: their query frame is r or
            # before it in the sweep's order.
            serves = active & (step * (r - query_t) >= 0)
            if r != t - step:
                serves &= ~gone
            rows = np.flatnonzero(serves)
            if len(rows) == 0:
                continue
            moved, step_var, step_score = _step(
                state.xy[rows, r], pair_flow(r, t), pair_flow(t, r), size, config,
                None if gray is None else (gray[r], gray[t]),
            )
            cand_var = state.variance[rows, r] + step_var
            cand_chain = np.maximum(state.chain[rows, r], step_score)
            # Frames since the chain's last occluded step: the hysteresis of the report.
            cand_run = np.where(step_score <= 1.0, state.run[rows, r] + abs(t - r), 0)
            if recover_after is None:
                # MFT: a chain that passed through an occlusion stays occluded.
                cand_score, tier = cand_chain, (cand_chain > 1.0).astype(np.float64)
            else:
                # A chain that passed through an occlusion ranks after the clean ones and before
                # those hidden now, and is reported visible once its steps have been visible for
                # recover_after frames (a chain riding an occluder passes its checks at once).
                recovering = (cand_chain > 1.0) & (cand_run < recover_after)
                cand_score = np.where(recovering, np.maximum(cand_chain, step_score), step_score)
                tier = (cand_chain > 1.0) + (step_score > 1.0).astype(np.float64)
            key = cand_var + tier * _OCCLUDED_PENALTY
            if r == t - step:
                local_xy[rows], local_visible[rows] = moved, cand_chain <= 1.0
            elif config.max_disagreement is not None:
                # A far flow that is wrong alike both ways (a tool sliding along its shaft,
                # matched to where it was) passes the cycle check; while the chain from the
                # previous frame sees the point, a far candidate must land near it.
                far = np.hypot(*(moved - local_xy[rows]).T) > config.max_disagreement
                key = np.where(local_visible[rows] & far, np.inf, key)
            better = key < best_key[rows]
            chosen = rows[better]
            best_key[chosen] = key[better]
            state.xy[chosen, t] = moved[better]
            state.variance[chosen, t] = cand_var[better]
            state.chain[chosen, t] = cand_chain[better]
            state.score[chosen, t] = cand_score[better]
            state.reference[chosen, t] = r
            state.run[chosen, t] = cand_run[better]
            if r == t - step:
                local_rows, local = rows, (moved, cand_var, cand_chain, cand_score, cand_run)
        if fallback == "previous" and len(local_rows):
            # No clean candidate: every chain has passed through an occlusion, so none is more
            # trustworthy than the flow chain's own continuation from the previous frame.
            dirty = state.chain[local_rows, t] > 1.0
            rows = local_rows[dirty]
            state.xy[rows, t] = local[0][dirty]
            state.variance[rows, t] = local[1][dirty]
            state.chain[rows, t] = local[2][dirty]
            state.score[rows, t] = local[3][dirty]
            state.run[rows, t] = local[4][dirty]
            state.reference[rows, t] = t - step


class MFTTracker(Tracker):
    """Tracker ``mft``: per frame, the least uncertain of the chains from t - 1, 2, 4, ...

    Args:
        config: :class:`~tapkit.trackers.config.MFTConfig`.

    Raises:
        ConfigError: ``deltas`` empty, not positive or without 1; a threshold not positive.
    """

    uses = ("flow",)

    def __init__(self, config: MFTConfig) -> None:
        super().__init__(config)
        deltas = list(config.deltas)
        if not deltas or any(int(d) != d or d < 1 for d in deltas) or 1 not in deltas:
            raise ConfigError(
                f"tracker.deltas={deltas}: must be positive integers including 1",
                hint="e.g. tracker.deltas=[1,2,4,8,16,32] (1 is the frame-to-frame step every "
                "chain can fall back on)",
            )
        for key in ("occlusion_threshold", "batch_pairs"):
            if not getattr(config, key) > 0:
                raise ConfigError(f"tracker.{key}={getattr(config, key)}: must be positive")
        for key in ("relative_threshold", "step_variance"):
            if getattr(config, key) < 0:
                raise ConfigError(f"tracker.{key}={getattr(config, key)}: must be >= 0")
        if config.max_disagreement is not None and config.max_disagreement < 0:
            raise ConfigError(f"tracker.max_disagreement={config.max_disagreement}: must be >= 0",
                              hint="or null to keep every far candidate (MFT as published)")
        appearance = config.appearance_threshold
        if appearance is not None and not -1.0 <= appearance < 1.0:
            raise ConfigError(
                f"tracker.appearance_threshold={appearance}: must be in [-1, 1)",
                hint="a correlation threshold, e.g. 0.5, or null to switch the check off",
            )
        if config.appearance_patch < 1 or config.appearance_patch % 2 == 0:
            raise ConfigError(
                f"tracker.appearance_patch={config.appearance_patch}: must be a positive odd number"
            )
        if config.fallback not in ("variance", "previous"):
            raise ConfigError(f"tracker.fallback={config.fallback!r}: unknown",
                              hint="use variance (MFT's) or previous")
        recover = config.recover_frames
        if recover is not None and not (isinstance(recover, int) and recover >= 1):
            raise ConfigError(f"tracker.recover_frames={recover!r}: must be a positive integer",
                              hint="or null: a chain through an occlusion stays occluded (MFT's)")
        threshold = config.uncertainty_threshold
        if threshold is not None and not threshold > 0:
            raise ConfigError(
                f"tracker.uncertainty_threshold={threshold}: must be positive",
                hint="or null to report occlusion from the forward-backward check alone",
            )

    def describe(self) -> dict:
        return dataclasses.asdict(self.config)

    def track(self, inputs: TrackInputs, queries: Queries) -> Tracks:
        frames = np.asarray(inputs.clip.frames)
        num_frames, height, width = frames.shape[:3]
        pair_flow = self.flow_lookup(inputs, queries)
        return self.track_with_flows(queries, pair_flow, num_frames, (width, height), frames)

    def flow_lookup(self, inputs: TrackInputs, queries: Queries) -> PairFlow:
        """The flows :func:`needed_pairs` names for these queries, computed (or read) through
        the preprocessing cache, as a ``pair_flow(i, j)`` lookup (also used by ``tool_chain``
        for its tissue queries)."""
        from tapkit.preprocess import PreprocessConfig, preprocess
        from tapkit.preprocess.cache import FlowCache
        from tapkit.preprocess.stage import direct_flows

        clip = inputs.clip
        frames = np.asarray(clip.frames)
        num_frames, height, width = frames.shape[:3]
        flow = inputs.components["flow"]
        progress = inputs.progress
        # The schedule's pairs are the deltas' (no chaining, no matcher, no masks); every other
        # preprocessing field keeps its default, so the cache key depends on nothing else.
        config = PreprocessConfig(
            schedule="window",
            window_intervals=sorted({int(d) for d in self.config.deltas}),
            max_interval=max(int(d) for d in self.config.deltas),
            chain=False,
            batch_pairs=int(self.config.batch_pairs),
        )
        with inputs.stage("preprocess"):
            supervision = preprocess(clip, flow, None, None, config,
                                     inputs.settings.preprocess_cache, progress)
            query_store = FlowCache(supervision.cache_dir / "query", height, width)
            extra = [
                pair
                for pair in needed_pairs(queries.t, num_frames, self.config)
                if not supervision.has_flow(*pair)
            ]
            written = direct_flows(frames, flow, extra, query_store, config, progress)
            log.info("mft: %d query-frame flow pairs (%d computed)", len(extra), written)

        schedule_store = FlowCache(supervision.cache_dir, height, width)

        def pair_flow(i: int, j: int) -> np.ndarray:
            # Only the flow member of the pair file: its validity masks are not used here.
            store = schedule_store if supervision.has_flow(i, j) else query_store
            with np.load(store.direct_path(i, j)) as data:
                return np.asarray(data["flow"])

        return pair_flow

    def track_with_flows(
        self,
        queries: Queries,
        pair_flow: PairFlow,
        num_frames: int,
        size: tuple[int, int],
        frames: np.ndarray | None = None,
    ) -> Tracks:
        """Track from a flow lookup.

        Args:
            queries: N points, (t, xy) in pixels.
            pair_flow: ``pair_flow(i, j)`` -> float32 [H, W, 2] flow i -> j, for the pairs of
                :func:`needed_pairs`.
            num_frames: T.
            size: (width, height).
            frames: uint8 [T, H, W, 3] RGB for the appearance check (None: no check).

        Returns:
            Tracks [N, T]; ``occlusion_score`` above 1 is occluded.
        """
        state = self.sweeps(queries, pair_flow, num_frames, size, frames)
        xy, variance, score = state.xy, state.variance, state.score
        threshold = self.config.uncertainty_threshold
        if threshold is not None:
            # An uncertain chain scores just above 1: occluded, but ranked below a failed check.
            uncertain = np.sqrt(variance) > threshold
            score = np.where(uncertain, np.maximum(score, 1.0 + 1e-3), score).astype(np.float32)
        return Tracks(xy=xy, occluded=score > 1.0, occlusion_score=score)

    def sweeps(
        self,
        queries: Queries,
        pair_flow: PairFlow,
        num_frames: int,
        size: tuple[int, int],
        frames: np.ndarray | None = None,
    ) -> SweepState:
        """Both sweeps, from the query frames forwards and backwards (arguments as
        :meth:`track_with_flows`); the state says which reference each position came from."""
        state = SweepState.start(queries, num_frames)
        gray = None
        if frames is not None and self.config.appearance_threshold is not None:
            gray = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames])
            gray = gray.astype(np.float32) / 255.0
        query_t = np.asarray(queries.t, np.int64)
        for step in (1, -1):
            sweep(query_t, state, pair_flow, size, self.config, step, gray)
        return state
