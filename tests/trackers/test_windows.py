"""Windowed test-time optimisation (issue 17): the window plan, the stitching of per-window
tracks through the overlaps, and the window view of a clip's supervision
(tapkit.trackers.windows, tapkit.preprocess.window)."""

from __future__ import annotations

import numpy as np
import pytest

from tapkit.preprocess.supervision import MissingPairError
from tapkit.preprocess.window import SupervisionWindow
from tapkit.trackers.windows import plan_windows, stitch_tracks


class TestPlan:
    def test_a_clip_no_longer_than_the_window_is_one_window(self):
        for window in (None, 40, 60):
            plan = plan_windows(40, window, 8)
            assert plan.windows == ((0, 40),) and plan.seams == (40,)

    def test_windows_cover_the_clip_overlap_and_each_frame_has_one_owner(self):
        plan = plan_windows(200, 40, 8)
        assert plan.windows[0] == (0, 40) and plan.windows[-1][1] == 200
        assert [b - a for a, b in plan.windows] == [40] * len(plan.windows)
        owners = np.concatenate([np.full(plan.owned(k)[1] - plan.owned(k)[0], k)
                                 for k in range(len(plan.windows))])
        assert len(owners) == 200 and np.all(np.diff(owners) >= 0)
        for k in range(len(plan.windows) - 1):
            first, stop = plan.overlap(k)
            assert stop - first >= 8
            assert first <= plan.seams[k] < stop  # the seam is inside the overlap
        # Each frame's home is the window that owns it, and lies inside that window.
        t = np.arange(200)
        home = plan.home(t)
        assert np.array_equal(home, owners)
        for frame, k in zip(t, home):
            assert plan.windows[k][0] <= frame < plan.windows[k][1]

    def test_the_last_window_ends_at_the_clip_when_the_stride_does_not_divide_it(self):
        plan = plan_windows(101, 40, 8)
        assert plan.windows == ((0, 40), (32, 72), (61, 101))

    @pytest.mark.parametrize("overlap", [0, 39, 40])
    def test_an_overlap_that_leaves_a_window_nothing_is_refused(self, overlap):
        with pytest.raises(ValueError, match="overlap"):
            plan_windows(100, 40, overlap)


def _linear_infer(velocity, bias=None, hidden=None, width=None):
    """An ``infer`` whose window k moves every point by ``velocity`` px per frame, plus
    ``bias[k]`` px in every frame but the query's (a window's error), with occlusion scores 1
    on the clip frames in ``hidden`` and 0 elsewhere (and where x leaves ``width``); records
    its calls."""
    calls = []

    def infer(k, rows, t, xy):
        start, stop = plan.windows[k]
        frames = np.arange(stop - start)
        out = xy[:, None, :] + (frames[None, :, None] - t[:, None, None]) * np.asarray(velocity)
        if bias is not None:
            off = frames[None, :] != t[:, None]
            out = out + off[..., None] * np.asarray(bias[k], np.float32)
        score = np.zeros((len(rows), stop - start), np.float32)
        for frame in hidden or ():
            if start <= frame < stop:
                score[:, frame - start] = 1.0
        if width is not None:
            score = np.where((out[..., 0] < -0.5) | (out[..., 0] > width - 0.5), 2.0, score)
        calls.append((k, rows.copy(), t + start))
        return out.astype(np.float32), score

    plan = plan_windows(100, 30, 6)
    return plan, infer, calls


