"""Chained optical flow with a forward-backward occlusion test.

The paper's "RAFT" baseline row (with ``flow=raft``): each query is carried frame to frame
by the flow supervisor's adjacent-frame flow, forwards to the last frame and backwards to the
first. A step t -> t+1 is marked occluded when the backward flow does not bring the point
back: ``|p + f(p) + b(p + f(p)) - p| > cycle_threshold + relative_threshold * (|f| + |b|)``
(the relative term of Sundaram et al. 2010, so fast motion is not all flagged), or when the
point leaves the frame. The chain goes on through an occlusion from the predicted position, so
a point can be re-acquired when it reappears where the flow carried it.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from tapkit.components.flow import FlowSupervisor
from tapkit.components.tracker import Tracker, TrackInputs
from tapkit.engine.occlusion import OUT_OF_FRAME_SCORE, outside_frame
from tapkit.trackers.config import FlowChainConfig
from tapkit.types import Queries, Tracks

log = logging.getLogger(__name__)


def adjacent_flows(
    flow: FlowSupervisor, frames: np.ndarray, batch_pairs: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Flows between consecutive frames, both directions.

    Args:
        flow: the flow supervisor.
        frames: uint8 [T, H, W, 3].
        batch_pairs: pairs per supervisor call.

    Returns:
        forward float32 [T-1, H, W, 2] (t -> t+1) and backward float32 [T-1, H, W, 2]
        (t+1 -> t).
    """
    video = torch.from_numpy(np.ascontiguousarray(frames))
    steps, height, width = len(frames) - 1, frames.shape[1], frames.shape[2]
    # Filled in place, not concatenated from a list: the flows are most of a long clip's
    # memory (1.2 GB for 600 frames at 480x270), and a concatenation holds them twice.
    forward = np.empty((max(steps, 0), height, width, 2), np.float32)
    backward = np.empty_like(forward)
    for start in range(0, steps, batch_pairs):
        stop = min(start + batch_pairs, steps)
        a, b = video[start:stop].to(flow.device), video[start + 1 : stop + 1].to(flow.device)
        pair = flow(torch.cat([a, b]), torch.cat([b, a])).float().cpu().numpy()
        forward[start:stop] = pair[: stop - start]
        backward[start:stop] = pair[stop - start :]
    return forward, backward


def sample_flow(flow: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a flow field at sub-pixel points (border-clamped).

    Args:
        flow: float32 [H, W, 2].
        xy: float [N, 2] (x, y) pixels.

    Returns:
        float32 [N, 2].
    """
    height, width = flow.shape[:2]
    x = np.clip(xy[:, 0], 0, width - 1)
    y = np.clip(xy[:, 1], 0, height - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), width - 2 if width > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), height - 2 if height > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    wx, wy = (x - x0)[:, None], (y - y0)[:, None]
    top = flow[y0, x0] * (1 - wx) + flow[y0, x1] * wx
    bottom = flow[y1, x0] * (1 - wx) + flow[y1, x1] * wx
    return (top * (1 - wy) + bottom * wy).astype(np.float32)


def chain(
    start_xy: np.ndarray,
    step_flows: list[np.ndarray],
    check_flows: list[np.ndarray],
    size: tuple[int, int],
    config: FlowChainConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Carry points along a sequence of flows, scoring each step's cycle consistency.

    Args:
        start_xy: float [N, 2] positions in the first frame of the chain.
        step_flows: flows from each frame of the chain to the next, each [H, W, 2].
        check_flows: the reverse flows of the same steps, each [H, W, 2].
        size: (width, height).
        config: thresholds.

    Returns:
        xy float32 [N, S, 2] and occlusion score float32 [N, S] for the S steps
        (score > 1 means occluded).
    """
    width, height = size
    positions, scores = [], []
    xy = start_xy.astype(np.float32)
    for forward, backward in zip(step_flows, check_flows):
        f = sample_flow(forward, xy)
        moved = xy + f
        b = sample_flow(backward, moved)
        error = np.linalg.norm(moved + b - xy, axis=1)
        allowed = config.cycle_threshold + config.relative_threshold * (
            np.linalg.norm(f, axis=1) + np.linalg.norm(b, axis=1)
        )
        score = error / allowed
        score = np.where(outside_frame(moved, width, height),
                         np.maximum(score, OUT_OF_FRAME_SCORE), score)
        xy = moved
        positions.append(xy)
        scores.append(score.astype(np.float32))
    if not positions:
        return np.zeros((len(start_xy), 0, 2), np.float32), np.zeros((len(start_xy), 0), np.float32)
    return np.stack(positions, axis=1), np.stack(scores, axis=1)


class FlowChainTracker(Tracker):
    """Tracker ``flow_chain``: chained adjacent-frame flow, forward-backward occlusion.

    Args:
        config: :class:`~tapkit.trackers.config.FlowChainConfig`.
    """

    uses = ("flow",)
    config: FlowChainConfig

    def track(self, inputs: TrackInputs, queries: Queries) -> Tracks:
        clip = inputs.clip
        flow = inputs.components["flow"]
        with inputs.stage("flow"):
            forward, backward = adjacent_flows(flow, clip.frames, self.config.batch_pairs)
        return self.track_with_flows(queries, forward, backward, (clip.width, clip.height))

    def track_with_flows(
        self, queries: Queries, forward: np.ndarray, backward: np.ndarray, size: tuple[int, int]
    ) -> Tracks:
        """Track from precomputed adjacent flows ([T-1, H, W, 2] each direction)."""
        num_frames = forward.shape[0] + 1
        xy = np.zeros((len(queries), num_frames, 2), np.float32)
        score = np.zeros((len(queries), num_frames), np.float32)
        for t in np.unique(queries.t):
            rows = np.flatnonzero(queries.t == t)
            start = queries.xy[rows]
            xy[rows, t] = start
            after_xy, after_score = chain(
                start, list(forward[t:]), list(backward[t:]), size, self.config
            )
            xy[rows, t + 1 :] = after_xy
            score[rows, t + 1 :] = self._sticky(after_score)
            if self.config.backward and t > 0:
                before_xy, before_score = chain(
                    start, list(backward[:t][::-1]), list(forward[:t][::-1]), size, self.config
                )
                xy[rows, :t] = before_xy[:, ::-1]
                score[rows, :t] = self._sticky(before_score)[:, ::-1]
            elif t > 0:
                xy[rows, :t] = start[:, None]
                score[rows, :t] = 2.0
        return Tracks(xy=xy, occluded=score > 1.0, occlusion_score=score)

    def _sticky(self, score: np.ndarray) -> np.ndarray:
        """Without re-acquisition, a point stays occluded after its first failed check."""
        if self.config.reacquire:
            return score
        return np.maximum.accumulate(score, axis=1)
