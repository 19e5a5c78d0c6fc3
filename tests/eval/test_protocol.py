"""The scoring protocols: 256 rescale, out-of-view rules, the reference's OOB bug, sparse labels."""

from __future__ import annotations

import doctest
import json
from pathlib import Path

import numpy as np
import pytest

from tapkit.eval import entries as entries_module
from tapkit.eval import protocol as protocol_module
from tapkit.eval import rules as rules_module
from tapkit.eval.protocol import (
    OutOfBoundsRule,
    ScoreProtocol,
    protocol_for_query_mode,
    query_frame_index,
    scale_to_scored_frame,
    score_tracks,
    scoring_entries,
    temporal_coherence,
)
from tapkit.eval.tapvid import METRIC_NAMES, compute_tapvid_metrics

REAL_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


def static_track(num_frames, xy=(10.0, 10.0)):
    return np.tile(np.asarray(xy, dtype=np.float64), (1, num_frames, 1))


def no_occlusion(num_points, num_frames):
    return np.zeros((num_points, num_frames), dtype=bool)


def query_at(t, num_points=1):
    return np.tile([[float(t), 0.0, 0.0]], (num_points, 1))


class TestScaling:
    def test_scales_x_by_width_and_y_by_height(self):
        # In a 512x128 frame, 2 px in x is 1 px of the 256 frame, 1 px in y is 2 px.
        np.testing.assert_array_equal(scale_to_scored_frame([[2.0, 1.0]], (512, 128)), [[1, 2]])

    def test_thresholds_apply_after_scaling(self):
        gt = static_track(2)
        occ = no_occlusion(1, 2)
        off_in_x = gt.copy()
        off_in_x[0, 1, 0] += 2.0  # exactly 1 px in the 256 frame: not within 1 (strict)
        s = score_tracks(off_in_x, occ, gt, occ, query_at(0), (512, 128))["all"]
        assert (s["pts_within_1"], s["pts_within_2"]) == (0.0, 1.0)
        off_in_y = gt.copy()
        off_in_y[0, 1, 1] += 0.75  # 1.5 px in the 256 frame
        s = score_tracks(off_in_y, occ, gt, occ, query_at(0), (512, 128))["all"]
        assert (s["pts_within_1"], s["pts_within_2"]) == (0.0, 1.0)

    def test_half_size_frame_doubles_distances(self):
        gt = static_track(2)
        pred = gt.copy()
        pred[0, 1, 0] += 0.75  # 1.5 px in the 256 frame of a 128x128 video
        occ = no_occlusion(1, 2)
        s = score_tracks(pred, occ, gt, occ, query_at(0), (128, 128))["all"]
        assert (s["pts_within_1"], s["pts_within_2"]) == (0.0, 1.0)


class TestTapvidFirst:
    def test_is_the_default_and_scores_frames_after_the_query_only(self):
        gt = static_track(4)
        pred = gt.copy()
        pred[0, :2] += 100.0  # wrong at frame 0 (before the query) and 1 (the query)
        occ = no_occlusion(1, 4)
        s = score_tracks(pred, occ, gt, occ, query_at(1), (256, 256))
        assert s["all"]["average_jaccard"] == 1.0
        assert s["protocol"]["name"] == "tapvid_first"
        assert s["counts"]["all"]["evaluated"] == 2

    @pytest.mark.parametrize(
        "outside",
        [(-1.0, -1.0), (-0.01, 5.0), (64.0, 5.0), (5.0, 32.0), (np.nan, np.nan)],
        ids=["minus-one", "left", "right-edge", "bottom-edge", "nan"],
    )
    def test_gt_out_of_view_counts_as_occluded(self, outside):
        # A 64x32 frame; frame 2's ground truth is out of view but flagged visible.
        gt = static_track(3)
        gt[0, 2] = outside
        pred = static_track(3)
        occ = no_occlusion(1, 3)
        entries = scoring_entries(pred, occ, gt, occ, query_at(0), (64, 32))
        assert entries.gt_occluded[0].tolist() == [False, False, True]
        s = score_tracks(pred, occ, gt, occ, query_at(0), (64, 32))["all"]
        assert s["occlusion_accuracy"] == 0.5  # predicted visible where gt is (now) occluded
        assert s["pts_within_16"] == 1.0  # frame 2 is no longer a visible point to find
        assert s["jaccard_16"] == 0.5  # ... and predicting it visible is a false positive

    def test_just_inside_the_frame_is_in_view(self):
        gt = static_track(2, (63.99, 31.99))
        occ = no_occlusion(1, 2)
        entries = scoring_entries(gt, occ, gt, occ, query_at(0), (64, 32))
        assert not entries.gt_occluded.any()

    def test_predictions_are_taken_as_they_are(self):
        gt = static_track(2)
        pred = gt.copy()
        pred[0, 1] = (-50.0, -50.0)
        occ = no_occlusion(1, 2)
        entries = scoring_entries(pred, occ, gt, occ, query_at(0), (64, 64))
        assert not entries.pred_occluded.any()

    def test_rejects_an_oob_rule(self):
        occ = no_occlusion(1, 2)
        with pytest.raises(ValueError, match="oob_rule"):
            score_tracks(
                static_track(2), occ, static_track(2), occ, query_at(0), (8, 8), oob_rule="fixed"
            )


