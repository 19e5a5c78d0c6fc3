"""tracks.csv / tracks.json: written by every run, converted by ``python -m tapkit export``,
and read back to exactly what tracks.npz holds."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from tapkit.data.export import (
    CSV_COLUMNS,
    export_run,
    read_tracks_csv,
    read_tracks_json,
    write_tracks_csv,
    write_tracks_json,
)
from tapkit.data.writers import read_tracks, write_tracks
from tapkit.errors import DataError
from tapkit.types import Queries, Tracks


def _example(n=3, t=4, seed=0):
    rng = np.random.default_rng(seed)
    xy = (rng.random((n, t, 2)) * [320, 256]).astype(np.float32)
    xy[1, 2] = np.nan  # a position the tracker did not give
    occluded = rng.random((n, t)) > 0.5
    score = rng.random((n, t)).astype(np.float32)
    queries = Queries(t=[0, 2, 3], xy=xy[[0, 1, 2], [0, 2, 3]].copy(), group=[1, 0, -1])
    queries.xy[1] = [10.25, 20.5]
    return Tracks(xy, occluded, score), queries


def _assert_same(a: tuple[Tracks, Queries], b: tuple[Tracks, Queries]) -> None:
    np.testing.assert_allclose(a[0].xy, b[0].xy, atol=1e-4)  # NaN == NaN here
    np.testing.assert_array_equal(a[0].occluded, b[0].occluded)
    np.testing.assert_allclose(a[0].occlusion_score, b[0].occlusion_score, atol=1e-6)
    np.testing.assert_array_equal(a[1].t, b[1].t)
    np.testing.assert_allclose(a[1].xy, b[1].xy, atol=1e-4)
    np.testing.assert_array_equal(a[1].group, b[1].group)


def test_csv_rows_columns_and_coordinates(tmp_path):
    tracks, queries = _example()
    write_tracks_csv(tmp_path / "tracks.csv", tracks, queries)
    with (tmp_path / "tracks.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == 3 * 4
    row = rows[1 * 4 + 3]  # point 1, frame 3: points in order, then frames
    assert (row["point"], row["frame"]) == ("1", "3")
    assert float(row["x"]) == pytest.approx(tracks.xy[1, 3, 0], abs=1e-4)  # x first
    assert float(row["y"]) == pytest.approx(tracks.xy[1, 3, 1], abs=1e-4)
    assert row["occluded"] == str(int(tracks.occluded[1, 3]))
    assert row["group"] == "0" and row["query_frame"] == "2"
    assert rows[1 * 4 + 2]["x"] == "nan"


def test_csv_and_json_round_trip(tmp_path):
    original = _example()
    write_tracks_csv(tmp_path / "t.csv", *original)
    write_tracks_json(tmp_path / "t.json", *original)
    _assert_same(read_tracks_csv(tmp_path / "t.csv"), original)
    _assert_same(read_tracks_json(tmp_path / "t.json"), original)
    document = json.loads((tmp_path / "t.json").read_text())  # strict JSON: NaN is null
    assert document["points"][1]["x"][2] is None


def test_export_run_converts_tracks_npz(tmp_path):
    original = _example()
    write_tracks(tmp_path / "tracks.npz", *original)
    _assert_same(read_tracks_csv(export_run(tmp_path, "csv")), original)
    _assert_same(read_tracks_json(export_run(tmp_path, "json", tmp_path / "o.json")), original)
    _assert_same(read_tracks(export_run(tmp_path, "npz", tmp_path / "copy.npz")), original)


@pytest.mark.parametrize(("fmt", "make_dir", "fragment"), [
    ("csv", False, "does not exist"),
    ("xls", True, "unknown export format 'xls'"),
    ("csv", True, "tracks.npz"),  # a folder that is not a run
])
def test_export_run_bad_input(tmp_path, fmt, make_dir, fragment):
    run_dir = tmp_path / "run"
    if make_dir:
        run_dir.mkdir()
    with pytest.raises(DataError, match=fragment.replace(".", r"\.")):
        export_run(run_dir, fmt)


def test_a_truncated_csv_is_one_clear_error(tmp_path):
    write_tracks_csv(tmp_path / "t.csv", *_example())
    lines = (tmp_path / "t.csv").read_text().splitlines()
    (tmp_path / "t.csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataError, match="truncated"):
        read_tracks_csv(tmp_path / "t.csv")


def test_the_export_command(tmp_path):
    from tests.test_cli import assert_clean_error, tapkit

    original = _example()
    write_tracks(tmp_path / "tracks.npz", *original)
    done = tapkit("export", str(tmp_path), "--format", "json", "--out", str(tmp_path / "x.json"))
    assert done.returncode == 0, done.stderr
    _assert_same(read_tracks_json(tmp_path / "x.json"), original)
    for args, fragment in ((["export", str(tmp_path / "nope")], "does not exist"),
                           (["export", str(tmp_path), "--format", "xls"], "csv | json | npz")):
        bad = tapkit(*args)
        assert bad.returncode == 2
        assert_clean_error(bad, fragment)
