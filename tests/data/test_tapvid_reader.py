"""TAP-Vid pkl reader: raw and encoded frames, both query modes, the pixel mapping, errors."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from tapkit.data.tapvid import (
    list_tapvid_videos,
    normalised_to_pixels,
    pixels_to_normalised,
    read_tapvid,
    read_tapvid_all,
)
from tapkit.errors import DataError


def _entry(t=6, h=8, w=10, n=3, seed=0):
    rng = np.random.default_rng(seed)
    occluded = np.zeros((n, t), bool)
    occluded[0, :2] = True  # first visible at frame 2
    occluded[2, 3] = True
    return {
        "video": rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8),
        "points": rng.uniform(0.05, 0.95, (n, t, 2)).astype(np.float32),
        "occluded": occluded,
    }


def _write(path, content):
    path.write_bytes(pickle.dumps(content))
    return path


class TestReadTapVid:
    def test_first_mode_in_tapkit_pixels(self, tmp_path):
        entry = _entry()
        path = _write(tmp_path / "davis.pkl", {"bear": entry, "car": _entry(seed=1)})
        clip = read_tapvid(path, "bear")
        assert clip.name == "bear" and clip.frames.shape == (6, 8, 10, 3)
        np.testing.assert_array_equal(clip.frames, entry["video"])
        truth = clip.truth
        expected = entry["points"] * np.array([10, 8]) - 0.5
        np.testing.assert_allclose(truth.tracks.xy, expected, atol=1e-5)
        assert truth.queries.t.tolist() == [2, 0, 0]
        np.testing.assert_allclose(truth.queries.xy[0], expected[0, 2], atol=1e-5)
        assert (truth.queries.group == -1).all() and truth.labelled.all()
        assert clip.queries is truth.queries

    def test_strided_mode_repeats_tracks(self, tmp_path):
        path = _write(tmp_path / "davis.pkl", {"bear": _entry()})
        clip = read_tapvid(path, query_mode="strided", query_stride=3)
        # frame 0: tracks 1, 2 visible; frame 3: tracks 0, 1 (track 2 hidden there).
        assert clip.truth.queries.t.tolist() == [0, 0, 3, 3]
        assert clip.truth.tracks.xy.shape == (4, 6, 2)

    def test_list_file_and_index(self, tmp_path):
        entries = [_entry(seed=0), _entry(seed=1)]
        path = _write(tmp_path / "kinetics.pkl", entries)
        assert list_tapvid_videos(path) == ["0", "1"]
        np.testing.assert_array_equal(read_tapvid(path, 1).frames, entries[1]["video"])
        assert len(read_tapvid_all(path)) == 2

    def test_dict_index_by_position(self, tmp_path):
        path = _write(tmp_path / "davis.pkl", {"bear": _entry(), "car": _entry(seed=1)})
        assert read_tapvid(path, 1).name == "car"
        assert read_tapvid(path, "1").name == "car"

    def test_encoded_frames(self, tmp_path):
        entry = _entry()
        entry["video"] = [cv2.imencode(".png", f[..., ::-1])[1].tobytes() for f in entry["video"]]
        path = _write(tmp_path / "rgb.pkl", {"v": entry})
        np.testing.assert_array_equal(read_tapvid(path).frames, _entry()["video"])

    def test_max_frames(self, tmp_path):
        path = _write(tmp_path / "davis.pkl", {"bear": _entry()})
        clip = read_tapvid(path, max_frames=2)
        # Track 0 is first visible at frame 2, dropped: no visible frame among the kept two.
        assert clip.num_frames == 2 and len(clip.truth.queries) == 2

    def test_pixel_mapping_round_trip(self):
        xy = np.random.default_rng(0).uniform(0, 1, (50, 2))
        back = pixels_to_normalised(normalised_to_pixels(xy, (854, 480)), (854, 480))
        np.testing.assert_allclose(back, xy, atol=1e-6)

    def test_metrics_equal_official_convention(self, tmp_path):
        """The half-pixel shift cancels: scores in tapkit pixels equal tapnet's x * W scores."""
        from tapkit.eval import compute_tapvid_metrics

        entry = _entry(t=8, n=4)
        path = _write(tmp_path / "davis.pkl", {"v": entry})
        truth = read_tapvid(path).truth
        rng = np.random.default_rng(3)
        pred = truth.tracks.xy + rng.normal(0, 1.5, truth.tracks.xy.shape).astype(np.float32)
        ours = compute_tapvid_metrics(
            truth.queries.to_tyx()[None],
            truth.tracks.occluded[None],
            truth.tracks.xy[None],
            truth.tracks.occluded[None],
            pred[None],
            "first",
        )
        official_gt = entry["points"] * np.array([10, 8])
        theirs = compute_tapvid_metrics(
            (truth.queries.to_tyx() + [0, 0.5, 0.5])[None],
            entry["occluded"][None],
            official_gt[None],
            entry["occluded"][None],
            (pred + 0.5)[None],
            "first",
        )
        for key in ours:
            np.testing.assert_allclose(ours[key], theirs[key], atol=1e-6)


