"""Property-based tests of the readers: random valid input reads back as written; random
damage is a TapkitError, never another exception."""

from __future__ import annotations

import pickle
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tapkit.data.frames import read_frames
from tapkit.data.masks import read_masks
from tapkit.data.queries import read_queries
from tapkit.data.surgicalmotion import annotation_to_npz_dict, read_surgicalmotion_annotation
from tapkit.data.tapvid import normalised_to_pixels, read_tapvid, tapvid_to_npz_dict
from tapkit.data.video import read_frames_or_video
from tapkit.data.writers import read_tracks, write_tracks
from tapkit.errors import TapkitError
from tapkit.types import TISSUE, TOOL, UNKNOWN, Queries, Tracks

#: Few examples each: every example writes files, and the suite shares 2 cores.
PROPERTY = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_SEEDS = st.integers(0, 2**32 - 1)
_SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"\x93NUMPY\x01\x00", b"PK\x03\x04")


@contextmanager
def _folder() -> Iterator[Path]:
    """A fresh folder per example (pytest's tmp_path is shared by all examples of a test)."""
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(tmp)


@st.composite
def _junk(draw: Callable) -> bytes:
    """Random bytes, sometimes behind a real file signature so that parsers get further in."""
    prefix = draw(st.sampled_from((b"",) + _SIGNATURES))
    return prefix + draw(st.binary(max_size=200))


@st.composite
def _damaged(draw: Callable, data: bytes) -> bytes:
    """``data`` truncated, with bytes overwritten, or with random bytes inserted."""
    how = draw(st.sampled_from(["truncate", "overwrite", "insert"]))
    if how == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    at = draw(st.integers(0, len(data) - 1))
    junk = draw(st.binary(min_size=1, max_size=16))
    if how == "overwrite":
        return data[:at] + junk + data[at + len(junk) :]
    return data[:at] + junk + data[at:]


def _read_or_tapkit_error(read: Callable[[], object]) -> object | None:
    """``read()``, or None if it raised a TapkitError (any other exception fails the test)."""
    try:
        return read()
    except TapkitError:
        return None


def _signed(data: bytes) -> bool:
    return data.startswith(_SIGNATURES) or data[:2] in (b"BM", b"II", b"MM")


class TestMaskProperties:
    @PROPERTY
    @given(
        t=st.integers(1, 3),
        h=st.integers(1, 8),
        w=st.integers(1, 8),
        channels=st.sampled_from([0, 3]),
        threshold=st.integers(0, 3 * 255),
        seed=_SEEDS,
    )
    def test_masks_are_the_thresholded_channel_sum(self, t, h, w, channels, threshold, seed):
        stored = np.random.default_rng(seed).integers(
            0, 256, (t, h, w) + ((channels,) if channels else ()), dtype=np.uint8
        )
        with _folder() as folder:
            for i, image in enumerate(stored):
                assert cv2.imwrite(str(folder / f"{i:03d}.png"), image)
            masks = read_masks(folder, num_frames=t, size=(w, h), threshold=threshold)
        summed = stored.astype(np.int64).sum(-1) if channels else stored
        assert masks.dtype == bool and masks.shape == (t, h, w)
        np.testing.assert_array_equal(masks, summed > threshold)

    @PROPERTY
    @given(junk=_junk(), t=st.integers(1, 3), wrong_size=st.booleans())
    def test_bad_mask_files_are_tapkit_errors(self, junk, t, wrong_size):
        with _folder() as folder:
            for i in range(t):
                assert cv2.imwrite(str(folder / f"{i}.png"), np.full((4, 5), 255, np.uint8))
            (folder / f"{t - 1}.png").write_bytes(junk)
            size = (6, 4) if wrong_size else (5, 4)
            masks = _read_or_tapkit_error(lambda: read_masks(folder, num_frames=t, size=size))
        if masks is not None:  # only a file with a real image signature may decode
            assert _signed(junk) and not wrong_size
            assert masks.shape == (t, 4, 5) and masks.dtype == bool


