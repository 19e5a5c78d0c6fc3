"""The Supervision API: flows, validity, counts, matches and their flow check, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tapkit.preprocess import MissingPairError, PairFlow, PreprocessConfig, Supervision, preprocess
from tapkit.types import Matches


@pytest.fixture
def supervision(clip, make_flow, make_matcher, tmp_path) -> Supervision:
    config = PreprocessConfig(
        schedule="window", window_intervals=[1, 2], max_interval=5, min_match_interval=3
    )
    return preprocess(
        clip,
        make_flow(clip.frames),
        make_matcher(clip.frames),
        None,
        config,
        tmp_path,
        progress=False,
    )


class TestSupervision:
    def test_sizes_and_pairs(self, supervision, clip):
        assert (supervision.num_frames, supervision.height, supervision.width) == (
            clip.num_frames,
            clip.height,
            clip.width,
        )
        pairs = supervision.flow_pairs()
        assert all(1 <= abs(i - j) <= 5 for i, j in pairs)
        assert len(pairs) == sum(2 * (8 - d) for d in range(1, 6))

    def test_pair_flow_types(self, supervision):
        pair = supervision.flow(2, 3)
        assert isinstance(pair, PairFlow)
        assert pair.flow.dtype == np.float32 and pair.flow.shape == (40, 56, 2)
        assert pair.cycle_valid.dtype == bool and pair.occluded_reliable.dtype == bool
        assert not supervision.flow(0, 4).occluded_reliable.any()  # only |i - j| < 3

    def test_missing_pair_is_a_clear_error(self, supervision):
        assert not supervision.has_flow(0, 7)
        with pytest.raises(MissingPairError, match=r"no flow for frame pair \(0, 7\)"):
            supervision.flow(0, 7)
        with pytest.raises(LookupError):
            supervision.flow(3, 3)

    def test_counts_match_the_masks(self, supervision):
        stats = supervision.pair_stats()
        assert stats.dtype == np.int64 and stats.shape == (8, 8)
        assert (np.diag(stats) == 0).all() and stats[0, 7] == 0
        for i in range(8):
            total = np.zeros((40, 56), np.float32)
            for j in range(8):
                if supervision.has_flow(i, j):
                    valid = supervision.flow(i, j).valid
                    assert stats[i, j] == valid.sum()
                    total += valid
            count = supervision.count_map(i)
            assert count.dtype == np.float32 and np.array_equal(count, total)

    def test_valid_mask_without_the_flow(self, supervision):
        for i, j in [(0, 1), (0, 4), (5, 3)]:
            assert np.array_equal(supervision.valid_mask(i, j), supervision.flow(i, j).valid)

    def test_matches_pass_the_flow_check(self, supervision):
        pairs = supervision.match_pairs()
        assert pairs and min(abs(i - j) for i, j in pairs) == 3
        matches = supervision.matches(0, 4)  # has (chained) flow: wrong matches dropped
        expected = matches.xy_i + 4 * np.array([1.5, -0.5], np.float32)
        assert np.allclose(matches.xy_j, expected)
        far = supervision.matches(0, 7)  # no flow beyond max_interval: all kept, wrong too
        assert not np.allclose(far.xy_j, far.xy_i + 7 * np.array([1.5, -0.5], np.float32))

    def test_no_matches_for_unmatched_pairs(self, supervision):
        assert (
            isinstance(supervision.matches(0, 1), Matches) and len(supervision.matches(0, 1)) == 0
        )

    def test_components(self, supervision):
        assert supervision.components["flow"]["name"] == "translation"
        assert supervision.components["mask"] == {"name": "none"}
        assert supervision.masks is None


class TestWithoutMatcher:
    def test_empty_matches(self, clip, make_flow, tmp_path):
        supervision = preprocess(
            clip, make_flow(clip.frames), None, None, PreprocessConfig(), tmp_path, progress=False
        )
        assert supervision.match_pairs() == [] and len(supervision.matches(0, 5)) == 0
        assert supervision.components["matcher"] == {"name": "none"}

    def test_flow_check_off_keeps_everything(self, clip, make_flow, make_matcher, tmp_path):
        config = PreprocessConfig(match_flow_check=False)
        supervision = preprocess(
            clip,
            make_flow(clip.frames),
            make_matcher(clip.frames),
            None,
            config,
            tmp_path,
            progress=False,
        )
        matches = supervision.matches(0, 4)
        assert len(matches) == len(make_matcher(clip.frames)(clip.frames[0], clip.frames[4]))


class TestEdgeCases:
    def test_single_frame_clip(self, clip, make_flow, tmp_path):
        from tapkit.types import Clip

        one = Clip("one", clip.frames[:1], clip.masks[:1])
        supervision = preprocess(
            one, make_flow(clip.frames), None, None, PreprocessConfig(), tmp_path, progress=False
        )
        assert supervision.flow_pairs() == [] and supervision.pair_stats().shape == (1, 1)
        assert supervision.count_map(0).sum() == 0

    def test_frames_must_be_uint8_rgb(self, clip, make_flow, tmp_path):
        from tapkit.errors import DataError
        from tapkit.types import Clip

        bad = Clip("bad", clip.frames.astype(np.float32))
        with pytest.raises(DataError, match="uint8"):
            preprocess(bad, make_flow(clip.frames), None, None, PreprocessConfig(), tmp_path)

    def test_mask_errors_come_before_any_flow(self, clip, make_flow, tmp_path):
        from tapkit.builtin.config import FileMasksConfig
        from tapkit.builtin.mask_files import FileMasks
        from tapkit.errors import DataError
        from tapkit.types import Clip

        flow = make_flow(clip.frames)
        no_masks = Clip("nomasks", clip.frames)
        with pytest.raises(DataError, match="mask=none"):
            preprocess(
                no_masks,
                flow,
                None,
                FileMasks(FileMasksConfig()),
                PreprocessConfig(),
                tmp_path,
                progress=False,
            )
        assert flow.pairs == []


def test_anchor_pairs_have_direct_flow_and_are_never_chained(clip, make_flow, make_matcher,
                                                             tmp_path):
    """An anchor interval beyond the dense window gets the supervisor's own flow (no chained
    file exists for it), its validity is the cycle check's, and the counts and matches see it."""
    config = PreprocessConfig(schedule="window", window_intervals=[1, 2], max_interval=3,
                              anchor_intervals=[6], min_match_interval=2, match_max_interval=3)
    supervision = preprocess(clip, make_flow(clip.frames), make_matcher(clip.frames), None,
                             config, tmp_path, progress=False)
    assert supervision.manifest["anchor_intervals"] == [6]
    assert supervision.has_flow(0, 6) and supervision.has_flow(7, 1)
    assert not supervision.has_flow(0, 4) and not supervision.has_flow(0, 7)
    anchor = supervision.flow(0, 6)
    assert not anchor.chained
    np.testing.assert_allclose(anchor.flow, np.broadcast_to([9.0, -3.0], anchor.flow.shape))
    assert np.array_equal(anchor.valid, supervision.valid_mask(0, 6))
    assert anchor.valid.mean() > 0.5  # the translation is cycle-consistent
    assert supervision.pair_stats()[0, 6] == int(anchor.valid.sum())
    # metrics.json's runtime.supervision says which anchors the run had.
    from tapkit.engine.fit import supervision_record

    assert supervision_record(supervision)["anchor_intervals"] == [6]
    # Matches: within match_max_interval, and at the anchors (pairs with flow to check them).
    assert {abs(i - j) for i, j in supervision.match_pairs()} == {2, 3, 6}