class TestTapvidStrided:
    def test_scores_every_frame_but_the_query_including_frames_before(self):
        gt = static_track(4)
        pred = gt.copy()
        pred[0, 0] += 100.0  # frame 0, before the query at 2
        occ = no_occlusion(1, 4)
        s = score_tracks(pred, occ, gt, occ, query_at(2), (256, 256), protocol="tapvid_strided")
        assert s["counts"]["all"]["evaluated"] == 3
        assert s["all"]["pts_within_16"] == pytest.approx(2 / 3)
        assert s["protocol"]["name"] == "tapvid_strided"
        assert s["protocol"]["query_mode"] == "strided"
        assert s["protocol"]["gt_out_of_view"] == "occluded"
        first = score_tracks(pred, occ, gt, occ, query_at(2), (256, 256))
        assert first["counts"]["all"]["evaluated"] == 1 and first["all"]["pts_within_16"] == 1

    def test_ground_truth_out_of_view_is_occluded_as_in_first(self):
        gt = static_track(3)
        gt[0, 0] = (-1.0, -1.0)  # out of view before the query
        occ = no_occlusion(1, 3)
        entries = scoring_entries(gt, occ, gt, occ, query_at(1), (64, 64),
                                  protocol="tapvid_strided")
        assert entries.gt_occluded[0].tolist() == [True, False, False]
        assert entries.evaluated[0].tolist() == [True, False, True]

    def test_rejects_an_oob_rule(self):
        occ = no_occlusion(1, 2)
        with pytest.raises(ValueError, match="oob_rule"):
            score_tracks(static_track(2), occ, static_track(2), occ, query_at(0), (8, 8),
                         protocol="tapvid_strided", oob_rule="fixed")

    def test_protocol_for_query_mode(self):
        assert protocol_for_query_mode("first") is ScoreProtocol.TAPVID_FIRST
        assert protocol_for_query_mode("strided") is ScoreProtocol.TAPVID_STRIDED
        with pytest.raises(ValueError, match="query_mode"):
            protocol_for_query_mode("random")


