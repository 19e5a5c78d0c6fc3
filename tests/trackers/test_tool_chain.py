"""tool_chain: tool queries by their instrument's motion, tissue by flow, mask occlusion."""

from __future__ import annotations

import numpy as np
import pytest
from tools.scenes import H, W, apply, pose, scene

from tapkit.errors import ConfigError
from tapkit.testing import TrackerContract
from tapkit.tools.motion import estimate_tool_motion
from tapkit.trackers.config import MFTConfig, ToolChainConfig
from tapkit.trackers.tool_chain import ToolChainTracker, tissue_flow
from tapkit.types import Clip, Queries

T = 8


def entering_scene():
    """A tool entering through the left border at 7 px/frame over still tissue (zero flow)."""
    poses = [pose(0.0, -6.0 + 7.0 * t, 50.0) for t in range(T)]
    masks, forward, backward, _ = scene([poses], textured_flow=False)
    return poses, masks, forward, backward


@pytest.mark.parametrize("tissue", ["mft", "flow_chain"])
def test_tool_point_entering_is_carried_and_hidden_before_it_enters(tissue):
    poses, masks, forward, backward = entering_scene()
    config = ToolChainConfig(tissue=tissue)

    def still(i: int, j: int) -> np.ndarray:  # every pair's flow: the scene's zero flow
        return np.zeros((H, W, 2), np.float32)

    motion = estimate_tool_motion(masks, forward, backward, config.motion)
    local = np.array([[-30.0, 2.0]])  # on the shaft, in view from frame 4 on
    first = next(t for t in range(T) if apply(poses[t], local)[0, 0] >= 0.5)
    tissue_xy = np.array([[60.0, 50.0]])  # under the tool from frame ~5 on
    queries = Queries(t=[first, 0], xy=np.concatenate([apply(poses[first], local), tissue_xy]))
    tracks = ToolChainTracker(config).track_with(queries, masks, forward, backward, motion,
                                                 still)
    truth = np.stack([apply(p, local)[0] for p in poses])
    visible = truth[:, 0] >= 0.5
    assert np.abs(tracks.xy[0, visible] - truth[visible]).max() < 2.5
    assert tracks.occluded[0, ~visible].all() and not tracks.occluded[0, visible].any()
    # The tissue point stays put (zero tissue flow) and is hidden while a tool covers it.
    np.testing.assert_allclose(tracks.xy[1], np.repeat(tissue_xy, T, axis=0), atol=1e-4)
    covered = masks[:, 50, 60]
    assert tracks.occluded[1, covered].all() and not tracks.occluded[1, ~covered].any()


def test_jaw_point_is_carried_by_its_part_with_motion_parts_on():
    from tools.scenes import articulated_scene

    shaft = [pose(0.3 + 0.01 * t, 68.0 + 2.5 * t, 40.0 + 1.0 * t) for t in range(T)]
    masks, forward, backward, jaw = articulated_scene(shaft, [0.12 * t for t in range(T)])
    local = np.array([[16.0, 1.0]])  # on the jaw, 16 px from its pivot
    queries = Queries(t=[3], xy=apply(jaw[3], local))
    truth = np.stack([apply(p, local)[0] for p in jaw])
    errors = {}
    for parts in (False, True):
        config = ToolChainConfig()
        config.motion.parts = parts
        motion = estimate_tool_motion(masks, forward, backward, config.motion)
        tracks = ToolChainTracker(config).track_with(queries, masks, forward, backward, motion)
        assert not tracks.occluded.any()
        errors[parts] = np.linalg.norm(tracks.xy[0] - truth, axis=1).max()
        if not parts:  # off: the instance's motion, as before parts existed
            expected, _ = motion.carry(1, 3, queries.xy)
            np.testing.assert_array_equal(tracks.xy, expected)
    assert errors[True] < 2.0 and errors[False] > 5.0, errors


def sweeping_scene():
    """A tool sweeping down across tissue that drifts right by 1 px a frame; flows between any
    two frames are exact (the tool's motion on its pixels, the tissue's elsewhere)."""
    poses = [pose(0.0, 75.0, 10.0 + 9.0 * t) for t in range(T)]
    masks, _, _, _ = scene([poses], textured_flow=True)
    ys, xs = np.mgrid[0:H, 0:W]
    grid = np.stack([xs, ys], -1).reshape(-1, 2).astype(float)

    def pair_flow(i: int, j: int) -> np.ndarray:
        flow = np.zeros((H, W, 2), np.float32)
        flow[..., 0] = j - i
        step = poses[j] @ np.linalg.inv(poses[i])
        flow[masks[i]] = (apply(step, grid) - grid).reshape(H, W, 2)[masks[i]]
        return flow

    forward = np.stack([pair_flow(t, t + 1) for t in range(T - 1)])
    backward = np.stack([pair_flow(t + 1, t) for t in range(T - 1)])
    return poses, masks, forward, backward, pair_flow


