"""Windowed test-time optimisation: a long clip fitted as overlapping windows, stitched.

One canonical volume and one deformation network for a whole clip must hold every frame's
content and motion; at a fixed size they hold a 40-frame clip well and a 500-frame one poorly
(docs/results.md, "Long clips"), and the flows of a long clip do not fit in memory. With
``tracker.window=W`` the clip is cut into windows of W frames that overlap by
``tracker.window_overlap`` frames; each is fitted on its own, as a W-frame clip would be
(:class:`~tapkit.preprocess.window.SupervisionWindow`: the same cached preprocessing), so
time is linear in the clip's length and memory that of one window.

Stitching (:func:`stitch_tracks`): each frame belongs to one window (the overlaps are cut at
their middle, the *seams*). A query is tracked in the window that owns its frame; its track
is handed to the next window, forward and backward, at a frame of the overlap where it is
visible (the one nearest the seam), as a new query of that window, and so on to both ends of
the clip. A hand-off is where a windowed track can err (the position at that frame, lifted
again in the next window's volume); a point occluded through a whole overlap is handed on at
the seam from its predicted position. Each point keeps its original query's depth layer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tapkit.engine.occlusion import OUT_OF_FRAME_SCORE, outside_frame

#: ``infer(k, rows, t, xy) -> (xy [n, W_k, 2], score [n, W_k])``: track the points ``rows``
#: (indices of the queries, int [n]) queried at window-``k`` frames ``t`` (int [n]) and pixels
#: ``xy`` (float [n, 2]) through window ``k``'s frames. Scores: occlusion scores, occluded
#: above the threshold given to :func:`stitch_tracks`.
WindowInfer = Callable[[int, np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class WindowPlan:
    """The windows of a clip and where each one's frames end.

    Attributes:
        windows: (start, stop) clip frames of each window, in order; consecutive windows
            overlap.
        seams: for each window, the first frame after the ones it owns (the last is T): window
            k owns ``[seams[k - 1], seams[k])`` (``[0, seams[0])`` for the first).
    """

    windows: tuple[tuple[int, int], ...]
    seams: tuple[int, ...]

    @property
    def num_frames(self) -> int:
        return self.windows[-1][1]

    def owned(self, k: int) -> tuple[int, int]:
        """Clip frames [first, stop) window ``k``'s tracks are written to."""
        return (0 if k == 0 else self.seams[k - 1]), self.seams[k]

    def home(self, t: np.ndarray) -> np.ndarray:
        """int [N]: the window that owns each frame of ``t`` (int [N])."""
        return np.searchsorted(np.asarray(self.seams), np.asarray(t), side="right")

    def overlap(self, k: int) -> tuple[int, int]:
        """Clip frames [first, stop) shared by windows ``k`` and ``k + 1``."""
        return self.windows[k + 1][0], self.windows[k][1]


