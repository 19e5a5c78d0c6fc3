"""Sparse labels: the real horsejump-high clip, and files written here."""

from __future__ import annotations

import numpy as np
import pytest

from tapkit.data.sparse import read_sparse, read_sparse_tracks
from tapkit.errors import DataError


def _write_sparse(folder, helpers, t=6, n=3):
    helpers.write_frame_folder(folder / "color", helpers.random_frames(t, 10, 12), ".png")
    masks = np.zeros((t, 10, 12), bool)
    masks[:, 2:5, 3:7] = True
    helpers.write_masks(folder / "masks", masks)
    rng = np.random.default_rng(0)
    annotated = np.zeros(t, bool)
    annotated[::2] = True
    xy = rng.uniform(1, 9, (n, t, 2)).astype(np.float32)
    occluded = np.zeros((n, t), bool)
    occluded[1, 2] = True
    xy[:, ~annotated] = np.nan
    xy[occluded] = np.nan
    tyx = np.stack([np.zeros(n), xy[:, 0, 1], xy[:, 0, 0]], -1).astype(np.float32)
    np.savez(
        folder / "tracks.npz",
        target_points=xy,
        occluded=occluded,
        annotated=annotated,
        query_points=tyx,
    )
    return xy, occluded, annotated, masks


class TestReadSparse:
    def test_written(self, tmp_path, helpers):
        xy, occluded, annotated, masks = _write_sparse(tmp_path / "clip", helpers)
        clip = read_sparse(tmp_path / "clip")
        assert clip.name == "clip" and clip.frames.shape == (6, 10, 12, 3)
        np.testing.assert_array_equal(clip.masks, masks)
        truth = clip.truth
        np.testing.assert_array_equal(truth.tracks.xy, xy)
        # Annotated frames: visible points and the hidden one (labelled as hidden).
        expected = annotated[None] & (np.isfinite(xy).all(-1) | occluded)
        np.testing.assert_array_equal(truth.labelled, expected)
        assert truth.labelled[1, 2] and truth.tracks.occluded[1, 2]
        assert clip.queries is truth.queries

    def test_stride(self, tmp_path, helpers):
        _write_sparse(tmp_path / "clip", helpers)
        clip = read_sparse(tmp_path / "clip", stride=2)
        assert clip.num_frames == 3 and clip.truth.labelled.all(axis=0)[[0, 2]].all()

    def test_a_stride_that_drops_every_label_says_so(self, tmp_path, helpers):
        """Labels on frames 0, 2, 4; stride 3 keeps 0 and 3: only the query frame is
        labelled, so nothing is scored, and the run says why instead of a bare NaN."""
        from types import SimpleNamespace

        from tapkit.pipeline.stages import format_summary, score
        from tapkit.types import Tracks

        _write_sparse(tmp_path / "clip", helpers)
        clip = read_sparse(tmp_path / "clip", stride=3)
        truth = clip.truth
        tracks = Tracks(xy=truth.tracks.xy.copy(), occluded=truth.tracks.occluded.copy())
        data = SimpleNamespace(kind="sparse", stride=3, max_frames=None)
        eval_config = SimpleNamespace(protocol="tapvid_first", oob_rule="fixed",
                                      temporal_coherence=False)
        scores = score(clip, tracks, eval_config, data)
        assert scores["counts"]["all"]["evaluated"] == 0
        assert "data.stride=3" in scores["unscored"] and "clip" in scores["unscored"]
        metrics = {"method": "m", "sequence": "clip", "components": {}, "timing": {},
                   **scores}
        assert scores["unscored"] in format_summary(metrics, tmp_path)
        # With every frame kept, the same labels are scored and no reason is given.
        full = read_sparse(tmp_path / "clip")
        tracks = Tracks(xy=full.truth.tracks.xy.copy(), occluded=full.truth.tracks.occluded.copy())
        assert "unscored" not in score(full, tracks, eval_config,
                                       SimpleNamespace(kind="sparse", stride=1, max_frames=None))

    def test_horsejump_high(self, real_data):
        folder = real_data / "horsejump-high"
        if not folder.is_dir():
            pytest.skip(f"{folder} not present")
        clip = read_sparse(folder)
        assert clip.frames.shape == (50, 480, 854, 3) and clip.masks.shape == (50, 480, 854)
        truth = clip.truth
        assert truth.tracks.xy.shape == (20, 50, 2) and len(truth.queries) == 20
        raw = np.load(folder / "tracks.npz")
        assert int(raw["annotated"].sum()) == 10
        # 200 labelled entries on the 10 annotated frames: 169 visible, 31 hidden.
        assert int(truth.labelled.sum()) == 200
        assert int((truth.labelled & ~truth.tracks.occluded).sum()) == 169
        np.testing.assert_allclose(truth.queries.to_tyx(), raw["query_points"], atol=1e-4)

    def test_horsejump_static_baseline_matches_readme(self, real_data):
        """README: staying at the query scores AJ 0.018 / delta 0.038 / OA 0.828 (256x256).

        Those numbers need the hidden joints labelled (as hidden): with labelled = annotated &
        finite, OA would be 1.0 and AJ 0.020. The README's OA counts every annotated frame but
        the query's (the 'strided' set); under query-first it is 0.866.
        """
        folder = real_data / "horsejump-high"
        if not folder.is_dir():
            pytest.skip(f"{folder} not present")
        from tapkit.eval import score_tracks

        clip = read_sparse(folder)
        truth = clip.truth
        static = np.repeat(truth.queries.xy[:, None], clip.num_frames, axis=1)
        expected_oa = {"tapvid_first": 0.866, "surgmotion_paper": 0.828}
        for protocol, oa in expected_oa.items():
            scores = score_tracks(
                static,
                np.zeros(static.shape[:2], bool),
                truth.tracks.xy,
                truth.tracks.occluded,
                truth.queries.to_tyx(),
                (clip.width, clip.height),
                labelled=truth.labelled,
                protocol=protocol,
            )["all"]
            assert scores["occlusion_accuracy"] == pytest.approx(oa, abs=1e-3)
            assert scores["average_jaccard"] == pytest.approx(0.018, abs=1e-3)
            assert scores["average_pts_within_thresh"] == pytest.approx(0.038, abs=1e-3)


