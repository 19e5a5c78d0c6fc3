"""The SurgicalMotion layout: frames, masks and annotation (pkl and npz), and its errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from tapkit import synthetic
from tapkit.data.surgicalmotion import (
    list_sequences,
    read_surgicalmotion,
    read_surgicalmotion_annotation,
)
from tapkit.errors import DataError
from tapkit.types import TISSUE, TOOL


class TestReadSurgicalMotion:
    @pytest.mark.parametrize("annotation", ["pkl", "npz"])
    def test_reads_frames_masks_and_truth(self, tmp_path, helpers, annotation):
        ann = helpers.make_surgicalmotion(tmp_path, t=5, h=16, w=20, annotation=annotation)
        clip = read_surgicalmotion(tmp_path, "seq01")
        assert clip.name == "seq01" and clip.frames.shape == (5, 16, 20, 3)
        np.testing.assert_array_equal(clip.frames, ann["video"][0])
        np.testing.assert_array_equal(clip.masks, ann["masks"])
        truth = clip.truth
        assert truth is not None and clip.queries is truth.queries
        # Tools first (group 1), then tissue (group 0).
        assert truth.queries.group.tolist() == [TOOL] * 2 + [TISSUE] * 3
        expected_xy = np.concatenate(
            [ann["tools"]["target_points"][0], ann["tissue"]["target_points"][0]]
        )
        out_of_view = np.zeros((5, 5), bool)
        out_of_view[0, -1] = True
        np.testing.assert_array_equal(np.isnan(truth.tracks.xy).any(-1), out_of_view)
        np.testing.assert_allclose(truth.tracks.xy[~out_of_view], expected_xy[~out_of_view])
        assert truth.tracks.occluded[0, -1] and truth.tracks.occluded[0, 1]
        assert truth.labelled.all()  # default out_of_view="occluded": scored as occluded
        # (t, y, x) in the file -> (x, y) in tapkit.
        tyx = ann["tools"]["query_points"][0][0]
        np.testing.assert_allclose(truth.queries.xy[0], [tyx[2], tyx[1]])

    def test_out_of_view_unlabelled(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path)
        clip = read_surgicalmotion(tmp_path, "seq01", out_of_view="unlabelled")
        assert not clip.truth.labelled[0, -1] and clip.truth.labelled.sum() == 5 * 5 - 1

    def test_masks_matched_by_stem_to_jpg_frames(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path, frame_ext=".jpg")
        clip = read_surgicalmotion(tmp_path, "seq01")
        assert clip.masks.shape == (5, 16, 20)

    def test_without_annotation_or_masks(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path, annotation=None, masks=False)
        clip = read_surgicalmotion(tmp_path, "seq01")
        assert clip.truth is None and clip.queries is None and clip.masks is None

    def test_stride_requeries_dropped_frames(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path, t=5)
        clip = read_surgicalmotion(tmp_path, "seq01", stride=2)
        assert clip.num_frames == 3 and clip.masks.shape[0] == 3
        assert clip.truth.tracks.xy.shape == (5, 3, 2)
        assert (clip.truth.queries.t == 0).all()

    def test_list_sequences(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path, "b")
        helpers.make_surgicalmotion(tmp_path, "a", annotation=None)
        assert list_sequences(tmp_path) == ["a", "b"]


class TestSurgicalMotionErrors:
    def test_not_a_root(self, tmp_path):
        with pytest.raises(DataError, match="not a SurgicalMotion root"):
            read_surgicalmotion(tmp_path, "seq01")

    def test_unknown_sequence_lists_known(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path)
        with pytest.raises(DataError, match="no sequence 'seq99'") as info:
            read_surgicalmotion(tmp_path, "seq99")
        assert "seq01" in str(info.value)

    @pytest.mark.parametrize(
        "damage, key",
        [
            (lambda a: a.pop("tissue"), "tissue"),
            (lambda a: a["tools"].pop("occluded"), "tools.occluded"),
            (
                lambda a: a["tools"].__setitem__("query_points", np.zeros((1, 2, 2))),
                "tools.query_points",
            ),
            (
                lambda a: a["tissue"].__setitem__("target_points", np.zeros((1, 3, 4, 2))),
                "tissue.target_points",
            ),
            (lambda a: a.__setitem__("video", np.zeros((1, 5, 16, 20, 3), np.float32)), "video"),
        ],
    )
    def test_bad_annotation_names_file_and_key(self, tmp_path, helpers, damage, key):
        ann = helpers.make_surgicalmotion(tmp_path)
        ann.pop("masks")
        damage(ann)
        path = tmp_path / "Anotation" / "seq01.pkl"
        path.write_bytes(pickle.dumps(ann))
        with pytest.raises(DataError) as info:
            read_surgicalmotion(tmp_path, "seq01")
        message = str(info.value)
        assert "seq01.pkl" in message and key.split(".")[-1] in message, message

    def test_annotation_of_another_length(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path, t=5)
        (tmp_path / "data" / "seq01" / "color" / "00004.png").unlink()
        (tmp_path / "data" / "seq01" / "mask" / "00004.png").unlink()
        with pytest.raises(DataError, match="'video' has 5 frames but the sequence has 4"):
            read_surgicalmotion(tmp_path, "seq01")

    def test_npz_missing_key_uses_flat_name(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path, annotation="npz")
        path = tmp_path / "Anotation" / "seq01.npz"
        arrays = dict(np.load(path))
        arrays.pop("tools_target_points")
        np.savez(path, **arrays)
        with pytest.raises(DataError, match="missing key tools_target_points"):
            read_surgicalmotion(tmp_path, "seq01")

    def test_malicious_annotation_refused(self, tmp_path, helpers):
        import os

        class Evil:
            def __reduce__(self):
                return (os.system, (f"touch {tmp_path / 'ran'}",))

        helpers.make_surgicalmotion(tmp_path)
        (tmp_path / "Anotation" / "seq01.pkl").write_bytes(pickle.dumps({"video": Evil()}))
        with pytest.raises(DataError, match="refusing to load"):
            read_surgicalmotion(tmp_path, "seq01")
        assert not (tmp_path / "ran").exists()

    def test_bad_out_of_view(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path)
        with pytest.raises(DataError, match="out_of_view"):
            read_surgicalmotion_annotation(tmp_path / "Anotation" / "seq01.pkl", out_of_view="x")


def test_round_trip_with_the_synthetic_writer(tmp_path):
    cfg = synthetic.SceneConfig(seed=1, num_frames=6, width=64, height=48)
    scene = synthetic.generate_scene(cfg)
    folder = synthetic.write_surgicalmotion(scene, tmp_path)
    assert list_sequences(tmp_path) == [folder.name]
    clip = read_surgicalmotion(tmp_path, folder.name)
    # Frames are lossy JPEG: equal to OpenCV's own decode of the files, close to the scene.
    import cv2

    files = sorted((folder / "color").iterdir())
    decoded = np.stack([cv2.imread(str(f))[..., ::-1] for f in files])
    np.testing.assert_array_equal(clip.frames, decoded)
    assert np.abs(clip.frames.astype(int) - scene.frames).mean() < 5
    np.testing.assert_array_equal(clip.masks, scene.tool_masks)
    truth = clip.truth
    order = np.concatenate([np.flatnonzero(scene.group == 1), np.flatnonzero(scene.group == 0)])
    np.testing.assert_array_equal(truth.queries.group, scene.group[order])
    in_view = scene.in_view[order]
    np.testing.assert_allclose(truth.tracks.xy[in_view], scene.points_xy[order][in_view], atol=1e-4)
    assert np.isnan(truth.tracks.xy[~in_view]).all()
    np.testing.assert_array_equal(truth.tracks.occluded, scene.occluded[order] | ~in_view)
    np.testing.assert_allclose(truth.queries.to_tyx(), scene.query_points[order], atol=1e-4)


class TestAnnotationQueriesInsideTheFrame:
    """Query points must lie in the frame and in [0, T); target points may leave it."""

    @pytest.mark.parametrize("annotation", ["pkl", "npz"])
    def test_query_outside_the_frame_names_file_row_and_value(self, tmp_path, helpers, annotation):
        from tapkit.data.surgicalmotion import annotation_to_npz_dict

        ann = helpers.make_surgicalmotion(tmp_path, h=16, w=20, annotation=annotation)
        ann.pop("masks")
        ann["tissue"]["query_points"][0, 1] = (0, 500.0, 3.0)  # (t, y, x): y=500 in 16 px
        folder = tmp_path / "Anotation"
        if annotation == "pkl":
            (folder / "seq01.pkl").write_bytes(pickle.dumps(ann))
        else:
            np.savez(folder / "seq01.npz", **annotation_to_npz_dict(ann))
        with pytest.raises(DataError, match="outside the 20x16 frame") as info:
            read_surgicalmotion(tmp_path, "seq01")
        message = str(info.value)
        assert f"seq01.{annotation}" in message and "tissue.query_points" in message
        assert "query 1" in message and "y=500" in message

    def test_query_frame_outside_the_clip(self, tmp_path, helpers):
        ann = helpers.make_surgicalmotion(tmp_path, t=5)
        ann.pop("masks")
        ann["tools"]["query_points"][0, 0, 0] = 7
        (tmp_path / "Anotation" / "seq01.pkl").write_bytes(pickle.dumps(ann))
        with pytest.raises(DataError, match=r"tools.query_points: query 0 is at frame t=7"):
            read_surgicalmotion(tmp_path, "seq01")

    def test_annotation_alone_is_checked_against_its_video(self, tmp_path, helpers):
        ann = helpers.surgicalmotion_annotation(5, 16, 20)
        ann["tools"]["query_points"][0, 1] = (0, 3.0, -4.0)
        path = tmp_path / "seq.pkl"
        path.write_bytes(pickle.dumps(ann))
        with pytest.raises(DataError, match=r"query 1 at \(x=-4, y=3\)"):
            read_surgicalmotion_annotation(path)

    def test_target_points_may_leave_the_frame(self, tmp_path, helpers):
        ann = helpers.make_surgicalmotion(tmp_path, t=5, h=16, w=20)
        ann.pop("masks")
        ann["tissue"]["target_points"][0, 0, 3] = (27.0, 5.0)  # right of the frame, visible
        (tmp_path / "Anotation" / "seq01.pkl").write_bytes(pickle.dumps(ann))
        clip = read_surgicalmotion(tmp_path, "seq01")
        assert clip.truth.tracks.xy[2, 3].tolist() == [27.0, 5.0]

    def test_gap_in_color_frames(self, tmp_path, helpers):
        helpers.make_surgicalmotion(tmp_path, t=5)
        (tmp_path / "data" / "seq01" / "color" / "00002.png").unlink()
        with pytest.raises(DataError, match="frame number 2 is missing"):
            read_surgicalmotion(tmp_path, "seq01")

    def test_non_numeric_arrays_refused(self, tmp_path, helpers):
        ann = helpers.make_surgicalmotion(tmp_path)
        ann.pop("masks")
        ann["tools"]["occluded"] = np.full((1, 2, 5), "no")
        (tmp_path / "Anotation" / "seq01.pkl").write_bytes(pickle.dumps(ann))
        with pytest.raises(DataError, match="'tools.occluded' holds <U2 values"):
            read_surgicalmotion(tmp_path, "seq01")
