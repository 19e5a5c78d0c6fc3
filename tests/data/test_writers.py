"""tracks.npz and JSON writers, and atomic writes that leave nothing behind on failure."""

from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

from tapkit.data import atomic
from tapkit.data.atomic import atomic_write_bytes
from tapkit.data.writers import TRACKS_KEYS, read_tracks, write_json, write_tracks
from tapkit.errors import DataError
from tapkit.types import Queries, Tracks


def _tracks_and_queries(n=4, t=5):
    rng = np.random.default_rng(0)
    tracks = Tracks(rng.uniform(0, 50, (n, t, 2)), rng.random((n, t)) > 0.7, rng.random((n, t)))
    queries = Queries(
        t=rng.integers(0, t, n), xy=rng.uniform(0, 50, (n, 2)), group=[1, 0, -1, 1][:n]
    )
    return tracks, queries


class TestTracksFile:
    def test_exact_keys_dtypes_shapes(self, tmp_path):
        tracks, queries = _tracks_and_queries()
        write_tracks(tmp_path / "tracks.npz", tracks, queries)
        with np.load(tmp_path / "tracks.npz", allow_pickle=False) as npz:
            assert sorted(npz.files) == sorted(TRACKS_KEYS)
            assert npz["tracks"].dtype == np.float32 and npz["tracks"].shape == (4, 5, 2)
            assert npz["occluded"].dtype == bool and npz["occluded"].shape == (4, 5)
            assert npz["occlusion_score"].dtype == np.float32
            assert npz["query_points"].dtype == np.float32 and npz["query_points"].shape == (4, 3)
            assert npz["group"].dtype == np.int8 and npz["group"].tolist() == [1, 0, -1, 1]
            # (t, y, x) at the boundary.
            np.testing.assert_allclose(npz["query_points"][:, 1], queries.xy[:, 1])
            np.testing.assert_allclose(npz["query_points"][:, 0], queries.t)

    def test_round_trip(self, tmp_path):
        tracks, queries = _tracks_and_queries()
        write_tracks(tmp_path / "tracks.npz", tracks, queries)
        t2, q2 = read_tracks(tmp_path / "tracks.npz")
        np.testing.assert_array_equal(t2.xy, tracks.xy)
        np.testing.assert_array_equal(t2.occluded, tracks.occluded)
        np.testing.assert_array_equal(t2.occlusion_score, tracks.occlusion_score)
        np.testing.assert_array_equal(q2.t, queries.t)
        np.testing.assert_array_equal(q2.xy, queries.xy)
        np.testing.assert_array_equal(q2.group, queries.group)

    def test_mismatched_counts(self, tmp_path):
        tracks, queries = _tracks_and_queries()
        with pytest.raises(ValueError, match="4 tracks but 2 queries"):
            write_tracks(tmp_path / "tracks.npz", tracks, queries.subset(np.arange(2)))

    def test_read_errors(self, tmp_path):
        with pytest.raises(DataError, match="does not exist"):
            read_tracks(tmp_path / "none.npz")
        np.savez(tmp_path / "bad.npz", tracks=np.zeros((2, 3, 2)))
        with pytest.raises(DataError, match="has no 'occluded'"):
            read_tracks(tmp_path / "bad.npz")
        (tmp_path / "junk.npz").write_bytes(b"junk")
        with pytest.raises(DataError, match="cannot read tracks file .*junk.npz"):
            read_tracks(tmp_path / "junk.npz")


class TestJson:
    def test_numpy_and_paths(self, tmp_path):
        obj = {
            "aj": np.float32(0.25),
            "n": np.int64(3),
            "v": np.arange(3),
            "ok": np.bool_(True),
            "p": tmp_path,
            "nan": float("nan"),
            "t": (1, 2),
        }
        write_json(tmp_path / "m.json", obj)
        text = (tmp_path / "m.json").read_text()
        assert text.endswith("\n") and '\n  "aj": 0.25' in text  # pretty: 2-space indent
        back = json.loads(text)
        assert back["n"] == 3 and back["v"] == [0, 1, 2] and back["ok"] is True
        assert back["p"] == str(tmp_path) and np.isnan(back["nan"]) and back["t"] == [1, 2]

    def test_unserialisable_leaves_no_file(self, tmp_path):
        with pytest.raises(TypeError):
            write_json(tmp_path / "m.json", {"x": object()})
        assert list(tmp_path.iterdir()) == []


class TestAtomicWrites:
    def test_enospc_on_replace_leaves_nothing(self, tmp_path, monkeypatch):
        def no_space(src, dst):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(atomic.os, "replace", no_space)
        tracks, queries = _tracks_and_queries()
        with pytest.raises(DataError, match="disk may be full") as info:
            write_tracks(tmp_path / "tracks.npz", tracks, queries)
        assert "tracks.npz" in str(info.value)
        assert list(tmp_path.iterdir()) == []  # no temp file, no half file

    def test_enospc_during_write_keeps_previous_content(self, tmp_path, monkeypatch):
        target = tmp_path / "metrics.json"
        write_json(target, {"old": 1})

        def no_space(fd):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(atomic.os, "fsync", no_space)
        with pytest.raises(DataError, match="disk may be full"):
            write_json(target, {"new": 2})
        assert json.loads(target.read_text()) == {"old": 1}
        assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]

    def test_other_oserror_names_file(self, tmp_path, monkeypatch):
        def denied(src, dst):
            raise OSError(errno.EACCES, "Permission denied")

        monkeypatch.setattr(atomic.os, "replace", denied)
        with pytest.raises(DataError, match="could not write .*x.bin: Permission denied"):
            atomic_write_bytes(tmp_path / "x.bin", b"data")
        assert list(tmp_path.iterdir()) == []

    def test_creates_folder_and_replaces(self, tmp_path):
        target = tmp_path / "run" / "x.bin"
        atomic_write_bytes(target, b"one")
        atomic_write_bytes(target, b"two")
        assert target.read_bytes() == b"two" and os.listdir(target.parent) == ["x.bin"]


class TestPermissions:
    """Outputs get the mode of any new file (0o666 less the umask), not mkstemp's 0600."""

    @pytest.fixture
    def umask(self):
        def set_umask(mask: int) -> None:
            os.umask(mask)

        previous = os.umask(0o022)
        yield set_umask
        os.umask(previous)

    @pytest.mark.parametrize("mask", [0o022, 0o027, 0o002])
    def test_run_outputs_follow_the_umask(self, tmp_path, umask, mask):
        umask(mask)
        tracks, queries = _tracks_and_queries()
        write_tracks(tmp_path / "tracks.npz", tracks, queries)
        write_json(tmp_path / "metrics.json", {"x": 1})
        atomic_write_bytes(tmp_path / "x.bin", b"data")
        reference = tmp_path / "plain.txt"
        reference.write_text("made by open()")
        for name in ("tracks.npz", "metrics.json", "x.bin"):
            mode = (tmp_path / name).stat().st_mode & 0o777
            assert mode == 0o666 & ~mask == reference.stat().st_mode & 0o777, (name, oct(mode))

    def test_replacing_a_file_also_gets_the_normal_mode(self, tmp_path, umask):
        umask(0o022)
        target = tmp_path / "metrics.json"
        target.write_text("{}")
        target.chmod(0o600)
        write_json(target, {"x": 1})
        assert target.stat().st_mode & 0o777 == 0o644

    def test_the_umask_is_read_without_being_changed(self, umask):
        umask(0o027)
        assert atomic._current_umask() == 0o027
        assert os.umask(0o027) == 0o027
