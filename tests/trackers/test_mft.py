"""mft: candidates from several reference frames, re-acquisition after an occlusion, the cache."""

from __future__ import annotations

import numpy as np
import pytest

from tapkit.errors import ConfigError
from tapkit.testing import TrackerContract
from tapkit.trackers.config import FlowChainConfig, MFTConfig
from tapkit.trackers.flow_chain import FlowChainTracker
from tapkit.trackers.mft import MFTTracker, needed_pairs
from tapkit.types import Queries

H, W = 40, 80
GRID = np.stack(np.meshgrid(np.arange(W), np.arange(H)), axis=-1).astype(np.float32)  # [H,W,2]


class FlowTable:
    """``pair_flow(i, j)`` from a function of (i, j), recording which pairs were read."""

    def __init__(self, make) -> None:
        self.make = make
        self.read: set[tuple[int, int]] = set()

    def __call__(self, i: int, j: int) -> np.ndarray:
        self.read.add((i, j))
        return self.make(i, j).astype(np.float32)

    def adjacent(self, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
        """flow_chain's inputs: [T-1, H, W, 2] forward and backward adjacent flows."""
        forward = np.stack([self.make(t, t + 1) for t in range(num_frames - 1)])
        backward = np.stack([self.make(t + 1, t) for t in range(num_frames - 1)])
        return forward.astype(np.float32), backward.astype(np.float32)


def translation(dx: float, dy: float) -> FlowTable:
    return FlowTable(lambda i, j: np.broadcast_to(np.float32([dx, dy]) * (j - i), (H, W, 2)))


def rotation(angle: float, centre=(W / 2, H / 2)) -> FlowTable:
    """Rigid rotation by ``angle`` radians per frame about ``centre``: exact flow i -> j."""
    c = np.float32(centre)

    def make(i: int, j: int) -> np.ndarray:
        a = angle * (j - i)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]], np.float32)
        return (GRID - c) @ rot.T + c - GRID

    return FlowTable(make)


def bar_left(t: int) -> int:
    """The occluder: a vertical bar [left, left + 8) x all rows, moving 4 px left per frame."""
    return 40 - 4 * t


def occluder_flows() -> FlowTable:
    """Background sliding +1 px/frame in x under the bar: the flow at a pixel is the motion of
    whatever it shows in its own frame (so the backward flow into a hidden point is the
    bar's, and the cycle check fails there)."""

    def make(i: int, j: int) -> np.ndarray:
        on_bar = (GRID[..., 0] >= bar_left(i)) & (GRID[..., 0] < bar_left(i) + 8)
        flow = np.zeros((H, W, 2), np.float32)
        flow[..., 0] = np.where(on_bar, -4.0 * (j - i), 1.0 * (j - i))
        return flow

    return FlowTable(make)


def mft(**overrides) -> MFTTracker:
    return MFTTracker(MFTConfig(**overrides))