class TestTapVidErrors:
    def test_missing_file(self, tmp_path):
        with pytest.raises(DataError, match="does not exist"):
            read_tapvid(tmp_path / "nope.pkl")

    def test_unknown_video_lists_names(self, tmp_path):
        path = _write(tmp_path / "davis.pkl", {"bear": _entry()})
        with pytest.raises(DataError, match="no video 'cow'") as info:
            read_tapvid(path, "cow")
        assert "bear" in str(info.value)
        with pytest.raises(DataError, match="out of range"):
            read_tapvid(path, 5)

    def test_missing_key(self, tmp_path):
        entry = _entry()
        del entry["occluded"]
        path = _write(tmp_path / "davis.pkl", {"bear": entry})
        with pytest.raises(DataError, match="'occluded'") as info:
            read_tapvid(path)
        assert "davis.pkl" in str(info.value) and "bear" in str(info.value)

    def test_shape_mismatch(self, tmp_path):
        entry = _entry()
        entry["points"] = entry["points"][:, :4]
        path = _write(tmp_path / "davis.pkl", {"bear": entry})
        with pytest.raises(DataError, match="do not match"):
            read_tapvid(path)

    def test_bad_query_mode_and_top_level(self, tmp_path):
        path = _write(tmp_path / "davis.pkl", {"bear": _entry()})
        with pytest.raises(DataError, match="query_mode"):
            read_tapvid(path, query_mode="random")
        with pytest.raises(DataError, match="holds a int"):
            read_tapvid(_write(tmp_path / "int.pkl", 3))

    def test_never_visible(self, tmp_path):
        entry = _entry()
        entry["occluded"][:] = True
        path = _write(tmp_path / "davis.pkl", {"bear": entry})
        with pytest.raises(DataError, match="cannot sample queries"):
            read_tapvid(path)


class TestTapVidQueriesInsideTheFrame:
    def test_query_outside_the_frame_names_file_video_row_and_value(self, tmp_path):
        entry = _entry()
        entry["points"][1, 0] = (0.5, 1.5)  # track 1 is queried at frame 0: y beyond the bottom
        path = _write(tmp_path / "davis.pkl", {"bear": entry})
        with pytest.raises(DataError, match="outside the 10x8 frame") as info:
            read_tapvid(path)
        message = str(info.value)
        assert "davis.pkl" in message and "bear" in message
        assert "query 1 at (x=4.5, y=11.5)" in message

    def test_tracks_may_leave_the_frame_after_the_query(self, tmp_path):
        entry = _entry()
        entry["points"][1, 4] = (1.3, 0.5)
        clip = read_tapvid(_write(tmp_path / "davis.pkl", {"bear": entry}))
        assert clip.truth.tracks.xy[1, 4, 0] == pytest.approx(1.3 * 10 - 0.5)


class TestTapVidNpz:
    def test_npz_gives_the_same_clips_as_the_pkl(self, tmp_path):
        from tapkit.data.tapvid import tapvid_to_npz_dict

        encoded = _entry(seed=1)
        encoded["video"] = [
            cv2.imencode(".png", f[..., ::-1])[1].tobytes() for f in encoded["video"]
        ]
        content = {"bear": _entry(), "dog-agility_2": encoded}
        pkl = _write(tmp_path / "davis.pkl", content)
        npz = tmp_path / "davis.npz"
        np.savez(npz, **tapvid_to_npz_dict(content))
        assert list_tapvid_videos(npz) == list_tapvid_videos(pkl) == ["bear", "dog-agility_2"]
        for kwargs in ({}, {"query_mode": "strided", "query_stride": 2, "stride": 2}):
            for a, b in zip(read_tapvid_all(pkl, **kwargs), read_tapvid_all(npz, **kwargs)):
                assert a.name == b.name and a.fps == b.fps
                np.testing.assert_array_equal(a.frames, b.frames)
                np.testing.assert_array_equal(a.truth.queries.to_tyx(), b.truth.queries.to_tyx())
                np.testing.assert_array_equal(a.truth.tracks.xy, b.truth.tracks.xy)
                np.testing.assert_array_equal(a.truth.tracks.occluded, b.truth.tracks.occluded)
                np.testing.assert_array_equal(a.truth.labelled, b.truth.labelled)

    def test_list_pkl_converts_with_positional_names(self, tmp_path):
        from tapkit.data.tapvid import tapvid_to_npz_dict

        npz = tmp_path / "kinetics.npz"
        np.savez(npz, **tapvid_to_npz_dict([_entry(), _entry(seed=1)]))
        assert list_tapvid_videos(npz) == ["0", "1"]
        np.testing.assert_array_equal(read_tapvid(npz, 1).frames, _entry(seed=1)["video"])

    def test_bad_npz(self, tmp_path):
        npz = tmp_path / "bad.npz"
        np.savez(npz, video=np.zeros((2, 4, 4, 3), np.uint8))
        with pytest.raises(DataError, match="key 'video' is not <video_name>/video"):
            read_tapvid(npz)
        np.savez(npz, **{"bear/video": np.zeros((2, 4, 4, 3), np.uint8)})
        with pytest.raises(DataError, match="video 'bear' has no 'points'"):
            read_tapvid(npz)
        npz.write_bytes(b"PK\x03\x04 damaged")
        with pytest.raises(DataError, match="cannot read TAP-Vid file .*bad.npz"):
            read_tapvid(npz)