@pytest.mark.parametrize("tissue", ["flow_chain", "mft"])
def test_tissue_under_a_passing_tool_stays_with_the_tissue(tissue):
    # The tool covers the tissue point at frame 3 only; its flow there points down with the
    # tool. Either tissue tracker, on tissue flow, keeps the point drifting right with the
    # tissue, hidden while covered, and the tool point goes with the tool.
    poses, masks, forward, backward, pair_flow = sweeping_scene()
    tissue_xy = np.array([[40.0, 35.0]])
    covered = np.array([masks[t, 35, 40 + t] for t in range(T)])
    assert covered[3] and covered.sum() == 1, "the scene must cover the point once"
    local = np.array([[-20.0, 1.0]])
    queries = Queries(t=[0, 0], xy=np.concatenate([tissue_xy, apply(poses[0], local)]))
    config = ToolChainConfig(tissue=tissue)
    motion = estimate_tool_motion(masks, forward, backward, config.motion)
    tracks = ToolChainTracker(config).track_with(queries, masks, forward, backward, motion,
                                                 pair_flow if tissue == "mft" else None)
    truth = tissue_xy + np.stack([np.arange(T), np.zeros(T)], axis=1)
    assert np.abs(tracks.xy[0, ~covered] - truth[~covered]).max() < 0.5
    assert tracks.occluded[0, covered].all() and not tracks.occluded[0, ~covered].any()
    tool_truth = np.stack([apply(p, local)[0] for p in poses])
    assert np.abs(tracks.xy[1] - tool_truth).max() < 2.0


def test_tissue_mft_without_its_flows_is_a_clear_error():
    poses, masks, forward, backward, _ = sweeping_scene()
    config = ToolChainConfig(tissue="mft")
    motion = estimate_tool_motion(masks, forward, backward, config.motion)
    with pytest.raises(ConfigError, match="pair_flow"):
        ToolChainTracker(config).track_with(Queries(t=[0], xy=[[40.0, 35.0]]), masks,
                                            forward, backward, motion)


def test_an_unknown_tissue_tracker_is_a_clear_error():
    with pytest.raises(ConfigError, match="tracker.tissue='raft'"):
        ToolChainTracker(ToolChainConfig(tissue="raft"))
    with pytest.raises(ConfigError, match="deltas"):  # MFT's options checked up front
        ToolChainTracker(ToolChainConfig(tissue="mft", mft=MFTConfig(deltas=[2, 4])))


def test_tissue_flow_replaces_the_flow_on_tools_by_the_tissue_around_them():
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 1.5  # tissue moves right
    tool = np.zeros((H, W), bool)
    tool[30:50, 40:70] = True
    flow[tool] = (20.0, -9.0)  # the tool's own, very different motion
    filled = tissue_flow(flow, tool, dilate_px=3, sigma=8.0)
    np.testing.assert_allclose(filled[tool], np.broadcast_to([1.5, 0.0], filled[tool].shape),
                               atol=1e-3)
    np.testing.assert_array_equal(filled[0, 0], flow[0, 0])


class TestToolChainContract(TrackerContract):
    components = {"flow": {"name": "dis"}, "matcher": {"name": "none"},
                  "mask": {"name": "files"}}

    def make_clip(self) -> Clip:
        clip = super().make_clip()
        masks = np.zeros(clip.frames.shape[:3], bool)
        for t in range(len(masks)):  # a block moving with the texture, as a tool would
            x = int(10 + self.shift[0] * t)
            masks[t, 10:22, x : x + 14] = True
        clip.masks = masks
        return clip

    def make_component(self):
        return ToolChainTracker(ToolChainConfig())


class TestToolChainMFTContract(TestToolChainContract):
    def make_component(self):
        return ToolChainTracker(ToolChainConfig(tissue="mft"))


def test_no_masks_is_a_clear_error():
    from tapkit.components.tracker import TrackInputs

    assert ToolChainTracker.uses == ("mask", "flow")
    inputs = TrackInputs(clip=None, components={"mask": None, "flow": None}, settings=None,
                         run_dir=None)  # what a run with mask=none hands the tracker
    with pytest.raises(ConfigError, match="mask=none"):
        ToolChainTracker(ToolChainConfig()).track(inputs, Queries(t=[0], xy=[[0.0, 0.0]]))


def test_a_point_on_an_articulating_part_follows_its_texture():
    """A textured block (a jaw) inside a still instrument shifts 0.5 px a frame: the
    instrument's motion says still, the point's own disc says where the jaw went."""
    import cv2

    num_frames, height, width = 7, 96, 160
    rng = np.random.default_rng(3)

    def blobs(shape):
        b = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 2.0)
        return (128 + 50 * (b - b.mean()) / b.std()).clip(0, 255).astype(np.uint8)

    band, block = blobs((24, width)), blobs((40, 40))
    frames = np.full((num_frames, height, width, 3), 90, np.uint8)
    for t in range(num_frames):
        frames[t, 36:60] = band[..., None]
        dy = 0.5 * t  # the jaw moves down inside the band, sub-pixel
        moved = cv2.warpAffine(block, np.float32([[1, 0, 0], [0, 1, dy]]), (40, 40))
        frames[t, 40:56, 100:116] = moved[10:26, 10:26, None]
    masks = np.zeros((num_frames, height, width), bool)
    masks[:, 36:60] = True
    forward = np.zeros((num_frames - 1, height, width, 2), np.float32)
    backward = forward.copy()
    queries = Queries(t=[0], xy=[[108.0, 47.0]])
    truth = np.array([108.0, 47.0 + 0.5 * (num_frames - 1)])
    ends = {}
    for refine in (False, True):
        config = ToolChainConfig(point_refine=refine)
        motion = estimate_tool_motion(masks, forward, backward, config.motion, frames)
        tracks = ToolChainTracker(config).track_with(queries, masks, forward, backward, motion,
                                                     frames=frames)
        ends[refine] = np.abs(tracks.xy[0, -1] - truth).max()
        assert not tracks.occluded[0].any()
    assert ends[False] > 2.5 and ends[True] < 0.5