_QUERY_ROWS = st.integers(1, 6)


class TestQueryFileProperties:
    @PROPERTY
    @given(
        n=_QUERY_ROWS,
        t=st.integers(1, 20),
        w=st.integers(1, 64),
        h=st.integers(1, 64),
        with_group=st.booleans(),
        suffix=st.sampled_from([".npy", ".txt", ".csv"]),
        seed=_SEEDS,
    )
    def test_round_trip(self, n, t, w, h, with_group, suffix, seed):
        rng = np.random.default_rng(seed)
        columns = [
            rng.integers(0, t, n).astype(np.float64),
            rng.uniform(-0.5, h - 0.5, n),
            rng.uniform(-0.5, w - 0.5, n),
        ]
        if with_group:
            columns.append(rng.choice([TOOL, TISSUE, UNKNOWN], n).astype(np.float64))
        rows = np.stack(columns, axis=1)
        with _folder() as folder:
            path = folder / f"q{suffix}"
            if suffix == ".npy":
                np.save(path, rows)
            else:
                np.savetxt(path, rows, delimiter="," if suffix == ".csv" else " ", fmt="%.17g")
            queries = read_queries(path, num_frames=t, size=(w, h))
        assert queries.t.tolist() == rows[:, 0].astype(int).tolist()
        np.testing.assert_array_equal(queries.xy, rows[:, [2, 1]].astype(np.float32))
        expected_group = rows[:, 3] if with_group else np.full(n, UNKNOWN)
        assert queries.group.tolist() == expected_group.astype(int).tolist()

    @PROPERTY
    @given(junk=_junk(), suffix=st.sampled_from([".npy", ".txt", ".csv"]))
    def test_random_bytes_are_tapkit_errors(self, junk, suffix):
        with _folder() as folder:
            path = folder / f"q{suffix}"
            path.write_bytes(junk)
            queries = _read_or_tapkit_error(lambda: read_queries(path, num_frames=4, size=(8, 8)))
        # A text file of random bytes can happen to be valid rows; then it passed validation.
        assert queries is None or (suffix != ".npy" and isinstance(queries, Queries))

    @PROPERTY
    @given(data=st.data())
    def test_damaged_npy_is_a_tapkit_error(self, data):
        rows = np.array([[0, 1.0, 2.0], [1, 3.0, 4.0]])
        with _folder() as folder:
            path = folder / "q.npy"
            np.save(path, rows)
            path.write_bytes(data.draw(_damaged(path.read_bytes())))
            queries = _read_or_tapkit_error(lambda: read_queries(path, num_frames=2, size=(8, 8)))
        if queries is not None:  # damage to the header's padding or to the values
            assert len(queries) == 2


