"""Drift correction by the instrument's texture (tapkit.tools.appearance) on built scenes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tapkit.errors import DataError
from tapkit.tools import appearance
from tapkit.tools import similarity as sim
from tapkit.tools.config import ToolMotionConfig
from tapkit.tools.motion import estimate_tool_motion
from tapkit.tools.parts import carry_with_parts

H, W = 96, 160
BAND = slice(36, 60)  # the "shaft": rows of a band that crosses the whole frame


def texture(width: int, seed: int = 0) -> np.ndarray:
    """uint8 [H, width]: blobs of grey, a textured instrument."""
    rng = np.random.default_rng(seed)
    blobs = cv2.GaussianBlur(rng.random((H, width)).astype(np.float32), (0, 0), 2.0)
    blobs = (blobs - blobs.mean()) / blobs.std()
    return (128 + 50 * blobs).clip(0, 255).astype(np.uint8)


def sliding_band(num_frames: int, speed: float, flow_gain: float):
    """A textured band sliding along itself (x) at ``speed`` px a frame over a flat tissue.

    Its outline is the frame's border at both ends and two horizontal edges, so the
    silhouette cannot see the slide; the flow inside it says ``flow_gain`` times the truth,
    as a smoothed flow underestimates a plain shaft's motion.

    Returns:
        frames uint8 [T, H, W, 3], masks bool [T, H, W], forward / backward flows
        float32 [T-1, H, W, 2] and the true x offset of every frame [T].
    """
    wide = texture(W + int(speed * num_frames) + 8)
    offsets = speed * np.arange(num_frames)
    frames = np.full((num_frames, H, W, 3), 90, np.uint8)
    for t, dx in enumerate(offsets):
        # Content at x in frame 0 is at x + dx in frame t: sample the wide strip at x - dx.
        shift = np.float32([[1, 0, -(speed * num_frames) + dx]])
        moved = cv2.warpAffine(wide, np.vstack([shift, [[0, 1, 0]]]).astype(np.float32),
                               (W, H), flags=cv2.INTER_LINEAR)
        frames[t, BAND] = moved[BAND, :, None]
    masks = np.zeros((num_frames, H, W), bool)
    masks[:, BAND] = True
    forward = np.zeros((num_frames - 1, H, W, 2), np.float32)
    forward[:, BAND, :, 0] = flow_gain * speed
    backward = -forward
    return frames, masks, forward, backward, offsets


class TestAlign:
    def test_recovers_a_slide_the_start_misses(self):
        frames, masks, *_ = sliding_band(2, 4.0, 1.0)
        first, second = appearance.prepare(frames[0]), appearance.prepare(frames[1])
        tpl = appearance.template(first, 0, masks[0], 2, 1e-3, 1500)
        assert tpl is not None and len(tpl.points) >= 100
        found, before, after, used = appearance.align(np.eye(3), tpl, second, masks[1], 10, 3)
        probe = np.array([[40.0, 48.0], [120.0, 48.0]])
        np.testing.assert_allclose(sim.apply(found, probe) - probe, [[4, 0], [4, 0]], atol=0.1)
        assert after > 0.99 > before and used > 0.8 * len(tpl.points)

    def test_a_plain_instrument_has_no_template(self):
        frame = appearance.prepare(np.full((H, W, 3), 128, np.uint8))
        mask = np.zeros((H, W), bool)
        mask[BAND] = True
        assert appearance.template(frame, 0, mask, 2, 1e-3, 1500) is None

    def test_zncc_ignores_gain_and_offset(self):
        a = np.random.default_rng(1).random(200)
        assert appearance.zncc(a, 0.5 * a + 0.2) == pytest.approx(1.0)
        assert appearance.zncc(a, np.ones(200)) == 0.0


class TestDriftCorrection:
    def test_the_slide_the_flow_underestimates_does_not_accumulate(self):
        frames, masks, forward, backward, offsets = sliding_band(30, 2.0, 0.9)
        probe = np.array([[80.0, 48.0]])
        truth = probe[0, 0] + offsets[-1]
        plain = estimate_tool_motion(masks, forward, backward, ToolMotionConfig())
        corrected = estimate_tool_motion(masks, forward, backward, ToolMotionConfig(), frames)
        drift = abs(sim.apply(plain.transforms[1][-1], probe)[0, 0] - truth)
        left = abs(sim.apply(corrected.transforms[1][-1], probe)[0, 0] - truth)
        assert drift > 5.0, "the scene should drift without the correction"
        assert left < 0.5
        # The flow's own steps are kept for the parts' residual flow.
        np.testing.assert_allclose(corrected.steps[1][1:, 0, 2], 0.9 * 2.0, atol=1e-6)

    def test_parts_keep_the_correction(self):
        frames, masks, forward, backward, offsets = sliding_band(30, 2.0, 0.9)
        config = ToolMotionConfig(parts=True, part_max_step_px=3.0)
        motion = estimate_tool_motion(masks, forward, backward, config, frames)
        carried, present = carry_with_parts(motion, 1, 0, np.array([[80.0, 48.0]]), forward,
                                            backward, config)
        assert present.all()
        # Measured against the flow's own step the part has no residual: the correction stands.
        assert abs(carried[0, -1, 0] - (80.0 + offsets[-1])) < 0.5

    def test_no_correction_where_it_is_switched_off(self):
        frames, masks, forward, backward, _ = sliding_band(10, 2.0, 0.9)
        off = estimate_tool_motion(masks, forward, backward, ToolMotionConfig(photometric=False),
                                   frames)
        assert off.transforms[1][-1, 0, 2] == pytest.approx(9 * 0.9 * 2.0)

    def test_frames_of_another_size_are_refused(self):
        frames, masks, forward, backward, _ = sliding_band(4, 2.0, 1.0)
        with pytest.raises(DataError, match="frames"):
            estimate_tool_motion(masks, forward, backward, ToolMotionConfig(), frames[:, :50])


class TestPointRefinement:
    def test_a_disc_is_found_where_its_part_moved(self):
        frames, masks, *_ = sliding_band(2, 1.5, 1.0)
        first, second = appearance.prepare(frames[0]), appearance.prepare(frames[1])
        xy = np.array([[60.0, 47.0], [100.0, 50.0]])
        offsets, values, on = appearance.point_templates(first, xy, masks[0], 5)
        assert on.all()
        refined, match = appearance.refine_points(second, xy, np.repeat(np.eye(2)[None], 2, 0),
                                                  offsets, values, on, masks[1], 10)
        np.testing.assert_allclose(refined, xy + [1.5, 0.0], atol=0.1)
        assert (match > 0.98).all()

    def test_a_disc_off_the_instrument_is_not_compared(self):
        frames, masks, *_ = sliding_band(2, 1.0, 1.0)
        first, second = appearance.prepare(frames[0]), appearance.prepare(frames[1])
        xy = np.array([[60.0, 47.0]])
        offsets, values, on = appearance.point_templates(first, xy, masks[0], 5)
        nowhere = np.zeros_like(masks[1])
        refined, match = appearance.refine_points(second, xy, np.eye(2)[None], offsets, values,
                                                  on, nowhere, 10)
        np.testing.assert_allclose(refined, xy)
        assert match[0] == 0.0