class TestKnownMotion:
    def test_translation_forwards_and_backwards_from_middle_frames(self):
        num_frames = 12
        queries = Queries(t=[0, 5, 11], xy=[[10.0, 10.0], [30.0, 20.0], [60.0, 30.0]])
        tracks = mft().track_with_flows(queries, translation(2.0, 1.0), num_frames, (W, H))
        t = np.arange(num_frames, dtype=np.float32)
        for row, (q, (x, y)) in enumerate(zip(queries.t, queries.xy)):
            expected = np.stack([x + 2 * (t - q), y + (t - q)], axis=-1)
            np.testing.assert_allclose(tracks.xy[row], expected, atol=1e-4)
        inside = (tracks.xy[..., 0] > -0.5) & (tracks.xy[..., 0] < W - 0.5)
        inside &= (tracks.xy[..., 1] > -0.5) & (tracks.xy[..., 1] < H - 0.5)
        np.testing.assert_array_equal(tracks.occluded, ~inside)

    def test_rotation_is_followed_exactly(self):
        num_frames, angle = 10, 0.03
        queries = Queries(t=[0, 4], xy=[[50.0, 25.0], [30.0, 15.0]])
        tracks = mft().track_with_flows(queries, rotation(angle), num_frames, (W, H))
        centre = np.float32([W / 2, H / 2])
        for row, (q, xy) in enumerate(zip(queries.t, queries.xy)):
            for t in range(num_frames):
                a = angle * (t - q)
                rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
                np.testing.assert_allclose(
                    tracks.xy[row, t], rot @ (xy - centre) + centre, atol=1e-3
                )
        assert not tracks.occluded.any()

    def test_occluded_point_is_reacquired_where_the_chain_drifts(self):
        num_frames = 12
        flows = occluder_flows()
        queries = Queries(t=[0], xy=[[20.0, 20.0]])
        truth = np.float32([[20.0 + t, 20.0] for t in range(num_frames)])
        hidden = [bar_left(t) <= truth[t, 0] < bar_left(t) + 8 for t in range(num_frames)]
        assert [t for t in range(num_frames) if hidden[t]] == [4, 5]

        tracks = mft().track_with_flows(queries, flows, num_frames, (W, H))
        assert tracks.occluded[0].tolist() == hidden
        visible = ~np.asarray(hidden)
        np.testing.assert_allclose(tracks.xy[0, visible], truth[visible], atol=1e-4)

        forward, backward = flows.adjacent(num_frames)
        chained = FlowChainTracker(FlowChainConfig()).track_with_flows(
            queries, forward, backward, (W, H)
        )
        # The plain chain follows the bar once it is on it and never comes back.
        assert np.abs(chained.xy[0, 6:] - truth[6:]).max() > 10.0

    def test_far_flows_wrong_alike_both_ways_are_dropped(self):
        # Flows 8+ frames apart see no motion, in both directions: the cycle check passes them.
        def make(i: int, j: int) -> np.ndarray:
            step = 0.0 if abs(j - i) >= 8 else 2.0 * (j - i)
            return np.broadcast_to(np.float32([step, 0.0]), (H, W, 2))

        queries = Queries(t=[0], xy=[[10.0, 20.0]])
        truth = 10.0 + 2.0 * np.arange(12)
        pure = mft(max_disagreement=None).track_with_flows(queries, FlowTable(make), 12, (W, H))
        assert abs(pure.xy[0, 8, 0] - truth[8]) > 10.0  # MFT alone takes the wrong far flow
        guarded = mft().track_with_flows(queries, FlowTable(make), 12, (W, H))
        np.testing.assert_allclose(guarded.xy[0, :, 0], truth, atol=1e-4)

    def test_a_clip_shorter_than_the_largest_delta(self):
        num_frames = 5
        flows = translation(1.5, -0.5)
        queries = Queries(t=[2], xy=[[30.0, 20.0]])
        tracks = mft(deltas=[1, 2, 4, 8, 16, 32]).track_with_flows(
            queries, flows, num_frames, (W, H)
        )
        t = np.arange(num_frames, dtype=np.float32)
        expected = np.stack([30 + 1.5 * (t - 2), 20 - 0.5 * (t - 2)], axis=-1)
        np.testing.assert_allclose(tracks.xy[0], expected, atol=1e-4)
        assert not tracks.occluded.any()
        assert all(abs(i - j) < num_frames for i, j in flows.read)

    def test_without_query_candidates_deltas_alone_track(self):
        flows = translation(1.0, 0.0)
        queries = Queries(t=[3], xy=[[30.0, 20.0]])
        tracks = mft(from_query=False).track_with_flows(queries, flows, 9, (W, H))
        np.testing.assert_allclose(tracks.xy[0, :, 0], 30.0 + np.arange(9) - 3, atol=1e-4)
        assert all(abs(i - j) in (1, 2, 4, 8) for i, j in flows.read)

    def test_uncertainty_threshold_reports_long_chains_occluded(self):
        flows = translation(1.0, 0.0)
        queries = Queries(t=[0], xy=[[10.0, 20.0]])
        # Every step adds 1 px^2, and without query candidates frame 3 needs two steps
        # (2 + 1): sigma sqrt(2) there, 1 at frames 1, 2 and 4.
        tracks = mft(from_query=False, uncertainty_threshold=1.2).track_with_flows(
            queries, flows, 5, (W, H)
        )
        assert tracks.occluded[0].tolist() == [False, False, False, True, False]


def false_occlusion_flows(dx: float = 3.0, far_from: int | None = None) -> FlowTable:
    """A translation by ``dx`` px/frame whose adjacent backward flow 3 -> 2 is 10 px wrong, so
    the step 2 -> 3 fails the cycle check although every forward flow is right. Flows more
    than one frame apart fail their check (their backward flow is 10 px off), except, with
    ``far_from``, those starting at or after that frame: they see no motion, alike both ways."""

    def make(i: int, j: int) -> np.ndarray:
        flow = np.float32([dx * (j - i), 0.0])
        if abs(j - i) > 1:
            if far_from is not None and min(i, j) >= far_from:
                flow = np.float32([0.0, 0.0])
            elif j < i:
                flow = flow + np.float32([10.0, 0.0])
        elif (i, j) == (3, 2):
            flow = flow + np.float32([10.0, 0.0])
        return np.broadcast_to(flow, (H, W, 2))

    return FlowTable(make)