class TestTracksFileProperties:
    @PROPERTY
    @given(
        n=st.integers(0, 5),
        t=st.integers(1, 6),
        seed=_SEEDS,
        special=st.sampled_from([None, np.nan, np.inf, -1e30]),
    )
    def test_write_read_round_trip(self, n, t, seed, special):
        rng = np.random.default_rng(seed)
        xy = rng.normal(0, 500, (n, t, 2)).astype(np.float32)
        if special is not None and n:
            xy[rng.integers(n), rng.integers(t)] = special  # tracks may hold anything
        score = rng.uniform(-3, 3, (n, t)).astype(np.float32)
        tracks = Tracks(xy, score > 0, score)
        queries = Queries(
            t=rng.integers(0, t, n),
            xy=rng.uniform(-0.5, 100, (n, 2)),
            group=rng.choice([TOOL, TISSUE, UNKNOWN], n),
        )
        with _folder() as folder:
            write_tracks(folder / "tracks.npz", tracks, queries)
            back, back_queries = read_tracks(folder / "tracks.npz")
        np.testing.assert_array_equal(back.xy, tracks.xy)
        np.testing.assert_array_equal(back.occluded, tracks.occluded)
        np.testing.assert_array_equal(back.occlusion_score, tracks.occlusion_score)
        np.testing.assert_array_equal(back_queries.t, queries.t)
        np.testing.assert_array_equal(back_queries.xy, queries.xy)
        np.testing.assert_array_equal(back_queries.group, queries.group)

    @PROPERTY
    @given(data=st.data())
    def test_damaged_tracks_file_is_a_tapkit_error(self, data):
        tracks = Tracks(np.zeros((2, 3, 2), np.float32), np.zeros((2, 3), bool))
        queries = Queries(t=[0, 1], xy=[[1.0, 2.0], [3.0, 4.0]])
        with _folder() as folder:
            path = write_tracks(folder / "tracks.npz", tracks, queries)
            path.write_bytes(data.draw(_damaged(path.read_bytes())))
            back = _read_or_tapkit_error(lambda: read_tracks(path))
        if back is not None:  # damage the zip format does not see (e.g. in a name field)
            assert back[0].xy.shape == (2, 3, 2) and len(back[1]) == 2


@st.composite
def _surgicalmotion_annotation(draw: Callable) -> dict:
    """A valid SurgicalMotion annotation dict of random size (queries inside the frame)."""
    t, h, w = draw(st.integers(2, 5)), draw(st.integers(2, 10)), draw(st.integers(2, 10))
    rng = np.random.default_rng(draw(_SEEDS))
    annotation: dict = {"video": rng.integers(0, 256, (1, t, h, w, 3), dtype=np.uint8)}
    for group in ("tools", "tissue"):
        n = draw(st.integers(0, 3))
        xy = rng.uniform(-20, 40, (1, n, t, 2)).astype(np.float32)  # tracks may leave the frame
        xy[rng.random((1, n, t)) < 0.2] = -1.0  # the dataset's out-of-view mark
        query_t = rng.integers(0, t, n)
        tyx = np.stack(
            [query_t, rng.uniform(-0.5, h - 0.5, n), rng.uniform(-0.5, w - 0.5, n)], axis=-1
        )
        annotation[group] = {
            "query_points": tyx[None].astype(np.float32),
            "target_points": xy,
            "occluded": rng.random((1, n, t)) < 0.3,
            "trackgroup": np.arange(n)[None],
        }
    return annotation


def _write_annotation(path: Path, annotation: dict) -> Path:
    if path.suffix == ".npz":
        np.savez(path, **annotation_to_npz_dict(annotation))
    else:
        path.write_bytes(pickle.dumps(annotation))
    return path


