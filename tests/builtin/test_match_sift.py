"""SIFT matcher: the matcher contract, the local-motion check, precision on exact flow."""

from __future__ import annotations

import numpy as np

from tapkit.builtin.config import SIFTConfig
from tapkit.builtin.match_sift import SIFTMatcher, local_motion_consistent
from tapkit.testing import MatcherContract, textured_pair

DISTANT_PAIRS = [(0, 8), (8, 0), (2, 12), (12, 2), (0, 15), (15, 0), (4, 14), (14, 4)]


class TestSIFTContract(MatcherContract):
    def make_component(self):
        return SIFTMatcher(SIFTConfig())


def precision_within(matcher, scene, pairs, pixels: float = 3.0) -> tuple[float, int]:
    """Share of matches within ``pixels`` of the exact correspondence, over matches whose
    frame-i pixel stays visible in frame j; and how many were judged."""
    from tapkit.preprocess.warp import sample_points

    good = judged = 0
    for i, j in pairs:
        matches = matcher(scene.frames[i], scene.frames[j])
        truth, valid = scene.flow(i, j)
        col = np.clip(np.rint(matches.xy_i[:, 0]).astype(int), 0, truth.shape[1] - 1)
        row = np.clip(np.rint(matches.xy_i[:, 1]).astype(int), 0, truth.shape[0] - 1)
        visible = valid[row, col]
        expected = matches.xy_i + sample_points(truth, matches.xy_i)
        error = np.linalg.norm(expected - matches.xy_j, axis=1)
        good += int((error[visible] < pixels).sum())
        judged += int(visible.sum())
    return good / max(judged, 1), judged


class TestSIFTMatcher:
    def test_precision_on_distant_pairs(self, scene):
        # measured 0.994 within 3 px (2,942 matches judged, about 370 per pair) on 2026-12-13:
        # seed-0 scene 256x256, pairs 8-15 frames apart, default config. Without the local
        # check it was 0.982, without mutual NN too 0.970.
        precision, judged = precision_within(SIFTMatcher(SIFTConfig()), scene, DISTANT_PAIRS)
        assert judged > 1000
        assert precision > 0.97

    def test_local_check_improves_precision(self, scene):
        with_check, _ = precision_within(SIFTMatcher(SIFTConfig()), scene, DISTANT_PAIRS[:4])
        without, _ = precision_within(
            SIFTMatcher(SIFTConfig(local_consistency=False, mutual=False)),
            scene,
            DISTANT_PAIRS[:4],
        )
        assert with_check >= without

    def test_scores_are_one_minus_ratio(self):
        a, b, _ = textured_pair(96, 128)
        matches = SIFTMatcher(SIFTConfig(ratio=0.8))(a, b)
        assert len(matches) > 0
        assert (matches.score > 0.2 - 1e-6).all() and (matches.score <= 1).all()

    def test_describe_names_the_options(self):
        info = SIFTMatcher(SIFTConfig()).describe()
        assert info["name"] == "sift" and info["ratio"] == 0.8


class TestLocalMotionConsistency:
    def test_drops_the_outlier_of_a_smooth_field(self):
        rng = np.random.default_rng(0)
        xy_i = rng.uniform(0, 100, (40, 2)).astype(np.float32)
        xy_j = xy_i + np.array([5.0, -3.0], np.float32) + 0.02 * xy_i  # smooth deformation
        xy_j[7] += np.array([30.0, 0.0], np.float32)
        keep = local_motion_consistent(xy_i, xy_j, neighbours=8, max_deviation=12.0)
        assert not keep[7] and keep.sum() == 39

    def test_too_few_matches_are_kept(self):
        xy = np.zeros((2, 2), np.float32)
        assert local_motion_consistent(xy, xy + 100, 8, 1.0).all()

    def test_two_independent_motions_survive(self):
        # A tool moving against the tissue: each cluster agrees with its own neighbours.
        rng = np.random.default_rng(1)
        tissue = rng.uniform(0, 50, (30, 2))
        tool = rng.uniform(70, 100, (30, 2))
        xy_i = np.concatenate([tissue, tool]).astype(np.float32)
        xy_j = np.concatenate([tissue + 1.0, tool + 25.0]).astype(np.float32)
        assert local_motion_consistent(xy_i, xy_j, 8, 12.0).all()


class TestFeatureCache:
    def test_each_frame_is_detected_once_and_matches_are_unchanged(self, monkeypatch):
        a, b, _ = textured_pair(96, 128, shift=(5.0, 3.0))
        c, _, _ = textured_pair(96, 128, shift=(2.0, 1.0), seed=3)
        fresh = [SIFTMatcher(SIFTConfig())(x, y) for x, y in ((a, b), (a, c), (b, c))]
        matcher = SIFTMatcher(SIFTConfig())
        calls = []
        original = matcher._sift.detectAndCompute
        monkeypatch.setattr(matcher, "_sift", type("Counting", (), {
            "detectAndCompute": lambda self, *args: calls.append(1) or original(*args)})())
        cached = [matcher(x, y) for x, y in ((a, b), (a, c), (b, c))]
        assert len(calls) == 3  # three frames, not six detections
        for one, two in zip(fresh, cached):
            np.testing.assert_array_equal(one.xy_i, two.xy_i)
            np.testing.assert_array_equal(one.xy_j, two.xy_j)
            np.testing.assert_array_equal(one.score, two.score)

    def test_a_changed_frame_is_detected_again(self):
        a, b, _ = textured_pair(96, 128, shift=(5.0, 3.0))
        matcher = SIFTMatcher(SIFTConfig())
        matcher(a, b)
        edited = a.copy()
        edited[:48] = 255 - edited[:48]
        assert len(matcher._features) == 2
        matcher(edited, b)
        assert len(matcher._features) == 3
