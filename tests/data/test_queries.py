"""Query sources: files, grids, annotation; validation against the clip."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tapkit.data.queries import annotation_queries, grid_queries, read_queries, validate_queries
from tapkit.errors import DataError
from tapkit.types import TISSUE, TOOL, UNKNOWN, Clip, Queries


class TestReadQueries:
    def test_npy_tyx(self, tmp_path):
        np.save(tmp_path / "q.npy", np.array([[0, 5.0, 7.5], [3, 1.0, 2.0]]))
        q = read_queries(tmp_path / "q.npy", num_frames=4, size=(10, 8))
        assert q.t.tolist() == [0, 3] and q.xy.tolist() == [[7.5, 5.0], [2.0, 1.0]]
        assert (q.group == UNKNOWN).all()

    def test_npy_with_group_column(self, tmp_path):
        np.save(tmp_path / "q.npy", np.array([[0, 5, 7, 1], [1, 1, 2, 0]], np.float32))
        assert read_queries(tmp_path / "q.npy").group.tolist() == [TOOL, TISSUE]

    def test_text_file(self, tmp_path):
        (tmp_path / "q.txt").write_text("# t y x\n0 1 2\n1, 3, 4  # second\n\n")
        q = read_queries(tmp_path / "q.txt", num_frames=2, size=(5, 5))
        assert q.xy.tolist() == [[2.0, 1.0], [4.0, 3.0]]

    def test_frame_edges_are_inside(self, tmp_path):
        np.save(tmp_path / "q.npy", np.array([[0, -0.5, -0.5], [1, 7.5, 9.5]]))
        assert len(read_queries(tmp_path / "q.npy", num_frames=2, size=(10, 8))) == 2

    @pytest.mark.parametrize(
        "rows, match",
        [
            ([[0, 1, 2], [9, 1, 2]], "query 1 is at frame t=9"),
            ([[0, 1, 2], [-1, 1, 2]], "query 1 is at frame t=-1"),
            ([[0, 1, 20.0]], r"query 0 at \(x=20, y=1\) is outside the 10x8 frame"),
            ([[0, 8.6, 2]], r"query 0 at \(x=2, y=8.6\) is outside"),
            ([[0, np.nan, 2]], "query 0 at .* is outside"),
            ([[0.5, 1, 2]], "not an integer frame index"),
            ([[0, 1, 2, 5]], "query 0 has group 5;"),
        ],
    )
    def test_bad_values_name_file_index_and_value(self, tmp_path, rows, match):
        np.save(tmp_path / "q.npy", np.array(rows, dtype=np.float64))
        with pytest.raises(DataError, match=match) as info:
            read_queries(tmp_path / "q.npy", num_frames=4, size=(10, 8))
        assert "q.npy" in str(info.value)

    @pytest.mark.parametrize("array", [np.zeros((3, 2)), np.zeros(3), np.array([["a", "b", "c"]])])
    def test_bad_shape(self, tmp_path, array):
        np.save(tmp_path / "q.npy", array)
        with pytest.raises(DataError, match="expected \\[N, 3\\]"):
            read_queries(tmp_path / "q.npy")

    def test_missing_and_unreadable(self, tmp_path):
        with pytest.raises(DataError, match="does not exist"):
            read_queries(tmp_path / "nope.npy")
        (tmp_path / "q.txt").write_text("0 1 2\n0 1\n")
        with pytest.raises(DataError, match="cannot read query file"):
            read_queries(tmp_path / "q.txt")
        (tmp_path / "q.npy").write_bytes(b"garbage")
        with pytest.raises(DataError, match="cannot read query file .*q.npy"):
            read_queries(tmp_path / "q.npy")


class TestGridQueries:
    def test_centred_grid(self):
        q = grid_queries((320, 256), step=16)
        xs, ys = np.unique(q.xy[:, 0]), np.unique(q.xy[:, 1])
        assert len(xs) == 19 and len(ys) == 15
        assert xs[0] == 15 and 319 - xs[-1] == 16  # margins within a pixel of each other
        assert (np.diff(xs) == 16).all() and (q.t == 0).all() and (q.group == UNKNOWN).all()

    def test_split_by_masks(self):
        masks = np.zeros((3, 32, 32), bool)
        masks[1, :, :16] = True
        q = grid_queries((32, 32), step=8, t=1, masks=masks)
        assert (q.t == 1).all()
        np.testing.assert_array_equal(q.group == TOOL, q.xy[:, 0] < 16)

    def test_from_clip(self):
        masks = np.ones((2, 16, 16), bool)
        clip = Clip("c", np.zeros((2, 16, 16, 3), np.uint8), masks=masks)
        assert (grid_queries(clip, step=8).group == TOOL).all()

    def test_errors(self):
        with pytest.raises(DataError, match="step must be positive"):
            grid_queries((10, 10), step=0)
        with pytest.raises(DataError, match="has no point"):
            grid_queries((10, 10), step=4, margin=6)


def test_annotation_queries():
    clip = Clip("c", np.zeros((2, 4, 4, 3), np.uint8), source="here")
    with pytest.raises(DataError, match="has no annotation"):
        annotation_queries(clip)


@settings(max_examples=60, deadline=None)
@given(
    t=st.integers(1, 20),
    w=st.integers(1, 50),
    h=st.integers(1, 50),
    data=st.data(),
)
def test_property_validation_accepts_exactly_the_frame(t, w, h, data):
    """A query is accepted iff t in [0, T) and (x, y) in [-0.5, W-0.5] x [-0.5, H-0.5]."""
    n = data.draw(st.integers(1, 5))
    ts = data.draw(st.lists(st.integers(-3, t + 3), min_size=n, max_size=n))
    coord = st.floats(-5, 60, allow_nan=False)
    xs = data.draw(st.lists(coord, min_size=n, max_size=n))
    ys = data.draw(st.lists(coord, min_size=n, max_size=n))
    queries = Queries(t=ts, xy=np.stack([xs, ys], axis=1))
    x, y = queries.xy[:, 0], queries.xy[:, 1]  # float32, as validated
    ok = (
        (queries.t >= 0).all()
        and (queries.t < t).all()
        and ((x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)).all()
    )
    if ok:
        assert validate_queries(queries, t, (w, h)) is queries
    else:
        with pytest.raises(DataError, match="query \\d+"):
            validate_queries(queries, t, (w, h))


@pytest.mark.parametrize(
    "old, new",
    [
        (b"(2, 3)", b"(2, 3 "),  # unclosed bracket: tokenize.TokenError inside np.load
        (b"'descr'", b"'descr "),  # broken string: ValueError
        (b"'shape': (2, 3)", b"'shape': (2, 3) + 1"),  # not a literal
    ],
)
def test_damaged_npy_header_is_a_clear_error(tmp_path, old, new):
    path = tmp_path / "q.npy"
    np.save(path, np.zeros((2, 3)))
    data = path.read_bytes()
    assert old in data
    path.write_bytes(data.replace(old, new, 1))
    with pytest.raises(DataError, match="cannot read query file .*q.npy") as info:
        read_queries(path, num_frames=4, size=(10, 8))
    assert "numpy.save" in info.value.hint


def test_huge_and_complex_values_are_refused(tmp_path):
    np.save(tmp_path / "q.npy", np.array([[1e300, 1.0, 2.0]]))
    with pytest.raises(DataError, match="not an integer frame index"):
        read_queries(tmp_path / "q.npy")
    np.save(tmp_path / "c.npy", np.zeros((2, 3), np.complex64))
    with pytest.raises(DataError, match="expected \\[N, 3\\]"):
        read_queries(tmp_path / "c.npy")
