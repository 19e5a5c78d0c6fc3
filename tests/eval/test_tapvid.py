"""Hand-computed cases for every rule of the official TAP-Vid metric and query samplers."""

from __future__ import annotations

import doctest
import inspect
import warnings

import numpy as np
import pytest

from tapkit.eval import tapvid
from tapkit.eval.tapvid import (
    METRIC_NAMES,
    compute_tapvid_metrics,
    compute_tapvid_metrics_masked,
    evaluation_points_for_queries,
    sample_queries_first,
    sample_queries_strided,
)


def one_track(gt_xy, pred_xy, query_t, gt_occ=None, pred_occ=None, mode="first", **kwargs):
    """Metrics of a single video with a single track, given per-frame lists."""
    gt = np.asarray(gt_xy, dtype=np.float64)[None, None]
    pred = np.asarray(pred_xy, dtype=np.float64)[None, None]
    num_frames = gt.shape[2]
    gt_occ = np.zeros(num_frames, bool) if gt_occ is None else np.asarray(gt_occ, bool)
    pred_occ = np.zeros(num_frames, bool) if pred_occ is None else np.asarray(pred_occ, bool)
    query = np.array([[[query_t, 0.0, 0.0]]])
    metrics = compute_tapvid_metrics(
        query, gt_occ[None, None], gt, pred_occ[None, None], pred, mode, **kwargs
    )
    return {name: float(value[0]) for name, value in metrics.items()}


class TestEvaluationPoints:
    def test_first_scores_only_frames_after_the_query(self):
        mask = evaluation_points_for_queries(np.array([[[2.0, 0, 0]]]), 5, "first")
        assert mask[0, 0].tolist() == [False, False, False, True, True]

    def test_strided_scores_every_frame_but_the_query(self):
        mask = evaluation_points_for_queries(np.array([[[2.0, 0, 0]]]), 5, "strided")
        assert mask[0, 0].tolist() == [True, True, False, True, True]

    def test_query_frame_is_rounded_half_to_even(self):
        q = np.array([[[1.4, 0, 0], [1.5, 0, 0], [2.5, 0, 0], [2.6, 0, 0]]])
        mask = evaluation_points_for_queries(q, 5, "strided")
        assert np.argmin(mask[0], axis=1).tolist() == [1, 2, 2, 3]

    def test_negative_query_frame_wraps_like_numpy_indexing(self):
        # The official code indexes a T x T table with the frame, so -1 means the last frame.
        mask = evaluation_points_for_queries(np.array([[[-1.0, 0, 0]]]), 4, "strided")
        assert mask[0, 0].tolist() == [True, True, True, False]

    def test_query_frame_past_the_end_raises(self):
        with pytest.raises(IndexError):
            evaluation_points_for_queries(np.array([[[4.0, 0, 0]]]), 4, "first")

    def test_unknown_mode_raises(self):
        with pytest.raises(ValueError, match="Unknown query mode"):
            evaluation_points_for_queries(np.zeros((1, 1, 3)), 4, "last")


class TestThresholds:
    def test_exactly_at_threshold_is_not_within(self):
        # Frame 1 is 1 px off, frame 2 is 2 px off: strict '<' on the squared distance.
        m = one_track([[0, 0]] * 3, [[0, 0], [1, 0], [0, 2]], query_t=0)
        assert m["pts_within_1"] == 0.0
        assert m["pts_within_2"] == 0.5
        assert m["pts_within_4"] == 1.0

    def test_just_inside_threshold_is_within(self):
        m = one_track([[0, 0]] * 2, [[0, 0], [0.6, 0.79]], query_t=0)  # 0.36 + 0.6241 < 1
        assert m["pts_within_1"] == 1.0

    def test_distance_is_euclidean_over_x_and_y(self):
        m = one_track([[0, 0]] * 2, [[0, 0], [3, 4]], query_t=0)  # 5 px
        assert [m[f"pts_within_{t}"] for t in (1, 2, 4, 8, 16)] == [0, 0, 0, 1, 1]

    def test_float32_inputs_are_compared_in_float32(self):
        # dx^2 + dy^2 is exactly 1.0 in float32 but 0.99999996 in float64: the official
        # expression runs in the inputs' dtype, so the float32 entry is NOT within 1 px.
        d = np.array([0.6369617, 0.7708954], dtype=np.float32)
        gt = np.zeros((1, 1, 2, 2), dtype=np.float32)
        pred = np.stack([np.zeros(2, np.float32), d])[None, None]
        occ = np.zeros((1, 1, 2), dtype=bool)
        q = np.zeros((1, 1, 3))
        m32 = compute_tapvid_metrics(q, occ, gt, occ, pred, "first")
        m64 = compute_tapvid_metrics(
            q, occ, gt.astype(np.float64), occ, pred.astype(np.float64), "first"
        )
        assert m32["pts_within_1"][0] == 0.0
        assert m64["pts_within_1"][0] == 1.0


