"""Forward-backward cycle check, occluded-but-reliable rule and the appearance check."""

from __future__ import annotations

import numpy as np

from tapkit.preprocess.config import PreprocessConfig
from tapkit.preprocess.cycle import appearance_consistent, cycle_check

H, W = 12, 40


def occluder_pair():
    """Background moving +2 px in x; an occluder (columns 10-19 in frame i) moving +10 px.

    In frame j the occluder covers columns 20-29, hiding the background pixels of frame i
    at columns 20-27 (their targets 22-29). Those fail the first cycle (2 - 10 = -8 px) but
    pass the second (landing at column p - 8 inside the occluder, which maps back to p + 2).
    """
    forward = np.zeros((H, W, 2), np.float32)
    forward[..., 0] = 2.0
    forward[:, 10:20, 0] = 10.0
    backward = np.zeros((H, W, 2), np.float32)
    backward[..., 0] = -2.0
    backward[:, 20:30, 0] = -10.0
    return forward, backward


def columns(mask):
    """The columns where every row of ``mask`` is True (the cases are constant along y)."""
    assert (mask == mask[:1]).all()
    return np.flatnonzero(mask[0]).tolist()


class TestCycleCheck:
    def test_inconsistent_region_and_frame_exit(self):
        forward, backward = occluder_pair()
        valid, _ = cycle_check(forward, backward, 3, PreprocessConfig())
        expected = [x for x in range(W) if not (20 <= x <= 27) and x + 2 <= W - 1]
        assert columns(valid) == expected

    def test_occluded_but_reliable_for_short_intervals(self):
        forward, backward = occluder_pair()
        valid, occluded = cycle_check(forward, backward, 1, PreprocessConfig())
        assert columns(occluded) == list(range(20, 28))
        assert not (valid & occluded).any()

    def test_no_occluded_rule_from_interval_three(self):
        forward, backward = occluder_pair()
        config = PreprocessConfig()
        assert cycle_check(forward, backward, 2, config)[1].any()
        assert not cycle_check(forward, backward, 3, config)[1].any()

    def test_threshold(self):
        forward = np.zeros((H, W, 2), np.float32)
        backward = np.zeros((H, W, 2), np.float32)
        backward[..., 1] = 2.9  # 2.9 px round-trip error: under 3 px
        assert cycle_check(forward, backward, 5, PreprocessConfig())[0].all()
        assert not cycle_check(forward, backward, 5, PreprocessConfig(cycle_threshold=2.5))[0].any()


class TestAppearanceCheck:
    def textured(self, seed=0):
        rng = np.random.default_rng(seed)
        return rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)

    def test_right_flow_passes_and_wrong_flow_fails(self):
        frame_i = self.textured()
        frame_j = np.roll(frame_i, 3, axis=1)  # content moves +3 px in x
        right = np.zeros((32, 48, 2), np.float32)
        right[..., 0] = 3.0
        config = PreprocessConfig(appearance_check=True)
        ok = appearance_consistent(frame_i, frame_j, right, config)
        assert ok[5:-5, 5:-8].all()
        wrong = np.zeros_like(right)
        wrong[..., 0] = -4.0
        assert appearance_consistent(frame_i, frame_j, wrong, config)[5:-5, 8:-5].mean() < 0.1

    def test_flat_regions_compare_colour(self):
        frame_i = np.full((32, 48, 3), 120, np.uint8)
        same = appearance_consistent(
            frame_i, frame_i, np.zeros((32, 48, 2), np.float32), PreprocessConfig()
        )
        other = appearance_consistent(
            frame_i,
            np.full_like(frame_i, 200),
            np.zeros((32, 48, 2), np.float32),
            PreprocessConfig(),
        )
        assert same.all() and not other.any()

    def test_applies_only_from_its_interval(self):
        frame_i = self.textured()
        frame_j = self.textured(seed=1)  # unrelated content: appearance fails everywhere
        zero = np.zeros((32, 48, 2), np.float32)
        config = PreprocessConfig(appearance_check=True, appearance_min_interval=3)
        near, _ = cycle_check(zero, zero, 2, config, frame_i, frame_j)
        far, _ = cycle_check(zero, zero, 3, config, frame_i, frame_j)
        assert near.all() and far.mean() < 0.1
