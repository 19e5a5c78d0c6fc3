"""Chaining: exact on a pure translation, direct flow kept where valid, stored separately."""

from __future__ import annotations

import numpy as np

from tapkit.data.grid import pixel_grid
from tapkit.preprocess import PreprocessConfig, preprocess
from tapkit.preprocess.warp import inside

VELOCITY = np.array([1.5, -0.5], np.float32)


def reachable(height, width, interval):
    """Pixels whose every intermediate position stays inside the frame."""
    grid = pixel_grid(height, width)
    ok = np.ones((height, width), bool)
    for k in range(1, interval + 1):
        ok &= inside(grid + k * VELOCITY, height, width)
    return ok


class TestChaining:
    def test_exact_flow_of_a_translation_from_adjacent_flows_only(self, clip, make_flow, tmp_path):
        config = PreprocessConfig(schedule="window", window_intervals=[1])
        flow = make_flow(clip.frames)
        supervision = preprocess(clip, flow, None, None, config, tmp_path, progress=False)
        assert all(abs(i - j) == 1 for i, j in flow.pairs)
        height, width = clip.frames.shape[1:3]
        for i, j in [(0, 7), (7, 0), (2, 6), (5, 1)]:
            pair = supervision.flow(i, j)
            assert pair.chained
            valid = pair.cycle_valid
            assert valid.any()
            np.testing.assert_allclose(
                pair.flow[valid],
                np.broadcast_to((j - i) * VELOCITY, (int(valid.sum()), 2)),
                atol=1e-4,
            )
            if i < j:
                # Forward chains lose the pixels that leave the frame, and a few more next to
                # them: a step needs all four bilinear neighbours of the adjacent flow valid.
                inside_all_the_way = reachable(height, width, j - i)
                assert not (valid & ~inside_all_the_way).any()
                assert valid.sum() > 0.9 * inside_all_the_way.sum()

    def test_chain_replaces_inconsistent_direct_flow(self, clip, make_flow, tmp_path):
        # Every pair gets direct flow, but beyond 1 frame it is 6 px off and fails the cycle
        # check; chaining must supply the exact flow there and leave the direct file alone.
        flow = make_flow(clip.frames, wrong_beyond=1)
        supervision = preprocess(
            clip, flow, None, None, PreprocessConfig(), tmp_path, progress=False
        )
        pair = supervision.flow(1, 6)
        assert pair.chained
        valid = pair.cycle_valid
        assert valid.mean() > 0.5
        np.testing.assert_allclose(
            pair.flow[valid], np.broadcast_to(5 * VELOCITY, (int(valid.sum()), 2)), atol=1e-4
        )
        # The direct flow on disk is still the supervisor's (6 px off), not overwritten.
        with np.load(supervision.cache_dir / "direct" / "00001_00006.npz") as data:
            direct = data["flow"]
        np.testing.assert_allclose(direct, np.broadcast_to(5 * VELOCITY + [6, 0], direct.shape))

    def test_chaining_off(self, clip, make_flow, tmp_path):
        flow = make_flow(clip.frames, wrong_beyond=1)
        config = PreprocessConfig(chain=False)
        supervision = preprocess(clip, flow, None, None, config, tmp_path, progress=False)
        pair = supervision.flow(1, 6)
        assert not pair.chained and pair.cycle_valid.mean() < 0.05
        assert not (supervision.cache_dir / "chain").exists()

    def test_rgb_check_stops_a_chain_through_a_colour_change(self, clip, make_flow, tmp_path):
        frames = clip.frames.copy()
        frames[4:, 20:30, 25:35] = [255, 0, 255]  # a patch that appears at frame 4
        clip.frames = frames
        config = PreprocessConfig(schedule="window", window_intervals=[1])
        # Flow ignores the patch (exact translation): only the RGB check can catch it.
        supervision = preprocess(
            clip, make_flow(frames), None, None, config, tmp_path, progress=False
        )
        valid = supervision.flow(0, 5).cycle_valid
        grid = pixel_grid(*frames.shape[1:3]) + 5 * VELOCITY
        # (one pixel inside the patch: at its edge the bilinear colour is a blend)
        lands_on_patch = (
            (grid[..., 0] >= 26)
            & (grid[..., 0] <= 33)
            & (grid[..., 1] >= 21)
            & (grid[..., 1] <= 28)
        )
        assert not valid[lands_on_patch].any()