class TestWhichFramesCount:
    def test_query_frame_is_never_scored(self):
        gt = [[5, 5]] * 4
        pred = [[5, 5], [5, 5], [99, 99], [5, 5]]  # only the query frame (2) is wrong
        pred_occ = [False, False, True, False]  # ... and wrongly occluded there
        for mode in ("first", "strided"):
            m = one_track(gt, pred, query_t=2, pred_occ=pred_occ, mode=mode)
            assert m["average_jaccard"] == 1.0
            assert m["occlusion_accuracy"] == 1.0

    def test_first_ignores_frames_before_the_query_strided_scores_them(self):
        gt = [[5, 5]] * 5
        pred = [[50, 50], [50, 50], [5, 5], [5, 5], [5, 5]]  # wrong before the query (2)
        first = one_track(gt, pred, query_t=2, mode="first")
        strided = one_track(gt, pred, query_t=2, mode="strided")
        assert first["pts_within_16"] == 1.0  # frames 3, 4
        assert strided["pts_within_16"] == 0.5  # frames 0, 1, 3, 4
        # Jaccard: TP 2 over (4 visible + 2 far-but-predicted-visible false positives).
        assert strided["jaccard_16"] == pytest.approx(2 / 6)

    def test_no_evaluated_frame_gives_nan_with_a_warning(self):
        # 'first' with the query on the last frame leaves nothing to score: 0 / 0.
        with pytest.warns(RuntimeWarning):
            m = one_track([[0, 0]] * 3, [[0, 0]] * 3, query_t=2, mode="first")
        assert all(np.isnan(m[name]) for name in METRIC_NAMES)


class TestPooling:
    def test_counts_are_pooled_per_video_not_averaged_per_point(self):
        # Both queried at frame 0 of 5, so frames 1-4 count. Point A: visible in all four, always
        # correct. Point B: occluded in frames 1-3, visible in frame 4, always 100 px off.
        num_frames = 5
        gt = np.zeros((1, 2, num_frames, 2))
        pred = gt.copy()
        pred[0, 1] = 100.0
        gt_occ = np.zeros((1, 2, num_frames), bool)
        gt_occ[0, 1, 1:4] = True
        pred_occ = gt_occ.copy()
        q = np.zeros((1, 2, 3))
        m = compute_tapvid_metrics(q, gt_occ, gt, pred_occ, pred, "first")
        assert m["pts_within_1"][0] == pytest.approx(4 / 5)  # per-point mean would be 0.5
        # OA: 8 evaluated entries, all agree (B's prediction is wrong in position only).
        assert m["occlusion_accuracy"][0] == 1.0
        # Jaccard: TP 4 / (5 visible + 1 FP at B frame 4).
        assert m["jaccard_1"][0] == pytest.approx(4 / 6)

        trackwise = compute_tapvid_metrics(q, gt_occ, gt, pred_occ, pred, "first", True)
        assert trackwise["pts_within_1"].shape == (1, 2)
        assert trackwise["pts_within_1"][0].tolist() == [1.0, 0.0]
        assert trackwise["average_jaccard"].shape == (1, 2)

    def test_videos_of_a_batch_are_scored_separately(self):
        gt = np.zeros((2, 1, 3, 2))
        pred = gt.copy()
        pred[1] = 10.0
        occ = np.zeros((2, 1, 3), bool)
        m = compute_tapvid_metrics(np.zeros((2, 1, 3)), occ, gt, occ, pred, "first")
        assert m["pts_within_1"].tolist() == [1.0, 0.0]
        assert m["pts_within_16"].tolist() == [1.0, 1.0]