class TestSurgicalMotionAnnotationProperties:
    @PROPERTY
    @given(annotation=_surgicalmotion_annotation(), suffix=st.sampled_from([".pkl", ".npz"]))
    def test_round_trip(self, annotation, suffix):
        with _folder() as folder:
            path = _write_annotation(folder / f"seq{suffix}", annotation)
            truth, video = read_surgicalmotion_annotation(path)
        np.testing.assert_array_equal(video, annotation["video"][0])
        parts = [annotation[g] for g in ("tools", "tissue")]
        tyx = np.concatenate([p["query_points"][0] for p in parts])
        np.testing.assert_allclose(truth.queries.to_tyx(), tyx, atol=1e-4)
        groups = [TOOL] * parts[0]["occluded"].shape[1] + [TISSUE] * parts[1]["occluded"].shape[1]
        assert truth.queries.group.tolist() == groups
        xy = np.concatenate([p["target_points"][0] for p in parts])
        out = (xy[..., 0] < 0) & (xy[..., 1] < 0)  # the reader's out-of-view rule
        assert np.isnan(truth.tracks.xy[out]).all()
        np.testing.assert_array_equal(truth.tracks.xy[~out], xy[~out])
        occluded = np.concatenate([p["occluded"][0] for p in parts]) | out
        np.testing.assert_array_equal(truth.tracks.occluded, occluded)

    @PROPERTY
    @given(annotation=_surgicalmotion_annotation(), data=st.data())
    def test_structural_damage_is_a_tapkit_error(self, annotation, data):
        group = data.draw(st.sampled_from(["tools", "tissue"]))
        key = data.draw(st.sampled_from(["query_points", "target_points", "occluded"]))
        damage = data.draw(
            st.sampled_from(["drop", "reshape", "strings", "scalar", "outside", "group"])
        )
        if damage == "drop":
            del annotation[group][key]
        elif damage == "reshape":
            annotation[group][key] = annotation[group][key].reshape(-1)
        elif damage == "strings":
            annotation[group][key] = annotation[group][key].astype(str)
        elif damage == "scalar":
            annotation[group][key] = "not an array"
        elif damage == "outside":
            annotation["tools"]["query_points"] = np.array([[[0, 1e4, 0.0]]], np.float32)
            annotation["tools"]["target_points"] = np.zeros((1, 1, annotation["video"].shape[1], 2))
            annotation["tools"]["occluded"] = np.zeros((1, 1, annotation["video"].shape[1]), bool)
        else:
            annotation[group] = [1, 2, 3]
        with _folder() as folder:
            path = _write_annotation(folder / "seq.pkl", annotation)
            with pytest.raises(TapkitError):
                read_surgicalmotion_annotation(path)

    @PROPERTY
    @given(annotation=_surgicalmotion_annotation(), data=st.data())
    def test_damaged_bytes_are_tapkit_errors(self, annotation, data):
        suffix = data.draw(st.sampled_from([".pkl", ".npz"]))
        with _folder() as folder:
            path = _write_annotation(folder / f"seq{suffix}", annotation)
            path.write_bytes(data.draw(_damaged(path.read_bytes())))
            _read_or_tapkit_error(lambda: read_surgicalmotion_annotation(path))


@st.composite
def _tapvid_entry(draw: Callable) -> dict:
    """A valid TAP-Vid entry of random size; every track is visible at least once."""
    t, h, w, n = (
        draw(st.integers(2, 6)),
        draw(st.integers(2, 10)),
        draw(st.integers(2, 10)),
        draw(st.integers(1, 4)),
    )
    rng = np.random.default_rng(draw(_SEEDS))
    occluded = rng.random((n, t)) < 0.4
    occluded[np.arange(n), rng.integers(0, t, n)] = False
    return {
        "video": rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8),
        "points": rng.uniform(0, 1, (n, t, 2)).astype(np.float32),
        "occluded": occluded,
    }


def _write_tapvid(path: Path, content: dict) -> Path:
    if path.suffix == ".npz":
        np.savez(path, **tapvid_to_npz_dict(content))
    else:
        path.write_bytes(pickle.dumps(content))
    return path