class TestOcclusionRecovery:
    """A false occlusion (one step failing its check, nothing far to bypass it)."""

    def test_a_chain_is_reported_visible_again_after_recover_frames(self):
        queries = Queries(t=[0], xy=[[10.0, 20.0]])
        flows = false_occlusion_flows()
        tracks = mft(recover_frames=4).track_with_flows(queries, flows, 12, (W, H))
        np.testing.assert_allclose(tracks.xy[0, :, 0], 10.0 + 3.0 * np.arange(12), atol=1e-4)
        # Occluded at 3 (the failed step), still at 4-6 (visible steps for 1-3 frames), then
        # visible from 7, 4 frames after the failed step.
        assert np.flatnonzero(tracks.occluded[0]).tolist() == [3, 4, 5, 6]

    @pytest.mark.parametrize(
        "overrides", [{}, {"max_disagreement": None, "appearance_threshold": None}]
    )
    def test_by_default_the_chain_stays_occluded_as_in_mft(self, overrides):
        # The defaults and MFT as published (the safeguards off) keep MFT's occlusion memory.
        queries = Queries(t=[0], xy=[[10.0, 20.0]])
        tracks = mft(**overrides).track_with_flows(queries, false_occlusion_flows(), 12, (W, H))
        assert np.flatnonzero(tracks.occluded[0]).tolist() == list(range(3, 12))
        np.testing.assert_allclose(tracks.xy[0, :, 0], 10.0 + 3.0 * np.arange(12), atol=1e-4)

    def test_flow_chain_reports_the_failed_step_only(self):
        # The reference point of the comparison: flow_chain re-acquires at once.
        flows = false_occlusion_flows()
        forward, backward = flows.adjacent(12)
        chained = FlowChainTracker(FlowChainConfig()).track_with_flows(
            Queries(t=[0], xy=[[10.0, 20.0]]), forward, backward, (W, H)
        )
        assert np.flatnonzero(chained.occluded[0]).tolist() == [3]

    def test_without_a_clean_candidate_the_previous_frame_chain_wins(self):
        # After the false occlusion at 3 every chain is tainted; flows from frame 3 on that
        # skip frames see no motion (wrong alike both ways), so they pass their check with
        # less variance than the chain through the failed step, and land dx * delta behind.
        # (With recover_frames, candidates whose own step fails rank last: the query frame's
        # direct flows, which fail here, do not compete with those two.)
        queries = Queries(t=[0], xy=[[10.0, 20.0]])
        truth = 10.0 + 3.0 * np.arange(12)
        flows = false_occlusion_flows(far_from=3)
        by_variance = mft(fallback="variance", recover_frames=4).sweeps(queries, flows, 12, (W, H))
        assert by_variance.reference[0, 5] == 3  # two frames of no motion: 6 px behind
        assert abs(by_variance.xy[0, 5, 0] - (truth[5] - 6.0)) < 1e-4
        assert np.abs(by_variance.xy[0, 5:, 0] - truth[5:]).min() >= 6.0 - 1e-4
        previous = mft(fallback="previous", recover_frames=4).sweeps(queries, flows, 12, (W, H))
        np.testing.assert_allclose(previous.xy[0, :, 0], truth, atol=1e-4)
        assert previous.reference[0, 3:].tolist() == list(range(2, 11))

    def test_a_clean_far_candidate_still_wins_over_the_previous_frame(self):
        # The fallback is for the case without a clean candidate only: the occluder test's
        # re-acquisition comes from a reference before the occlusion.
        flows = occluder_flows()
        for overrides in ({"fallback": "previous"}, {"fallback": "previous", "recover_frames": 2}):
            state = mft(**overrides).sweeps(Queries(t=[0], xy=[[20.0, 20.0]]), flows, 12, (W, H))
            assert state.reference[0, 6] not in (5, 4)
            assert abs(state.xy[0, 6, 0] - 26.0) < 1e-4
            # Riding the bar at 5, the chain through the occluded step 3 -> 4 passes its check.
            assert state.score[0, 5] > 1.0


