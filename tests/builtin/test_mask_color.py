"""ColorMasks: the mask contract and measured IoU on synthetic scenes and a real frame."""

from __future__ import annotations

import numpy as np

from tapkit.builtin.config import ColorMasksConfig
from tapkit.builtin.mask_color import ColorMasks, segment_frame, temporal_majority
from tapkit.testing import MaskContract
from tapkit.types import Clip


def iou(predicted: np.ndarray, truth: np.ndarray) -> float:
    union = np.count_nonzero(predicted | truth)
    return np.count_nonzero(predicted & truth) / union if union else 1.0


class TestColorMasksContract(MaskContract):
    def make_component(self):
        return ColorMasks(ColorMasksConfig())


class TestColorMasks:
    def test_iou_on_a_synthetic_scene(self, scene):
        # measured IoU 0.935 on 2026-12-13 (seed-0 scene, 16 frames 256x256, defaults); over
        # seeds 0-3 at 24 frames the mean was 0.946, held-out seeds 4-5 0.935-0.940, a
        # "hard" scene (smoke, fast tools) 0.941.
        masks = ColorMasks(ColorMasksConfig())(Clip("scene", scene.frames))
        assert iou(masks, scene.tool_masks) > 0.90

    def test_iou_on_the_real_surgery_frame(self, surgery_frame):
        # measured IoU 0.869 on 2026-12-13 against the union of both instruments' part masks
        # (1920x1080 da Vinci frame, defaults, segmented at work_width 640).
        frame, tool = surgery_frame
        assert iou(segment_frame(frame, ColorMasksConfig()), tool) > 0.84

    def test_grey_metal_on_red_tissue(self):
        frame = np.zeros((64, 96, 3), np.uint8)
        frame[:] = (180, 50, 50)  # red tissue
        frame[20:44, 10:80] = (150, 150, 155)  # grey shaft
        mask = segment_frame(frame, ColorMasksConfig(work_width=0))
        truth = np.zeros((64, 96), bool)
        truth[20:44, 10:80] = True
        assert iou(mask, truth) > 0.95

    def test_small_specular_spots_are_removed(self):
        frame = np.full((64, 96, 3), (180, 50, 50), np.uint8)
        frame[30:33, 40:43] = 255  # a tiny white highlight on tissue
        assert not segment_frame(frame, ColorMasksConfig(work_width=0)).any()

    def test_border_connected_option(self):
        frame = np.full((64, 96, 3), (180, 50, 50), np.uint8)
        frame[20:44, 30:60] = (150, 150, 150)  # a grey blob in the middle
        frame[0:12, 0:20] = (150, 150, 150)  # a shaft entering from the corner
        mask = segment_frame(frame, ColorMasksConfig(work_width=0, border_connected=True))
        assert mask[5, 5] and not mask[32, 45]

    def test_temporal_majority(self):
        masks = np.zeros((5, 2, 2), bool)
        masks[[0, 1, 3, 4]] = True  # frame 2 flickers off
        out = temporal_majority(masks, 3)
        assert out.all()
        assert temporal_majority(masks, 1) is masks