class TestSurgmotionPaper:
    def test_scores_every_frame_but_the_query_including_frames_before(self):
        gt = static_track(4)
        pred = gt.copy()
        pred[0, 0] += 100.0  # frame 0, before the query at 2
        occ = no_occlusion(1, 4)
        s = score_tracks(pred, occ, gt, occ, query_at(2), (256, 256), protocol="surgmotion_paper")
        assert s["counts"]["all"]["evaluated"] == 3
        assert s["all"]["pts_within_16"] == pytest.approx(2 / 3)
        assert s["protocol"]["query_mode"] == "strided"

    def test_scores_with_rounded_query_frame_but_queries_at_truncated_frame(self):
        # t = 2.6: the reference queries its model at frame 2 but skips frame 3 when scoring.
        q = query_at(2.6)
        assert query_frame_index(q, "surgmotion_paper").tolist() == [2]
        assert query_frame_index(q, "tapvid_first").tolist() == [3]
        occ = no_occlusion(1, 5)
        entries = scoring_entries(
            static_track(5), occ, static_track(5), occ, q, (64, 64), protocol="surgmotion_paper"
        )
        assert entries.evaluated[0].tolist() == [True, True, True, False, True]

    def test_drops_gt_entries_with_both_coordinates_negative(self):
        gt = static_track(4)
        gt[0, 1] = (-1.0, -1.0)  # missing annotation: excluded from every count
        gt[0, 2] = (-1.0, 5.0)  # only x negative: kept, scored as given
        pred = static_track(4)
        occ = no_occlusion(1, 4)
        entries = scoring_entries(pred, occ, gt, occ, query_at(0), (64, 64), "surgmotion_paper")
        assert entries.evaluated[0].tolist() == [False, False, True, True]
        assert not entries.gt_occluded.any()  # the paper protocol keeps gt occlusion as given
        s = score_tracks(pred, occ, gt, occ, query_at(0), (64, 64), protocol="surgmotion_paper")
        assert s["all"]["pts_within_16"] == 0.5  # frame 2 is about 48 px off (in 256 space)
        assert s["all"]["occlusion_accuracy"] == 1.0

    def test_fixed_oob_rule_flags_predictions_outside_the_256_frame(self):
        # 640x512 frame; x = 750 px is 300 in the 256 frame: off the right edge.
        gt = static_track(3, (100.0, 100.0))
        pred = gt.copy()
        pred[0, 1] = (750.0, 100.0)
        pred[0, 2] = (-2.0, 100.0)
        occ = no_occlusion(1, 3)
        for rule in (None, "fixed", OutOfBoundsRule.FIXED):
            entries = scoring_entries(
                pred, occ, gt, occ, query_at(0), (640, 512), "surgmotion_paper", oob_rule=rule
            )
            assert entries.pred_occluded[0].tolist() == [False, True, True]

    def test_reference_oob_rule_compares_with_the_input_frame_size(self):
        # Large frame: 300 (256-space) is not > 639, so the reference misses the exit.
        gt = static_track(3, (100.0, 100.0))
        pred = gt.copy()
        pred[0, 1] = (750.0, 100.0)
        pred[0, 2] = (-2.0, 100.0)
        occ = no_occlusion(1, 3)
        entries = scoring_entries(
            pred, occ, gt, occ, query_at(0), (640, 512), "surgmotion_paper", oob_rule="reference"
        )
        assert entries.pred_occluded[0].tolist() == [False, False, True]
        # Small frame (200x100): x = 164 px is 209.9 in 256 space, inside the frame but > 199.
        small = static_track(2, (164.0, 50.0))
        entries = scoring_entries(
            small,
            occ[:, :2],
            small,
            occ[:, :2],
            query_at(0),
            (200, 100),
            "surgmotion_paper",
            oob_rule="reference",
        )
        assert entries.pred_occluded.all()
        fixed = scoring_entries(
            small, occ[:, :2], small, occ[:, :2], query_at(0), (200, 100), "surgmotion_paper"
        )
        assert not fixed.pred_occluded.any()

    def test_oob_rule_changes_the_scores(self):
        gt = static_track(3, (100.0, 100.0))
        pred = gt.copy()
        pred[0, 2] = (750.0, 100.0)
        gt_occ = np.array([[False, False, True]])  # the point really left the frame
        pred_occ = no_occlusion(1, 3)
        args = (pred, pred_occ, gt, gt_occ, query_at(0), (640, 512))
        fixed = score_tracks(*args, protocol="surgmotion_paper")
        ref = score_tracks(*args, protocol="surgmotion_paper", oob_rule="reference")
        assert fixed["all"]["occlusion_accuracy"] == 1.0
        assert ref["all"]["occlusion_accuracy"] == 0.5
        assert fixed["protocol"]["pred_out_of_bounds"] == "fixed"
        assert ref["protocol"]["pred_out_of_bounds"] == "reference"


