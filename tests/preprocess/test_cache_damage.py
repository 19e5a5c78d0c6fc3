"""A damaged cache heals: a truncated or altered entry of any kind (direct flow, chained flow,
matches, counts.npz, count_maps.npy, masks) is found, named in a warning and computed again,
or, where only a full read shows the damage, is deleted with a DataError naming it, so the
rerun recomputes it. Never a BadZipFile or mmap error (issue 14)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tapkit.errors import DataError
from tapkit.preprocess import PreprocessConfig, preprocess


def assert_same(a, b):
    assert a.flow_pairs() == b.flow_pairs()
    assert np.array_equal(a.pair_stats(), b.pair_stats())
    for i, j in a.flow_pairs():
        x, y = a.flow(i, j), b.flow(i, j)
        assert np.array_equal(x.flow, y.flow) and np.array_equal(x.valid, y.valid)
    for i in range(a.num_frames):
        assert np.array_equal(a.count_map(i), b.count_map(i))
    assert a.match_pairs() == b.match_pairs()
    for i, j in a.match_pairs():
        assert np.array_equal(a.matches(i, j).xy_j, b.matches(i, j).xy_j)

CONFIG = PreprocessConfig(batch_pairs=2, min_match_interval=2)


class _Masks:
    """A mask provider: a fixed square, cheap."""

    config = None

    def __call__(self, clip):
        masks = np.zeros(clip.frames.shape[:3], bool)
        masks[:, 4:12, 4:12] = True
        return masks

    def describe(self):
        return {"name": "square"}


def _run(clip, make_flow, make_matcher, root):
    return preprocess(clip, make_flow(clip.frames), make_matcher(clip.frames), _Masks(), CONFIG,
                      root, progress=False)


def _entries(root):
    """One file of each kind the cache holds."""
    flow_dir = next(root.glob("*/flow-*"))
    return {
        "direct": sorted((flow_dir / "direct").glob("*.npz"))[3],
        "chain": sorted((flow_dir / "chain").glob("*.npz"))[5],
        "matches": sorted(next(flow_dir.glob("matches-*")).glob("0*.npz"))[1],
        "counts": flow_dir / "counts.npz",
        "count_maps": flow_dir / "count_maps.npy",
        "masks": next(root.glob("*/masks-*.npz")),
    }


@pytest.mark.parametrize("kind", ["direct", "chain", "matches", "counts", "count_maps", "masks"])
@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_a_truncated_entry_is_recomputed_with_a_warning(
        clip, make_flow, make_matcher, tmp_path, caplog, kind, how):
    fresh = _run(clip, make_flow, make_matcher, tmp_path / "fresh")
    _run(clip, make_flow, make_matcher, tmp_path / "cache")
    path = _entries(tmp_path / "cache")[kind]
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if how == "truncated" else b"")
    with caplog.at_level(logging.WARNING):
        healed = _run(clip, make_flow, make_matcher, tmp_path / "cache")
    assert str(path) in caplog.text and "recomputing" in caplog.text
    assert path.read_bytes() == data  # computed again, identical
    assert_same(healed, fresh)
    assert np.array_equal(healed.masks, fresh.masks)


@pytest.mark.parametrize("kind", ["direct", "chain", "matches", "counts"])
def test_damage_only_a_full_read_sees_is_a_data_error_then_the_rerun_heals(
        clip, make_flow, make_matcher, tmp_path, kind):
    """Same size, altered bytes (the zip CRC fails on reading): a DataError naming the file,
    which is deleted; the rerun computes it again."""
    fresh = _run(clip, make_flow, make_matcher, tmp_path / "fresh")
    _run(clip, make_flow, make_matcher, tmp_path / "cache")
    path = _entries(tmp_path / "cache")[kind]
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle - 8: middle + 8] = bytes(16)[::-1] if data[middle] else b"\xff" * 16
    path.write_bytes(bytes(data))
    supervision = _run(clip, make_flow, make_matcher, tmp_path / "cache")
    with pytest.raises(DataError, match=str(path).replace("/", ".")):
        _read_everything(supervision)
    assert not path.exists()
    healed = _run(clip, make_flow, make_matcher, tmp_path / "cache")
    assert_same(healed, fresh)


def _read_everything(supervision):
    supervision.pair_stats()
    for i, j in supervision.flow_pairs():
        supervision.flow(i, j)
    for i, j in supervision.match_pairs():
        supervision.matches(i, j)
    for i in range(supervision.num_frames):
        supervision.count_map(i)
