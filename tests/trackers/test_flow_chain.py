"""flow_chain: chaining, the forward-backward occlusion test, both directions."""

from __future__ import annotations

import numpy as np

from tapkit.testing import TrackerContract
from tapkit.trackers.config import FlowChainConfig
from tapkit.trackers.flow_chain import FlowChainTracker, sample_flow
from tapkit.types import Queries

H, W, T = 40, 60, 6


def constant_flows(dx: float, dy: float) -> tuple[np.ndarray, np.ndarray]:
    forward = np.zeros((T - 1, H, W, 2), np.float32)
    forward[..., 0], forward[..., 1] = dx, dy
    return forward, -forward


def test_sample_flow_is_bilinear():
    flow = np.zeros((4, 5, 2), np.float32)
    flow[..., 0] = np.arange(5)[None, :]  # dx = x
    flow[..., 1] = np.arange(4)[:, None] * 10  # dy = 10 y
    out = sample_flow(flow, np.array([[1.25, 2.5], [10.0, -3.0]]))
    np.testing.assert_allclose(out, [[1.25, 25.0], [4.0, 0.0]], atol=1e-6)


def test_translation_is_tracked_forwards_and_backwards():
    forward, backward = constant_flows(2.0, 1.0)
    queries = Queries(t=[0, 3], xy=[[10.0, 10.0], [20.0, 15.0]])
    tracks = FlowChainTracker(FlowChainConfig()).track_with_flows(queries, forward, backward, (W, H))
    expected_0 = np.array([[10 + 2 * t, 10 + t] for t in range(T)], np.float32)
    expected_1 = np.array([[20 + 2 * (t - 3), 15 + (t - 3)] for t in range(T)], np.float32)
    np.testing.assert_allclose(tracks.xy[0], expected_0, atol=1e-5)
    np.testing.assert_allclose(tracks.xy[1], expected_1, atol=1e-5)
    assert not tracks.occluded.any()


def test_leaving_the_frame_is_occluded():
    forward, backward = constant_flows(8.0, 0.0)
    queries = Queries(t=[0], xy=[[40.0, 20.0]])
    tracks = FlowChainTracker(FlowChainConfig()).track_with_flows(queries, forward, backward, (W, H))
    inside = tracks.xy[0, :, 0] <= W - 0.5
    np.testing.assert_array_equal(tracks.occluded[0], ~inside)


def test_cycle_failure_marks_occlusion_and_sticky_option():
    forward, backward = constant_flows(1.0, 0.0)
    # Frame 2 -> 1 flow does not bring points of the right half back: occluded at frame 2.
    backward[1, :, 30:, 0] = 9.0
    queries = Queries(t=[0], xy=[[28.5, 20.0]])
    config = FlowChainConfig(cycle_threshold=1.0, relative_threshold=0.0)
    tracks = FlowChainTracker(config).track_with_flows(queries, forward, backward, (W, H))
    assert tracks.occluded[0].tolist() == [False, False, True, False, False, False]
    sticky = FlowChainConfig(cycle_threshold=1.0, relative_threshold=0.0, reacquire=False)
    tracks = FlowChainTracker(sticky).track_with_flows(queries, forward, backward, (W, H))
    assert tracks.occluded[0].tolist() == [False, False, True, True, True, True]


class TestFlowChainContract(TrackerContract):
    def make_component(self):
        return FlowChainTracker(FlowChainConfig())