class TestSparseLabels:
    def make(self):
        num_frames = 6
        gt = static_track(num_frames)
        pred = gt.copy()
        pred[0, [1, 3]] += 50.0  # wrong only where there is no label
        gt[0, [1, 3]] = np.nan
        return gt, pred, no_occlusion(1, num_frames), np.array([1, 0, 1, 0, 1, 1], bool)

    @pytest.mark.parametrize("protocol", list(ScoreProtocol))
    def test_unlabelled_entries_are_excluded_entirely(self, protocol):
        gt, pred, occ, labelled = self.make()
        for mask in (labelled, np.tile(labelled, (1, 1))):
            s = score_tracks(
                pred, occ, gt, occ, query_at(0), (64, 64), protocol=protocol, labelled=mask
            )
            assert all(s["all"][name] == 1.0 for name in METRIC_NAMES)
            assert s["counts"]["all"]["evaluated"] == 3
            assert s["protocol"]["sparse_labels"] is True

    def test_equals_scoring_the_labelled_frames_alone(self):
        rng = np.random.default_rng(3)
        num_points, num_frames = 4, 9
        gt = rng.uniform(0, 64, (num_points, num_frames, 2))
        pred = gt + rng.choice([0.0, 0.1, 0.3, 1.0, 3.0], gt.shape)
        gt_occ = rng.random((num_points, num_frames)) < 0.3
        pred_occ = rng.random((num_points, num_frames)) < 0.3
        labelled = np.zeros(num_frames, bool)
        labelled[[0, 2, 3, 7]] = True
        q = query_at(0, num_points)
        sparse = score_tracks(pred, pred_occ, gt, gt_occ, q, (64, 64), labelled=labelled)
        keep = np.nonzero(labelled)[0]
        dense = score_tracks(
            pred[:, keep], pred_occ[:, keep], gt[:, keep], gt_occ[:, keep], q, (64, 64)
        )
        assert sparse["all"] == dense["all"]

    def test_bad_label_shape_raises(self):
        gt, pred, occ, _ = self.make()
        with pytest.raises(ValueError, match="labelled"):
            score_tracks(pred, occ, gt, occ, query_at(0), (64, 64), labelled=np.ones(5, bool))


class TestGroups:
    def make(self):
        # Three points over 3 frames, queried at 0: a perfect tool, a lost tissue point with
        # one visible evaluated frame, an unknown point that is perfect.
        gt = np.zeros((3, 3, 2)) + 10.0
        pred = gt.copy()
        pred[1] += 40.0
        gt_occ = no_occlusion(3, 3)
        gt_occ[1, 1] = True
        return pred, gt_occ.copy(), gt, gt_occ, query_at(0, 3), np.array([1, 0, -1])

    def test_groups_are_scored_separately_and_all_pools_every_point(self):
        pred, pred_occ, gt, gt_occ, q, group = self.make()
        s = score_tracks(pred, pred_occ, gt, gt_occ, q, (64, 64), group=group)
        assert s["tools"]["pts_within_16"] == 1.0
        assert s["tissue"]["pts_within_16"] == 0.0
        assert s["all"]["pts_within_16"] == pytest.approx(4 / 5)  # pooled, not (1+0+1)/3
        assert s["counts"] == {
            "tools": {"points": 1, "evaluated": 2, "gt_visible": 2},
            "tissue": {"points": 1, "evaluated": 2, "gt_visible": 1},
            "all": {"points": 3, "evaluated": 6, "gt_visible": 5},
        }
        assert all(isinstance(v, float) for v in s["tools"].values())
        assert list(s["tools"]) == list(METRIC_NAMES)

    def test_a_group_without_points_is_none(self):
        pred, pred_occ, gt, gt_occ, q, _ = self.make()
        s = score_tracks(pred, pred_occ, gt, gt_occ, q, (64, 64), group=np.array([1, 1, -1]))
        assert s["tissue"] is None
        assert s["counts"]["tissue"]["points"] == 0
        unknown = score_tracks(pred, pred_occ, gt, gt_occ, q, (64, 64))
        assert unknown["tools"] is None and unknown["tissue"] is None
        assert unknown["all"] is not None

    def test_group_with_no_visible_entry_reports_nan_without_warnings(self, recwarn):
        pred, pred_occ, gt, gt_occ, q, group = self.make()
        gt_occ[0] = True
        pred_occ[0] = True
        s = score_tracks(pred, pred_occ, gt, gt_occ, q, (64, 64), group=group)
        assert np.isnan(s["tools"]["pts_within_1"]) and np.isnan(s["tools"]["average_jaccard"])
        assert s["tools"]["occlusion_accuracy"] == 1.0
        assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]

    def test_bad_group_values_raise(self):
        pred, pred_occ, gt, gt_occ, q, _ = self.make()
        with pytest.raises(ValueError, match="group"):
            score_tracks(pred, pred_occ, gt, gt_occ, q, (64, 64), group=np.array([1, 2, 0]))