class TestOcclusionAndJaccard:
    def test_occlusion_accuracy_counts_agreements_over_evaluated_entries(self):
        gt_occ = [False, True, True, False, False]
        pred_occ = [True, True, False, False, True]  # frame 0 is the query
        m = one_track([[0, 0]] * 5, [[0, 0]] * 5, 0, gt_occ=gt_occ, pred_occ=pred_occ)
        assert m["occlusion_accuracy"] == pytest.approx(2 / 4)  # frames 1 and 3 agree

    def test_false_positive_from_predicted_visible_where_gt_occluded(self):
        # Frame 2: gt occluded, predicted visible -> FP even though the position matches.
        m = one_track([[0, 0]] * 3, [[0, 0]] * 3, 0, gt_occ=[False, False, True])
        assert m["pts_within_1"] == 1.0  # position-only metric ignores the occluded frame
        assert m["jaccard_1"] == pytest.approx(1 / 2)  # TP 1 / (1 visible + 1 FP)

    def test_false_positive_from_predicted_visible_but_too_far(self):
        m = one_track([[0, 0]] * 3, [[0, 0], [0, 0], [3, 0]], 0)
        assert m["jaccard_1"] == pytest.approx(1 / 3)  # TP 1 / (2 visible + 1 FP)
        assert m["jaccard_4"] == 1.0

    def test_predicted_occluded_where_visible_is_a_miss_not_a_false_positive(self):
        m = one_track([[0, 0]] * 3, [[0, 0]] * 3, 0, pred_occ=[False, False, True])
        assert m["pts_within_1"] == 1.0  # ignores predicted occlusion
        assert m["jaccard_1"] == pytest.approx(1 / 2)  # TP 1 / (2 visible + 0 FP)

    def test_all_gt_occluded_gives_nan_position_metrics(self):
        gt_occ = [True, True, True]
        with pytest.warns(RuntimeWarning):
            hidden = one_track([[0, 0]] * 3, [[0, 0]] * 3, 0, gt_occ=gt_occ, pred_occ=gt_occ)
        assert np.isnan(hidden["pts_within_1"]) and np.isnan(hidden["jaccard_1"])  # 0/0
        assert np.isnan(hidden["average_jaccard"])  # nan propagates through the mean
        assert hidden["occlusion_accuracy"] == 1.0
        with pytest.warns(RuntimeWarning):
            seen = one_track([[0, 0]] * 3, [[0, 0]] * 3, 0, gt_occ=gt_occ)
        assert seen["jaccard_1"] == 0.0  # 0 / (0 + 2 false positives)
        assert np.isnan(seen["pts_within_1"])

    def test_averages_are_means_over_the_five_thresholds(self):
        m = one_track([[0, 0]] * 2, [[0, 0], [3, 0]], 0)
        assert m["average_pts_within_thresh"] == pytest.approx((0 + 0 + 1 + 1 + 1) / 5)
        assert m["average_jaccard"] == pytest.approx((0 + 0 + 1 + 1 + 1) / 5)