class TestTapVidProperties:
    @PROPERTY
    @given(entry=_tapvid_entry(), suffix=st.sampled_from([".pkl", ".npz"]))
    def test_round_trip_first_mode(self, entry, suffix):
        with _folder() as folder:
            clip = read_tapvid(_write_tapvid(folder / f"davis{suffix}", {"v": entry}))
        t, h, w = entry["video"].shape[:3]
        np.testing.assert_array_equal(clip.frames, entry["video"])
        pixels = normalised_to_pixels(entry["points"], (w, h))
        np.testing.assert_array_equal(clip.truth.tracks.xy, pixels)
        np.testing.assert_array_equal(clip.truth.tracks.occluded, entry["occluded"])
        first = np.argmax(~entry["occluded"], axis=1)
        assert clip.queries.t.tolist() == first.tolist()
        np.testing.assert_allclose(clip.queries.xy, pixels[np.arange(len(first)), first])

    @PROPERTY
    @given(entry=_tapvid_entry(), data=st.data())
    def test_structural_damage_is_a_tapkit_error(self, entry, data):
        key = data.draw(st.sampled_from(["video", "points", "occluded"]))
        damage = data.draw(st.sampled_from(["drop", "reshape", "strings", "scalar", "outside"]))
        if damage == "drop":
            del entry[key]
        elif damage == "reshape":
            entry[key] = entry[key].reshape(-1)
        elif damage == "strings":
            entry[key] = entry[key].astype(str)
        elif damage == "scalar":
            entry[key] = None
        else:
            entry["occluded"][:] = False
            entry["points"][0, 0] = (0.5, 1.5)  # queried at frame 0, below the frame
        with _folder() as folder:
            path = _write_tapvid(folder / "davis.pkl", {"v": entry})
            with pytest.raises(TapkitError):
                read_tapvid(path)

    @PROPERTY
    @given(entry=_tapvid_entry(), data=st.data())
    def test_damaged_bytes_are_tapkit_errors(self, entry, data):
        suffix = data.draw(st.sampled_from([".pkl", ".npz"]))
        with _folder() as folder:
            path = _write_tapvid(folder / f"davis{suffix}", {"v": entry})
            path.write_bytes(data.draw(_damaged(path.read_bytes())))
            _read_or_tapkit_error(lambda: read_tapvid(path))


class TestFrameReaderProperties:
    @PROPERTY
    @given(junk=_junk(), t=st.integers(1, 3), h=st.integers(1, 6), w=st.integers(1, 6))
    def test_random_bytes_in_a_frame_are_tapkit_errors(self, junk, t, h, w):
        with _folder() as folder:
            for i in range(t + 1):
                assert cv2.imwrite(str(folder / f"{i:05d}.png"), np.zeros((h, w, 3), np.uint8))
            (folder / f"{t:05d}.png").write_bytes(junk)
            frames = _read_or_tapkit_error(lambda: read_frames_or_video(folder)[0])
        if frames is not None:  # only a file with a real image signature may decode
            assert _signed(junk)
            assert frames.dtype == np.uint8 and frames.shape == (t + 1, h, w, 3)

    @PROPERTY
    @given(data=st.data(), h=st.integers(1, 6), w=st.integers(1, 6), seed=_SEEDS)
    def test_damaged_png_frame_is_a_tapkit_error(self, data, h, w, seed):
        frames = np.random.default_rng(seed).integers(0, 256, (2, h, w, 3), dtype=np.uint8)
        with _folder() as folder:
            for i, frame in enumerate(frames):
                assert cv2.imwrite(str(folder / f"{i}.png"), frame)
            path = folder / "1.png"
            path.write_bytes(data.draw(_damaged(path.read_bytes())))
            out = _read_or_tapkit_error(lambda: read_frames(folder))
        if out is not None:  # damage a decoder tolerates (e.g. in an ancillary chunk)
            assert out.shape == (2, h, w, 3)

    @PROPERTY
    @given(junk=_junk())
    def test_random_bytes_as_a_video_file_are_tapkit_errors(self, junk):
        with _folder() as folder:
            path = folder / "clip.mp4"
            path.write_bytes(junk)
            with pytest.raises(TapkitError):
                read_frames_or_video(path)


@pytest.mark.parametrize("reader", ["tapvid", "surgicalmotion"])
def test_keys_of_mixed_types_are_reported_not_sorted_into_a_type_error(tmp_path, reader):
    path = tmp_path / "mixed.pkl"
    if reader == "tapvid":
        path.write_bytes(pickle.dumps({"v": {b"video": 1, "points": 2}}))
        with pytest.raises(TapkitError, match="has no 'video'"):
            read_tapvid(path)
    else:
        path.write_bytes(pickle.dumps({b"tools": 1, "tissue": 2}))
        with pytest.raises(TapkitError, match="no 'tools' key"):
            read_surgicalmotion_annotation(path)