class TestStitch:
    def test_exact_windows_give_the_exact_track_over_the_whole_clip(self):
        plan, infer, calls = _linear_infer((1.5, -0.5))
        t = np.array([0, 50, 99, 27])
        xy = np.array([[10, 20], [40, 60], [5, 5], [0, 0]], np.float32)
        out, score = stitch_tracks(plan, t, xy, infer, threshold=0.5)
        frames = np.arange(100)
        expected = xy[:, None, :] + (frames[None, :, None] - t[:, None, None]) * np.array(
            [1.5, -0.5])
        assert np.allclose(out, expected, atol=1e-4)
        assert np.all(score == 0)
        # Every window ran: forward for what lies after a query, backward for what lies before.
        assert {k for k, _, _ in calls} == set(range(len(plan.windows)))

    def test_a_hand_off_continues_from_the_previous_windows_position(self):
        # Window k errs by bias[k] away from the query frame: the errors add up window by
        # window through the hand-offs, and the track is continuous at each seam.
        bias = [(0.0, 0.0), (1.0, 0.0), (0.0, 2.0), (-1.0, 0.5)]
        plan, infer, _ = _linear_infer((0.0, 0.0), bias=bias)
        assert len(plan.windows) == len(bias)
        out, _ = stitch_tracks(plan, np.array([3]), np.array([[10.0, 10.0]], np.float32),
                               infer, threshold=0.5)
        total = np.zeros(2)
        for k in range(len(plan.windows)):
            first, stop = plan.owned(k)
            # Handed on at the seam (every frame is visible): there window k's query is the
            # position window k - 1 gave, and its own error starts after it.
            if k > 0:
                assert np.allclose(out[0, first], 10.0 + total), k
                first += 1
            total += bias[k]
            assert np.allclose(out[0, first:stop], 10.0 + total), k

    def test_the_hand_off_frame_is_a_visible_one(self):
        plan, infer, calls = _linear_infer((1.0, 0.0), hidden=range(20, 30))
        # Window 0 is (0, 30), window 1 (24, 54): the overlap 24-29 is hidden, so the point is
        # handed on at the seam; with 27 visible it is handed on there.
        stitch_tracks(plan, np.array([0]), np.array([[0.0, 0.0]], np.float32), infer, 0.5)
        handed = [(k, int(t[0])) for k, rows, t in calls if k == 1]
        assert handed == [(1, plan.seams[0])]
        plan, infer, calls = _linear_infer((1.0, 0.0), hidden=[24, 25, 26, 28, 29])
        stitch_tracks(plan, np.array([0]), np.array([[0.0, 0.0]], np.float32), infer, 0.5)
        assert [int(t[0]) for k, rows, t in calls if k == 1] == [27]

    def test_a_point_that_leaves_the_frame_stays_out_of_view(self):
        # Point 0 moves right at 3 px a frame from x = 10 and leaves the 100-px frame at frame
        # 30, inside window 1 (24, 54): hidden throughout the next overlap (48-53), it is
        # kept where it was at that seam, occluded, and never handed to a later window.
        # Point 1, queried at the last frame, leaves the frame going backward.
        plan, infer, calls = _linear_infer((3.0, 0.0), width=100)
        t = np.array([0, 99])
        xy = np.array([[10.0, 5.0], [99.0, 5.0]], np.float32)
        out, score = stitch_tracks(plan, t, xy, infer, 0.5, frame_size=(100, 50))
        assert not any(0 in rows for k, rows, _ in calls if k >= 2)
        seam = plan.seams[1]
        assert np.allclose(out[0, seam:], out[0, seam])
        assert np.all(score[0, seam:] == 2.0)
        assert np.all(score[0, :30] == 0) and np.all(score[0, 30:] > 0.5)
        assert np.all(score[1, 99 - 11:] == 0) and np.all(score[1, :66] > 0.5)
        # Without a frame size every point is handed on, whatever its position.
        plan, infer, calls = _linear_infer((3.0, 0.0), width=100)
        stitch_tracks(plan, t, xy, infer, 0.5)
        assert any(0 in rows for k, rows, _ in calls if k >= 2)

    def test_no_queries(self):
        plan, infer, calls = _linear_infer((1.0, 0.0))
        out, score = stitch_tracks(plan, np.zeros(0, np.int64), np.zeros((0, 2)), infer, 0.5)
        assert out.shape == (0, 100, 2) and score.shape == (0, 100) and not calls


class _Base:
    """A clip's supervision with flows between frames at most 3 apart; flow(i, j) = j - i."""

    num_frames, height, width = 12, 4, 5
    components = {"flow": {"name": "fake"}}
    manifest = {"schedule": "window", "max_interval": 3, "num_frames": 12}

    def __init__(self):
        self.masks = np.arange(12)[:, None, None] * np.ones((1, 4, 5)) > 5

    def flow_pairs(self):
        return [(i, j) for i in range(12) for j in range(12) if 0 < abs(i - j) <= 3]

    def flow(self, i, j):
        return type("P", (), {"flow": np.full((4, 5, 2), j - i, np.float32)})()

    def valid_mask(self, i, j):
        return np.full((4, 5), i + j > 0)

    def pair_stats(self):
        return np.arange(144).reshape(12, 12)

    def count_map(self, i):
        return np.full((4, 5), float(i), np.float32)

    def match_pairs(self):
        return [(0, 9), (5, 8), (8, 5)]

    def matches(self, i, j):
        return (i, j)


class TestSupervisionWindow:
    def test_frames_are_reindexed_and_only_pairs_inside_exist(self):
        base = _Base()
        view = SupervisionWindow(base, 4, 9)
        assert view.num_frames == 5 and (view.height, view.width) == (4, 5)
        assert view.manifest["num_frames"] == 5 and view.manifest["window"] == [4, 9]
        assert view.manifest["max_interval"] == 3
        pairs = view.flow_pairs()
        assert pairs == sorted(pairs) and (0, 3) in pairs and (4, 1) in pairs
        assert all(0 <= i < 5 and 0 <= j < 5 for i, j in pairs)
        assert not view.has_flow(0, 4)  # clip frames 4 and 8: 4 apart, no flow in the clip
        assert view.flow(1, 3).flow[0, 0, 0] == 2  # clip frames 5 -> 7
        assert np.array_equal(view.pair_stats(), base.pair_stats()[4:9, 4:9])
        assert view.count_map(0)[0, 0] == 4.0
        assert np.array_equal(view.masks, base.masks[4:9])
        assert view.match_pairs() == [(1, 4), (4, 1)]  # (5, 8) and (8, 5); (0, 9) leaves
        assert view.matches(1, 4) == (5, 8)
        with pytest.raises(MissingPairError, match="clip frames 4, 8"):
            view.flow(0, 4)

    @pytest.mark.parametrize(("start", "stop"), [(-1, 4), (4, 4), (6, 13)])
    def test_a_window_outside_the_clip_is_refused(self, start, stop):
        with pytest.raises(ValueError, match="not inside"):
            SupervisionWindow(_Base(), start, stop)