class TestSparseErrors:
    def test_missing_folder(self, tmp_path):
        with pytest.raises(DataError, match="does not exist"):
            read_sparse(tmp_path / "nope")

    def test_missing_key_and_bad_shape(self, tmp_path, helpers):
        _write_sparse(tmp_path / "clip", helpers)
        path = tmp_path / "clip" / "tracks.npz"
        arrays = dict(np.load(path))
        np.savez(path, **{k: v for k, v in arrays.items() if k != "annotated"})
        with pytest.raises(DataError, match="missing key 'annotated'") as info:
            read_sparse(tmp_path / "clip")
        assert "tracks.npz" in str(info.value)
        np.savez(path, **{**arrays, "occluded": arrays["occluded"][:, :3]})
        with pytest.raises(DataError, match="'occluded' has shape"):
            read_sparse_tracks(path)

    def test_frame_count_mismatch(self, tmp_path, helpers):
        _write_sparse(tmp_path / "clip", helpers, t=6)
        (tmp_path / "clip" / "color" / "00005.png").unlink()
        with pytest.raises(DataError, match="covers 6 frames but the folder has 5"):
            read_sparse(tmp_path / "clip")


class TestSparseQueriesAndFrames:
    def test_query_outside_the_frame(self, tmp_path, helpers):
        _write_sparse(tmp_path / "clip", helpers)
        path = tmp_path / "clip" / "tracks.npz"
        arrays = dict(np.load(path))
        arrays["query_points"][2] = (0, 4.0, 40.0)  # x=40 in a 12-px-wide frame
        np.savez(path, **arrays)
        with pytest.raises(DataError, match=r"query 2 at \(x=40, y=4\) is outside") as info:
            read_sparse(tmp_path / "clip")
        assert "tracks.npz" in str(info.value)

    def test_gap_in_frames(self, tmp_path, helpers):
        _write_sparse(tmp_path / "clip", helpers, t=6)
        (tmp_path / "clip" / "color" / "00003.png").unlink()
        with pytest.raises(DataError, match="frame number 3 is missing"):
            read_sparse(tmp_path / "clip")