class TestFlowPairs:
    def test_pairs_read_are_the_deltas_and_the_query_frames(self):
        num_frames = 40
        queries = Queries(t=[0, 0, 17], xy=[[10.0, 10.0], [20.0, 20.0], [40.0, 20.0]])
        flows = translation(0.5, 0.0)
        mft().track_with_flows(queries, flows, num_frames, (W, H))
        expected = needed_pairs(np.asarray(queries.t), num_frames, MFTConfig())
        assert flows.read <= expected
        deltas = {1, 2, 4, 8, 16, 32}
        query = {(q, t) for q in (0, 17) for t in range(num_frames) if t != q}
        assert expected == {
            (i, j) for i in range(num_frames) for j in range(num_frames)
            if abs(i - j) in deltas
        } | query | {(j, i) for i, j in query}

    def test_the_cost_is_linear_in_the_clip_length(self):
        # O(T x |deltas|) + O(T x query frames), not O(T^2).
        for num_frames in (100, 400):
            pairs = needed_pairs(np.array([0]), num_frames, MFTConfig())
            assert len(pairs) <= 2 * num_frames * (6 + 1)


class TestConfig:
    @pytest.mark.parametrize(
        "overrides, key",
        [
            ({"deltas": [2, 4]}, "deltas"),
            ({"deltas": []}, "deltas"),
            ({"deltas": [1, 0]}, "deltas"),
            ({"occlusion_threshold": 0.0}, "occlusion_threshold"),
            ({"step_variance": -1.0}, "step_variance"),
            ({"uncertainty_threshold": 0.0}, "uncertainty_threshold"),
            ({"max_disagreement": -1.0}, "max_disagreement"),
            ({"appearance_threshold": 1.0}, "appearance_threshold"),
            ({"appearance_patch": 4}, "appearance_patch"),
            ({"recover_frames": 0}, "recover_frames"),
            ({"fallback": "nearest"}, "fallback"),
        ],
    )
    def test_bad_values_name_the_key(self, overrides, key):
        with pytest.raises(ConfigError, match=f"tracker.{key}"):
            mft(**overrides)

    def test_describe_records_the_config(self):
        info = mft(deltas=[1, 3]).describe()
        assert info["name"] == "mft" and info["deltas"] == [1, 3]


class TestMFTContract(TrackerContract):
    def make_component(self):
        return mft()


def test_a_rerun_reuses_the_cached_flows(tmp_path, monkeypatch):
    contract = TestMFTContract()
    clip = contract.make_clip()
    queries = Queries(t=[0, 3], xy=[[20.0, 20.0], [30.0, 24.0]])
    tracker = mft()
    inputs = contract.make_inputs(tracker, clip, tmp_path)
    first = tracker.track(inputs, queries)
    files = sorted(p.name for p in (tmp_path / "cache").rglob("*.npz"))
    assert files

    flow = inputs.components["flow"]  # the flow component the run built for the tracker

    def no_flow(*args, **kwargs):
        raise AssertionError("the rerun computed a flow")

    monkeypatch.setattr(flow, "_pair_flow", no_flow)
    tracker = mft()
    again = contract.make_inputs(tracker, clip, tmp_path)
    again.components["flow"] = flow
    second = tracker.track(again, queries)
    np.testing.assert_array_equal(first.xy, second.xy)
    assert sorted(p.name for p in (tmp_path / "cache").rglob("*.npz")) == files


def test_plus_method_mft_runs_and_records_itself(tmp_path):
    """The CLI composes +method=mft with a bad-value check and records the tracker."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1")
    small = ["data.num_frames=8", "data.width=96", "data.height=80", "output.overlay=false",
             f"cache_dir={tmp_path / 'cache'}", "progress=false"]
    run_dir = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "tapkit", "+method=mft", *small, f"hydra.run.dir={run_dir}"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert result.returncode == 0, result.stderr
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["components"]["tracker"]["name"] == "mft"
    assert metrics["components"]["tracker"]["deltas"] == [1, 2, 4, 8, 16, 32]
    assert metrics["components"]["flow"]["name"] == "dis"
    assert "preprocess" in metrics["timing"]

    bad = subprocess.run(
        [sys.executable, "-m", "tapkit", "+method=mft", "tracker.deltas=[2,4]", *small,
         f"hydra.run.dir={tmp_path / 'bad'}"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert bad.returncode != 0
    assert "tracker.deltas" in bad.stdout + bad.stderr
    assert "Traceback" not in bad.stdout + bad.stderr
