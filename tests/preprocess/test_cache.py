"""The preprocessing cache: resume after an interrupt, invalidation by inputs, layout."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tapkit.preprocess import PreprocessConfig, preprocess
from tapkit.preprocess.pairs import flow_schedule
from tapkit.types import Clip

CONFIG = PreprocessConfig(batch_pairs=2, min_match_interval=2)


def assert_same(a, b):
    assert a.flow_pairs() == b.flow_pairs()
    assert np.array_equal(a.pair_stats(), b.pair_stats())
    for i, j in a.flow_pairs():
        x, y = a.flow(i, j), b.flow(i, j)
        assert np.array_equal(x.flow, y.flow)
        assert np.array_equal(x.cycle_valid, y.cycle_valid)
        assert np.array_equal(x.occluded_reliable, y.occluded_reliable)
        assert x.chained == y.chained
    for i in range(a.num_frames):
        assert np.array_equal(a.count_map(i), b.count_map(i))
    assert a.match_pairs() == b.match_pairs()
    for i, j in a.match_pairs():
        assert np.array_equal(a.matches(i, j).xy_j, b.matches(i, j).xy_j)


class TestResume:
    def test_interrupted_run_continues_where_it_stopped(
        self, clip, make_flow, make_matcher, tmp_path
    ):
        total = flow_schedule(clip.num_frames, CONFIG).flow_calls
        failing = make_flow(clip.frames, wrong_beyond=3, fail_after=20)
        with pytest.raises(RuntimeError, match="interrupted"):
            preprocess(
                clip,
                failing,
                make_matcher(clip.frames),
                None,
                CONFIG,
                tmp_path / "resumed",
                progress=False,
            )
        assert len(failing.pairs) == 20

        resumed_flow = make_flow(clip.frames, wrong_beyond=3)
        resumed = preprocess(
            clip,
            resumed_flow,
            make_matcher(clip.frames),
            None,
            CONFIG,
            tmp_path / "resumed",
            progress=False,
        )
        # batch_pairs=2 is one unordered pair per call, so exactly the 20 finished pairs are
        # skipped and no pair is computed twice.
        assert len(resumed_flow.pairs) == total - 20
        assert resumed.computed["flow_pairs"] == total - 20
        assert not set(resumed_flow.pairs) & set(failing.pairs)

        fresh = preprocess(
            clip,
            make_flow(clip.frames, wrong_beyond=3),
            make_matcher(clip.frames),
            None,
            CONFIG,
            tmp_path / "fresh",
            progress=False,
        )
        assert_same(resumed, fresh)

    def test_complete_cache_is_reused(self, clip, make_flow, make_matcher, tmp_path):
        preprocess(
            clip,
            make_flow(clip.frames),
            make_matcher(clip.frames),
            None,
            CONFIG,
            tmp_path,
            progress=False,
        )
        flow, matcher = make_flow(clip.frames), make_matcher(clip.frames)
        again = preprocess(clip, flow, matcher, None, CONFIG, tmp_path, progress=False)
        assert flow.pairs == [] and matcher.calls == 0
        assert again.computed == {"flow_pairs": 0, "chain_pairs": 0, "match_pairs": 0}

    def test_interrupted_matching_resumes(self, clip, make_flow, make_matcher, tmp_path):
        with pytest.raises(KeyboardInterrupt):
            failing = make_matcher(clip.frames, fail_after=5)
            preprocess(
                clip, make_flow(clip.frames), failing, None, CONFIG, tmp_path, progress=False
            )
        matcher = make_matcher(clip.frames)
        supervision = preprocess(
            clip, make_flow(clip.frames), matcher, None, CONFIG, tmp_path, progress=False
        )
        assert matcher.calls == len(supervision.match_pairs()) - 5

    def test_no_temporary_files_are_left(self, clip, make_flow, tmp_path):
        failing = make_flow(clip.frames, fail_after=7)
        with pytest.raises(RuntimeError):
            preprocess(clip, failing, None, None, CONFIG, tmp_path, progress=False)
        assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


class TestInvalidation:
    def run(self, clip, tmp_path, config=CONFIG, matcher=True, **flow_options):
        flow = self.make_flow(clip.frames, **flow_options)
        match = self.make_matcher(clip.frames) if matcher else None
        supervision = preprocess(clip, flow, match, None, config, tmp_path, progress=False)
        return supervision, flow, match

    @pytest.fixture(autouse=True)
    def _fakes(self, make_flow, make_matcher):
        self.make_flow, self.make_matcher = make_flow, make_matcher

    def test_a_changed_pixel_recomputes(self, clip, tmp_path):
        first, _, _ = self.run(clip, tmp_path)
        frames = clip.frames.copy()
        frames[3, 10, 10, 0] ^= 1
        changed = Clip(clip.name, frames, clip.masks)
        second, flow, _ = self.run(changed, tmp_path)
        assert flow.pairs and second.cache_dir != first.cache_dir

    def test_a_changed_config_field_recomputes(self, clip, tmp_path):
        first, _, _ = self.run(clip, tmp_path)
        second, flow, _ = self.run(clip, tmp_path, dataclasses.replace(CONFIG, cycle_threshold=2))
        assert flow.pairs and second.cache_dir != first.cache_dir

    def test_a_changed_flow_component_recomputes(self, clip, tmp_path):
        self.run(clip, tmp_path)
        _, flow, _ = self.run(clip, tmp_path, wrong_beyond=4)  # describe() differs
        assert flow.pairs

    def test_batch_size_does_not_recompute(self, clip, tmp_path):
        self.run(clip, tmp_path)
        _, flow, _ = self.run(clip, tmp_path, dataclasses.replace(CONFIG, batch_pairs=8))
        assert flow.pairs == []

    def test_matcher_options_recompute_matches_only(self, clip, tmp_path):
        self.run(clip, tmp_path)
        config = dataclasses.replace(CONFIG, min_match_interval=4)
        supervision, flow, matcher = self.run(clip, tmp_path, config)
        assert flow.pairs == [] and matcher.calls == len(supervision.match_pairs()) > 0

    def test_masks_have_their_own_key(self, clip, tmp_path):
        from tapkit.builtin.config import FileMasksConfig
        from tapkit.builtin.mask_files import FileMasks

        provider = FileMasks(FileMasksConfig())
        flow = self.make_flow(clip.frames)
        first = preprocess(clip, flow, None, provider, CONFIG, tmp_path, progress=False)
        assert np.array_equal(first.masks, clip.masks)
        other = Clip(clip.name, clip.frames, ~clip.masks)
        flow = self.make_flow(clip.frames)
        second = preprocess(other, flow, None, provider, CONFIG, tmp_path, progress=False)
        assert flow.pairs == [] and np.array_equal(second.masks, ~clip.masks)


class TestLayout:
    def test_manifest_and_files(self, clip, make_flow, tmp_path):
        import json

        supervision = preprocess(
            clip, make_flow(clip.frames), None, None, CONFIG, tmp_path, progress=False
        )
        manifest = json.loads((supervision.cache_dir / "manifest.json").read_text())
        assert manifest["complete"] and manifest["num_frames"] == clip.num_frames
        assert manifest["key"]["format_version"] >= 1
        assert manifest["key"]["frames"]  # the frames hash is part of the key
        assert len(list((supervision.cache_dir / "direct").glob("*.npz"))) == len(
            supervision.flow_pairs()
        )

    def test_progress_off_and_not_a_tty_print_nothing(self, clip, make_flow, tmp_path, capsys):
        preprocess(clip, make_flow(clip.frames), None, None, CONFIG, tmp_path / "a", progress=False)
        preprocess(
            clip, make_flow(clip.frames), None, None, CONFIG, tmp_path / "b", progress=True
        )  # pytest's captured stderr is not a terminal
        captured = capsys.readouterr()
        assert captured.err == "" and captured.out == ""