class TestInterface:
    def test_protocol_values_and_parsing(self):
        assert [p.value for p in ScoreProtocol] == [
            "tapvid_first", "tapvid_strided", "surgmotion_paper"
        ]
        assert [r.value for r in OutOfBoundsRule] == ["fixed", "reference"]
        occ = no_occlusion(1, 2)
        args = (static_track(2), occ, static_track(2), occ, query_at(0), (8, 8))
        by_enum = score_tracks(*args, protocol=ScoreProtocol.SURGMOTION_PAPER)
        assert by_enum == score_tracks(*args, protocol="surgmotion_paper")
        with pytest.raises(ValueError, match="unknown scoring protocol"):
            score_tracks(*args, protocol="davis")
        with pytest.raises(ValueError, match="unknown oob_rule"):
            score_tracks(*args, protocol="surgmotion_paper", oob_rule="loose")

    def test_result_is_json_ready(self):
        occ = no_occlusion(1, 3)
        s = score_tracks(
            static_track(3),
            occ,
            static_track(3),
            occ,
            query_at(0),
            (640, 512),
            group=np.array([1]),
            protocol="surgmotion_paper",
        )
        text = json.dumps(s)
        assert json.loads(text)["protocol"] == {
            "name": "surgmotion_paper",
            "description": s["protocol"]["description"],
            "query_mode": "strided",
            "query_frame": "round(t)",
            "scored_frame_size": [256, 256],
            "input_frame_size": [640, 512],
            "thresholds_px": [1, 2, 4, 8, 16],
            "gt_out_of_view": "dropped where x<0 and y<0",
            "pred_out_of_bounds": "fixed",
            "sparse_labels": False,
        }

    @pytest.mark.parametrize(
        "bad",
        [
            {"pred_xy": np.zeros((1, 2, 2))},
            {"pred_occluded": np.zeros((1, 2), bool)},
            {"query_points": np.zeros((2, 3))},
            {"frame_size": (0, 64)},
            {"frame_size": (64,)},
            {"query_points": query_at(2.6)},
            {"query_points": query_at(-1)},
            {"query_points": query_at(np.nan)},
        ],
    )
    def test_shape_and_size_errors(self, bad):
        kwargs = {
            "pred_xy": static_track(3),
            "pred_occluded": no_occlusion(1, 3),
            "gt_xy": static_track(3),
            "gt_occluded": no_occlusion(1, 3),
            "query_points": query_at(0),
            "frame_size": (64, 64),
        }
        kwargs.update(bad)
        with pytest.raises(ValueError):
            score_tracks(**kwargs)

    @pytest.mark.parametrize("module", [protocol_module, rules_module, entries_module])
    def test_doctests_pass(self, module):
        result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0 and result.failed == 0


class TestTemporalCoherence:
    def test_hand_computed(self):
        gt = np.stack([np.arange(4.0), np.zeros(4)], axis=-1)[None]  # constant velocity
        pred = gt.copy()
        pred[0, 2, 0] += 1.0  # accelerations (1, 0) then (-2, 0)
        assert temporal_coherence(pred, gt, no_occlusion(1, 4)) == 1.5
        occluded = np.array([[False, False, False, True]])  # breaks the second triplet
        assert temporal_coherence(pred, gt, occluded) == 1.0

    def test_nan_without_a_visible_triplet(self):
        gt = np.zeros((2, 2, 2))
        assert np.isnan(temporal_coherence(gt, gt, no_occlusion(2, 2)))

    def test_reported_by_score_tracks_in_256_space_on_all_labelled_frames(self):
        gt = np.stack([np.arange(4.0), np.zeros(4)], axis=-1)[None]
        pred = gt.copy()
        pred[0, 2, 0] += 0.5  # 1 px in the 256 frame of a 128-wide video
        occ = no_occlusion(1, 4)
        s = score_tracks(
            pred, occ, gt, occ, query_at(3), (128, 128), include_temporal_coherence=True
        )
        assert s["temporal_coherence"] == {"tools": None, "tissue": None, "all": 1.5}
        assert "temporal_coherence" not in s["all"]  # a pixel error, not a metric fraction
        assert np.isnan(s["all"]["average_jaccard"])  # nothing after the query to score
        s = score_tracks(
            pred,
            occ,
            gt,
            occ,
            query_at(0),
            (128, 128),
            labelled=np.array([1, 1, 1, 0], bool),
            include_temporal_coherence=True,
        )
        assert s["temporal_coherence"]["all"] == 1.0
        assert "temporal_coherence" not in score_tracks(pred, occ, gt, occ, query_at(0), (128, 128))

    def test_per_group_and_out_of_the_metric_groups(self):
        gt = np.stack([np.arange(4.0), np.zeros(4)], axis=-1)[None].repeat(2, axis=0)
        pred = gt.copy()
        pred[0, 2, 0] += 0.5  # the tool point: TC 1.5 in the 256 frame; tissue tracked exactly
        occ = no_occlusion(2, 4)
        s = score_tracks(pred, occ, gt, occ, query_at(0, 2), (128, 128),
                         group=np.array([1, 0]), include_temporal_coherence=True)
        assert s["temporal_coherence"] == {"tools": 1.5, "tissue": 0.0, "all": 0.75}
        for group in ("tools", "tissue", "all"):
            assert set(s[group]) == set(METRIC_NAMES)
            assert all(0.0 <= v <= 1.0 for v in s[group].values())