class TestOfficialInterface:
    def test_signature_is_the_official_one(self):
        params = inspect.signature(compute_tapvid_metrics).parameters
        assert list(params) == [
            "query_points",
            "gt_occluded",
            "gt_tracks",
            "pred_occluded",
            "pred_tracks",
            "query_mode",
            "get_trackwise_metrics",
        ]
        assert params["get_trackwise_metrics"].default is False
        assert list(inspect.signature(sample_queries_strided).parameters) == [
            "target_occluded",
            "target_points",
            "frames",
            "query_stride",
        ]
        assert inspect.signature(sample_queries_strided).parameters["query_stride"].default == 5
        assert list(inspect.signature(sample_queries_first).parameters) == [
            "target_occluded",
            "target_points",
            "frames",
        ]

    def test_outputs_keys_in_official_order_shapes_and_dtypes(self):
        rng = np.random.default_rng(0)
        gt = rng.uniform(0, 256, (3, 4, 6, 2))
        occ = rng.random((3, 4, 6)) < 0.3
        q = np.zeros((3, 4, 3))
        m = compute_tapvid_metrics(q, occ, gt, ~occ, gt + 1.5, "strided")
        assert list(m) == list(METRIC_NAMES)
        assert len(METRIC_NAMES) == 13
        for value in m.values():
            assert value.shape == (3,)
            assert value.dtype == np.float64

    def test_official_function_is_the_masked_core_with_the_official_mask(self):
        rng = np.random.default_rng(1)
        gt = rng.integers(0, 8, (2, 5, 7, 2)).astype(float)
        pred = gt + rng.choice([0.0, 1.0, 2.0, 5.0], gt.shape)
        gt_occ = rng.random((2, 5, 7)) < 0.3
        pred_occ = rng.random((2, 5, 7)) < 0.3
        q = rng.integers(0, 7, (2, 5, 1)) * np.ones((1, 1, 3))
        for mode in ("first", "strided"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                official = compute_tapvid_metrics(q, gt_occ, gt, pred_occ, pred, mode)
                mask = evaluation_points_for_queries(q, 7, mode)
                core = compute_tapvid_metrics_masked(gt_occ, gt, pred_occ, pred, mask)
            for name in METRIC_NAMES:
                np.testing.assert_array_equal(official[name], core[name])

    def test_masked_core_ignores_excluded_entries_entirely(self):
        gt = np.zeros((1, 1, 4, 2))
        pred = gt.copy()
        gt[0, 0, 2] = np.nan  # an unlabelled entry
        pred[0, 0, 2] = 50.0
        occ = np.zeros((1, 1, 4), bool)
        mask = np.array([[[False, True, False, True]]])
        m = compute_tapvid_metrics_masked(occ, gt, occ, pred, mask)
        assert all(m[name][0] == 1.0 for name in METRIC_NAMES)

    def test_doctests_pass(self):
        result = doctest.testmod(tapvid, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0 and result.failed == 0


class TestSampleQueriesFirst:
    def test_queries_at_the_first_visible_frame_dropping_never_visible_tracks(self):
        occ = np.array([[True, True, False, False], [True] * 4, [False, True, True, True]])
        pts = np.arange(24, dtype=np.float32).reshape(3, 4, 2)
        frames = np.zeros((4, 2, 3, 3), np.uint8)
        out = sample_queries_first(occ, pts, frames)
        assert set(out) == {"video", "query_points", "target_points", "occluded"}
        np.testing.assert_array_equal(out["query_points"][0], [[2, 5, 4], [0, 17, 16]])
        np.testing.assert_array_equal(out["target_points"][0], pts[[0, 2]])
        np.testing.assert_array_equal(out["occluded"][0], occ[[0, 2]])
        assert out["video"].shape == (1, 4, 2, 3, 3)
        assert out["query_points"].dtype == np.float64

    def test_points_are_not_rescaled(self):
        # Normalised input stays normalised: the official readers scale by (W, H) before.
        occ = np.zeros((1, 2), bool)
        pts = np.array([[[0.25, 0.75], [0.5, 0.5]]])
        out = sample_queries_first(occ, pts, np.zeros((2, 8, 8, 3)))
        np.testing.assert_array_equal(out["query_points"][0], [[0.0, 0.75, 0.25]])

    def test_no_visible_track_raises(self):
        with pytest.raises(ValueError, match="no track is visible"):
            sample_queries_first(np.ones((2, 3), bool), np.zeros((2, 3, 2)), np.zeros((3, 1, 1, 3)))


class TestSampleQueriesStrided:
    def test_one_query_per_visible_track_per_stride_frame(self):
        num_frames = 11
        occ = np.zeros((2, num_frames), bool)
        occ[0, 5] = True  # track 0 not visible at the second stride frame
        occ[1, 0] = True
        pts = np.random.default_rng(0).uniform(0, 1, (2, num_frames, 2))
        out = sample_queries_strided(occ, pts, np.zeros((num_frames, 1, 1, 3)))
        # default stride 5: frames 0, 5, 10 -> (0: track 0), (5: track 1), (10: tracks 0, 1)
        assert out["trackgroup"].tolist() == [[0, 1, 0, 1]]
        assert out["query_points"][0, :, 0].tolist() == [0, 5, 10, 10]
        np.testing.assert_array_equal(out["query_points"][0, 1], [5, pts[1, 5, 1], pts[1, 5, 0]])
        np.testing.assert_array_equal(out["target_points"][0], pts[[0, 1, 0, 1]])
        np.testing.assert_array_equal(out["occluded"][0], occ[[0, 1, 0, 1]])
        assert out["query_points"].dtype == np.float64

    def test_no_query_gives_empty_arrays(self):
        out = sample_queries_strided(
            np.ones((3, 4), bool), np.zeros((3, 4, 2)), np.zeros((4, 1, 1, 3)), query_stride=2
        )
        assert out["query_points"].shape == (1, 0, 3)
        assert out["target_points"].shape == (1, 0, 4, 2)
        assert out["trackgroup"].shape == (1, 0)