def plan_windows(num_frames: int, window: int | None, overlap: int) -> WindowPlan:
    """Cut ``num_frames`` frames into windows of ``window`` frames overlapping by ``overlap``.

    The last window ends at the clip's last frame (it overlaps its neighbour more when the
    stride does not divide the clip). A clip no longer than ``window`` (or ``window`` None) is
    one window: the whole clip, as without windows.

    Raises:
        ValueError: ``overlap`` < 1 or not below ``window`` - 1 (a window must own a frame).
    """
    t = int(num_frames)
    if window is None or t <= int(window):
        return WindowPlan(((0, t),), (t,))
    window, overlap = int(window), int(overlap)
    if overlap < 1 or overlap > window - 2:
        raise ValueError(f"the overlap ({overlap}) must be 1 .. window - 2 ({window - 2})")
    stride = window - overlap
    starts = list(range(0, t - window + 1, stride))
    if starts[-1] + window < t:
        starts.append(t - window)
    windows = tuple((s, s + window) for s in starts)
    seams = tuple((windows[k + 1][0] + windows[k][1]) // 2 for k in range(len(windows) - 1))
    return WindowPlan(windows, (*seams, t))


def _hand_off(xy: np.ndarray, score: np.ndarray, frames: np.ndarray, seam: int,
              threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point, the overlap frame to hand it on at and its position there.

    Args:
        xy: float [n, F, 2], the points' tracks over the overlap's clip frames ``frames``.
        score: float [n, F], their occlusion scores.
        frames: int [F], clip frames of the overlap.
        seam: the overlap's seam frame.
        threshold: occluded above it.

    Returns:
        (frame int [n], xy float [n, 2], hidden bool [n]): the visible frame nearest the seam,
        or the seam's frame where the point is occluded throughout (``hidden``).
    """
    distance = np.broadcast_to(np.abs(frames - seam).astype(np.float64), score.shape)
    distance = np.where(score > threshold, np.inf, distance)
    column = np.argmin(distance, axis=1)
    hidden = ~np.isfinite(distance[np.arange(len(column)), column])
    column = np.where(hidden, int(np.argmin(np.abs(frames - seam))), column)
    rows = np.arange(len(column))
    return frames[column], xy[rows, column], hidden


#: Points handed from one window to the next: (rows int [n], clip frame int [n], xy float
#: [n, 2], lost bool [n]).
_Carry = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _no_carry() -> _Carry:
    return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2), np.float32),
            np.zeros(0, bool))


def _join(*parts: _Carry) -> _Carry:
    parts = tuple(p for p in parts if len(p[0])) or (_no_carry(),)
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))  # type: ignore


def stitch_tracks(plan: WindowPlan, query_t: np.ndarray, query_xy: np.ndarray,
                  infer: WindowInfer, threshold: float,
                  frame_size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Track queries through every window of ``plan`` and stitch the tracks.

    Args:
        plan: the windows (:func:`plan_windows`).
        query_t: int [N], clip frames of the queries.
        query_xy: float [N, 2], their pixels.
        infer: tracks points through one window (:data:`WindowInfer`).
        threshold: occlusion scores above it are occluded (chooses the hand-off frames).
        frame_size: (W, H). A point hidden throughout an overlap whose position at the seam
            is outside the frame (more than half a pixel) has left the view: no later window
            can lift it, so it is kept there, occluded (score 2), to that end of the clip.
            None: every point is handed on.

    Returns:
        xy float32 [N, T, 2] and occlusion score float32 [N, T] over the clip's frames.
    """
    query_t = np.asarray(query_t, np.int64)
    query_xy = np.asarray(query_xy, np.float32)
    n, t_all, count = len(query_t), plan.num_frames, len(plan.windows)
    xy_out = np.zeros((n, t_all, 2), np.float32)
    score_out = np.zeros((n, t_all), np.float32)
    if n == 0:
        return xy_out, score_out
    home = plan.home(query_t)
    lost_score = max(OUT_OF_FRAME_SCORE, float(threshold) + 1.0)

    def outside(xy: np.ndarray) -> np.ndarray:
        if frame_size is None:
            return np.zeros(len(xy), bool)
        return outside_frame(xy, *frame_size)

    def run(k: int, carry: _Carry) -> tuple[np.ndarray, np.ndarray]:
        """Track the live points of ``carry`` through window k, keep the lost ones where they
        left; write window k's owned frames. Returns window k's tracks of the live points."""
        rows, t, xy, lost = carry
        start, stop = plan.windows[k]
        first, last = plan.owned(k)
        xy_out[rows[lost], first:last] = xy[lost][:, None, :]
        score_out[rows[lost], first:last] = lost_score
        live = ~lost
        if not live.any():
            return np.zeros((0, stop - start, 2), np.float32), np.zeros((0, stop - start))
        xy_w, score_w = infer(k, rows[live], t[live] - start, xy[live])
        xy_out[rows[live], first:last] = xy_w[:, first - start:last - start]
        score_out[rows[live], first:last] = score_w[:, first - start:last - start]
        return xy_w, score_w

    def onward(k: int, into: int, carry: _Carry, xy_w: np.ndarray,
               score_w: np.ndarray) -> _Carry:
        """What window ``into`` (k +- 1) is handed of ``carry`` after window k tracked its
        live points (``xy_w``, ``score_w``); the lost stay lost."""
        rows, t, xy, lost = carry
        left = min(k, into)
        first, stop = plan.overlap(left)
        start = plan.windows[k][0]
        frame, at, hidden = _hand_off(
            xy_w[:, first - start:stop - start], score_w[:, first - start:stop - start],
            np.arange(first, stop), plan.seams[left], threshold)
        handed = (rows[~lost], frame, at.astype(np.float32), hidden & outside(at))
        return _join(handed, (rows[lost], t[lost], xy[lost], lost[lost]))

    # Forward: window k tracks its own queries and what window k - 1 handed on.
    homed: dict[int, tuple[_Carry, np.ndarray, np.ndarray]] = {}
    carried = _no_carry()
    for k in range(count):
        own = np.flatnonzero(home == k)
        mine = (own, query_t[own], query_xy[own], np.zeros(len(own), bool))
        batch = _join(mine, carried)
        if len(batch[0]) == 0:
            continue
        xy_w, score_w = run(k, batch)
        # The queries come first among the live points: kept for the backward hand-off.
        homed[k] = (mine, xy_w[:len(own)], score_w[:len(own)])
        if k + 1 < count:
            carried = onward(k, k + 1, batch, xy_w, score_w)
    # Backward: window k - 1 tracks what window k holds of the points homed after k - 1.
    carried = _no_carry()
    for k in range(count - 1, 0, -1):
        handed = _no_carry()
        if k in homed and len(homed[k][0][0]):
            mine, xy_own, score_own = homed[k]
            handed = onward(k, k - 1, mine, xy_own, score_own)
        batch = _join(handed, carried)
        if len(batch[0]) == 0:
            carried = _no_carry()
            continue
        xy_w, score_w = run(k - 1, batch)
        carried = onward(k - 1, k - 2, batch, xy_w, score_w) if k >= 2 else _no_carry()
    return xy_out, score_out