class TestHorsejumpHighBaseline:
    """A tracker that leaves every point at its query position, on real sparse labels.

    ../shared/data/real/README.md publishes AJ 0.018 / delta_avg 0.038 / OA 0.828 for it (256x256,
    queries at each joint's first visible labelled frame, annotated frames only, query frame
    excluded). Those numbers are the strided rule -- every annotated frame except the query
    frame -- which is what `surgmotion_paper` and the official 'strided' mode compute. The
    official 'first' rule (tapvid_first) scores only frames after the query; its OA is 0.866.
    """

    @pytest.fixture
    def labels(self):
        path = REAL_DATA / "horsejump-high" / "tracks.npz"
        if not path.exists():
            pytest.skip(f"real test data not found at {path}")
        with np.load(path) as data:
            return {key: data[key] for key in data.files}

    def baseline(self, labels):
        query = labels["query_points"]
        num_points, num_frames = labels["occluded"].shape
        pred = np.broadcast_to(query[:, None, [2, 1]], (num_points, num_frames, 2))
        return pred, np.zeros((num_points, num_frames), bool)

    def test_published_numbers_under_the_strided_rule(self, labels):
        pred, pred_occ = self.baseline(labels)
        s = score_tracks(
            pred,
            pred_occ,
            labels["target_points"],
            labels["occluded"],
            labels["query_points"],
            (854, 480),
            protocol="surgmotion_paper",
            labelled=labels["annotated"],
        )["all"]
        assert round(s["average_jaccard"], 3) == 0.018
        assert round(s["average_pts_within_thresh"], 3) == 0.038
        assert round(s["occlusion_accuracy"], 3) == 0.828

    def test_official_strided_mode_agrees_with_the_published_numbers(self, labels):
        pred, pred_occ = self.baseline(labels)
        entries = scoring_entries(
            pred,
            pred_occ,
            labels["target_points"],
            labels["occluded"],
            labels["query_points"],
            (854, 480),
            protocol="surgmotion_paper",
            labelled=labels["annotated"],
        )
        keep = np.nonzero(labels["annotated"])[0]
        # Re-index the query frames into the annotated-only sub-video (they are annotated).
        query = labels["query_points"].astype(np.float64).copy()
        query[:, 0] = np.searchsorted(keep, query[:, 0])
        m = compute_tapvid_metrics(
            query[None],
            labels["occluded"][None][:, :, keep],
            entries.gt_xy[None][:, :, keep],
            pred_occ[None][:, :, keep],
            entries.pred_xy[None][:, :, keep],
            "strided",
        )
        assert round(float(m["average_jaccard"][0]), 3) == 0.018
        assert round(float(m["average_pts_within_thresh"][0]), 3) == 0.038
        assert round(float(m["occlusion_accuracy"][0]), 3) == 0.828

    def test_tapvid_first_scores_only_frames_after_the_query(self, labels):
        pred, pred_occ = self.baseline(labels)
        s = score_tracks(
            pred,
            pred_occ,
            labels["target_points"],
            labels["occluded"],
            labels["query_points"],
            (854, 480),
            labelled=labels["annotated"],
        )
        # Our numbers, not published ones: the same positions, 8 fewer scored entries.
        assert round(s["all"]["average_jaccard"], 3) == 0.018
        assert round(s["all"]["average_pts_within_thresh"], 3) == 0.038
        assert round(s["all"]["occlusion_accuracy"], 3) == 0.866
        assert s["counts"]["all"] == {"points": 20, "evaluated": 172, "gt_visible": 149}
