"""The whole stage with a real supervisor (DIS) on a synthetic scene with exact flow."""

from __future__ import annotations

import numpy as np
import pytest

from tapkit import synthetic
from tapkit.builtin.config import DISConfig
from tapkit.builtin.flow_opencv import DISFlow
from tapkit.preprocess import PreprocessConfig, preprocess
from tapkit.types import Clip


@pytest.fixture(scope="module")
def scene():
    return synthetic.generate_scene(
        synthetic.SceneConfig(seed=1, num_frames=8, width=160, height=128)
    )


def accuracy(supervision, scene):
    """(share of cycle-valid visible pixels within 3 px of the true flow, the same share for
    rejected pixels, the share of truly visible pixels marked cycle-valid)."""
    counts = np.zeros(6)
    for i, j in supervision.flow_pairs():
        pair = supervision.flow(i, j)
        truth, visible = scene.flow(i, j)
        close = np.hypot(*(pair.flow - truth).transpose(2, 0, 1)) < 3
        kept = pair.cycle_valid & visible
        rejected = ~pair.valid & visible
        counts += [
            (kept & close).sum(),
            kept.sum(),
            (rejected & close).sum(),
            rejected.sum(),
            kept.sum(),
            visible.sum(),
        ]
    return counts[0] / counts[1], counts[2] / counts[3], counts[4] / counts[5]


class TestDISOnASyntheticScene:
    def test_cycle_check_separates_good_from_bad_flow(self, scene, tmp_path):
        clip = Clip("scene", scene.frames)
        config = PreprocessConfig(chain=False)
        supervision = preprocess(
            clip, DISFlow(DISConfig()), None, None, config, tmp_path, progress=False
        )
        kept, rejected, coverage = accuracy(supervision, scene)
        # measured on 2026-12-13 (seed-1 scene, 8 frames 160x128, all 56 pairs, DIS medium):
        # 0.980 of kept pixels within 3 px, 0.735 of rejected ones, coverage 0.982.
        assert kept > 0.96 and rejected < 0.85 and coverage > 0.95

    def test_chaining_adds_coverage_without_losing_accuracy(self, scene, tmp_path):
        clip = Clip("scene", scene.frames)
        direct = preprocess(
            clip,
            DISFlow(DISConfig()),
            None,
            None,
            PreprocessConfig(chain=False),
            tmp_path,
            progress=False,
        )
        chained = preprocess(
            clip, DISFlow(DISConfig()), None, None, PreprocessConfig(), tmp_path, progress=False
        )
        kept_direct, _, coverage_direct = accuracy(direct, scene)
        kept_chained, _, coverage_chained = accuracy(chained, scene)
        # measured on 2026-12-13: coverage 0.982 -> 0.987, kept within 3 px 0.980 -> 0.978.
        assert coverage_chained > coverage_direct
        assert kept_chained > kept_direct - 0.01
