"""Working resolution: exact pixel-centre maps, resizing, and mapping every data type."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tapkit.data.resolution import WorkingResolution, parse_work_size
from tapkit.errors import DataError
from tapkit.types import Clip, GroundTruth, Queries, Tracks


class TestMapping:
    def test_pixel_centre_convention(self):
        res = WorkingResolution((640, 480), (320, 240))
        # The frame's outer edges map to each other; pixel centres do not go to centres.
        np.testing.assert_allclose(res.to_work(np.array([-0.5, -0.5])), [-0.5, -0.5])
        np.testing.assert_allclose(res.to_work(np.array([639.5, 479.5])), [319.5, 239.5])
        np.testing.assert_allclose(res.to_work(np.array([0.5, 1.5])), [0.0, 0.5])

    @settings(max_examples=50, deadline=None)
    @given(
        w_in=st.integers(1, 4000),
        h_in=st.integers(1, 4000),
        w=st.integers(1, 4000),
        h=st.integers(1, 4000),
        seed=st.integers(0, 1000),
    )
    def test_round_trip_exact(self, w_in, h_in, w, h, seed):
        res = WorkingResolution((w_in, h_in), (w, h))
        xy = np.random.default_rng(seed).uniform(-10, 4010, (20, 2))
        np.testing.assert_allclose(res.to_input(res.to_work(xy)), xy, atol=1e-5, rtol=0)

    def test_float32_round_trip_within_float32_precision(self):
        res = WorkingResolution((1920, 1080), (512, 288))
        xy = np.random.default_rng(0).uniform(0, 1900, (100, 2)).astype(np.float32)
        back = res.to_input(res.to_work(xy))
        assert back.dtype == np.float32
        np.testing.assert_allclose(back, xy, atol=5e-4, rtol=0)  # ~4 ulp at 2000

    def test_nan_stays_nan_and_identity_is_exact(self):
        res = WorkingResolution((10, 10), (20, 30))
        assert np.isnan(res.to_work(np.array([np.nan, 1.0]))[0])
        same = WorkingResolution((10, 10), (10, 10))
        xy = np.array([[1.25, 3.75]], np.float32)
        assert same.is_identity and np.array_equal(same.to_work(xy), xy)

    def test_parse_work_size(self):
        assert parse_work_size(None, (64, 48)) == (64, 48)
        assert parse_work_size([32, 24], (64, 48)) == (32, 24)
        assert parse_work_size([-1, 24], (64, 48)) == (32, 24)
        for bad in ([0, 10], [-1, -1], "big", [1, 2, 3]):
            with pytest.raises(DataError, match="resolution"):
                parse_work_size(bad, (64, 48))


def _clip(t=3, h=48, w=64):
    frames = np.random.default_rng(0).integers(0, 256, (t, h, w, 3), dtype=np.uint8)
    masks = np.zeros((t, h, w), bool)
    masks[:, 10:30, 20:40] = True
    xy = np.random.default_rng(1).uniform(0, 40, (4, t, 2)).astype(np.float32)
    xy[0, 1] = np.nan
    queries = Queries(t=[0, 1, 2, 0], xy=xy[:, 0] * 0 + 5, group=[1, 0, -1, 1])
    truth = GroundTruth(queries, Tracks(xy, np.zeros((4, t), bool)), np.ones((4, t), bool))
    return Clip("c", frames, masks=masks, queries=queries, truth=truth)


class TestClipResize:
    def test_down_and_up(self):
        clip = _clip()
        for size in [(32, 24), (128, 96), (40, 60)]:
            res = WorkingResolution.for_clip(clip, list(size))
            work = res.clip_to_work(clip)
            w, h = size
            assert work.frames.shape == (3, h, w, 3) and work.frames.dtype == np.uint8
            assert work.masks.shape == (3, h, w) and work.masks.dtype == bool
            np.testing.assert_allclose(work.queries.xy, res.to_work(clip.queries.xy))
            assert work.queries.group.tolist() == [1, 0, -1, 1]
            assert np.isnan(work.truth.tracks.xy[0, 1]).all()
            back = res.tracks_to_input(work.truth.tracks)
            np.testing.assert_allclose(back.xy, clip.truth.tracks.xy, atol=1e-4)
            assert clip.frames.shape == (3, 48, 64, 3)  # the input clip is untouched

    def test_mask_resize_is_centre_exact(self):
        # Halving a mask whose True block is aligned to 2x2 cells keeps the block exactly.
        clip = _clip()
        work = WorkingResolution.from_config([32, 24], clip).clip_to_work(clip)
        expected = np.zeros((24, 32), bool)
        expected[5:15, 10:20] = True
        np.testing.assert_array_equal(work.masks[0], expected)

    def test_area_downsampling_of_a_flat_frame(self):
        clip = _clip()
        clip.frames[:] = 77
        work = WorkingResolution.for_clip(clip, [16, 12]).clip_to_work(clip)
        assert (work.frames == 77).all()

    def test_identity_returns_the_clip(self):
        clip = _clip()
        assert WorkingResolution.for_clip(clip, None).clip_to_work(clip) is clip

    def test_wrong_input_size(self):
        res = WorkingResolution((10, 10), (5, 5))
        with pytest.raises(ValueError, match="not the input size"):
            res.resize_frames(np.zeros((1, 4, 4, 3), np.uint8))