class TestFlowAtPixels:
    """``flow_at`` reads a pair at a few pixels from the memory-mapped file: the same values
    as the whole pair, for direct, chained (some pixels replaced), chained-only and anchor
    pairs."""

    def _check(self, supervision, rng):
        hw = supervision.height * supervision.width
        for i, j in supervision.flow_pairs():
            whole = supervision.flow(i, j)
            for pixels in (rng.integers(0, hw, 97), np.arange(hw)):
                flow, cycle, occluded = supervision.flow_at(i, j, pixels)
                assert flow.dtype == np.float32 and flow.shape == (len(pixels), 2)
                assert np.array_equal(flow, whole.flow.reshape(-1, 2)[pixels])
                assert np.array_equal(cycle, whole.cycle_valid.reshape(-1)[pixels])
                assert np.array_equal(occluded, whole.occluded_reliable.reshape(-1)[pixels])

    def test_every_pair_kind(self, supervision):
        chained = [p for p in supervision.flow_pairs() if supervision.flow(*p).chained]
        assert chained and len(chained) < len(supervision.flow_pairs())
        self._check(supervision, np.random.default_rng(0))

    def test_anchor_pairs(self, clip, make_flow, tmp_path):
        config = PreprocessConfig(schedule="window", window_intervals=[1, 2], max_interval=3,
                                  anchor_intervals=[6])
        supervision = preprocess(clip, make_flow(clip.frames), None, None, config, tmp_path,
                                 progress=False)
        self._check(supervision, np.random.default_rng(1))

    def test_window_and_missing_pair(self, supervision):
        from tapkit.preprocess.window import SupervisionWindow

        window = SupervisionWindow(supervision, 2, 7)
        pixels = np.array([0, 5, 600, 2239])
        got = window.flow_at(1, 3, pixels)
        want = supervision.flow_at(3, 5, pixels)
        assert all(np.array_equal(a, b) for a, b in zip(got, want))
        with pytest.raises(MissingPairError, match=r"\(0, 7\)"):
            supervision.flow_at(0, 7, pixels)
        with pytest.raises(MissingPairError, match="window"):
            window.flow_at(0, 6, pixels)

    def test_damaged_file_is_named_and_removed(self, supervision):
        from tapkit.errors import DataError

        path = supervision.cache_dir / "direct" / "00002_00003.npz"
        path.write_bytes(path.read_bytes()[:1000])
        with pytest.raises(DataError, match="00002_00003.npz"):
            supervision.flow_at(2, 3, np.array([1, 2, 3]))
        assert not path.exists()

    def test_lazy_sampler_reads_pixels_and_equals_preloaded(self, supervision):
        from tapkit.components.loss import Sampling
        from tapkit.engine.config import TrainConfig
        from tapkit.engine.sampling import PairSampler

        frames = np.zeros((8, 40, 56, 3), np.uint8)
        train = TrainConfig(steps=50, pairs_per_step=6, points_per_pair=64, seed=5)
        eager = PairSampler(supervision, frames, train, Sampling(), preload=True)
        lazy = PairSampler(supervision, frames, train, Sampling(), preload=False)
        for index in (0, 7, 49):
            a, b = eager.sample(index), lazy.sample(index)
            assert torch.equal(a.xy_j, b.xy_j) and torch.equal(a.flow_valid, b.flow_valid)
        assert not lazy.flows._cache  # flow_at was used: no whole pair was loaded


def test_chaining_threads_write_the_same_cache(clip, make_flow, tmp_path):
    """Sweeps chained side by side write byte-identical files to one thread's, under the same
    cache key (preprocess.chain_threads changes nothing on disk)."""
    stores = []
    for threads in (1, 3):
        config = PreprocessConfig(schedule="window", window_intervals=[1, 2], max_interval=5,
                                  chain_threads=threads)
        stores.append(preprocess(clip, make_flow(clip.frames), None, None, config,
                                 tmp_path / str(threads), progress=False).cache_dir)
    assert stores[0].name == stores[1].name
    files = sorted(p.name for p in (stores[0] / "chain").iterdir())
    assert files and files == sorted(p.name for p in (stores[1] / "chain").iterdir())
    for name in files:
        assert (stores[0] / "chain" / name).read_bytes() == (stores[1] / "chain" / name).read_bytes()
    with pytest.raises(ValueError, match="chain_threads"):
        PreprocessConfig(chain_threads=0)
