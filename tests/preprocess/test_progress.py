"""Progress without a terminal: periodic log lines with done/total, rate and ETA."""

from __future__ import annotations

import io
import logging
import re
import sys

import pytest

from tapkit.preprocess import PreprocessConfig, preprocess
from tapkit.preprocess import progress as pair_progress_module
from tapkit.preprocess import stage as stage_module
from tapkit.progress import format_duration

CONFIG = PreprocessConfig(batch_pairs=2)
LINE = re.compile(r"^(flow|chain|match): (\d+)/(\d+) pairs \(\d+ %\), [\d.]+ pairs/s, .*ETA ")


class _NotATerminal(io.StringIO):
    def isatty(self) -> bool:
        return False


@pytest.fixture
def stderr(monkeypatch):
    """stderr as a batch job has it (a file, not a terminal), captured to check it stays empty."""
    stream = _NotATerminal()
    monkeypatch.setattr(sys, "stderr", stream)
    return stream


def progress_lines(caplog) -> list[re.Match]:
    return [
        m
        for r in caplog.records
        if r.name == stage_module.__name__ and (m := LINE.match(r.getMessage()))
    ]


class TestProgressLog:
    def test_without_a_terminal_each_stage_logs_every_tenth(
        self, clip, make_flow, make_matcher, tmp_path, caplog, stderr
    ):
        caplog.set_level(logging.INFO, logger=stage_module.__name__)
        preprocess(clip, make_flow(clip.frames), make_matcher(clip.frames), None, CONFIG, tmp_path)
        lines = progress_lines(caplog)
        flow = [m for m in lines if m[1] == "flow"]
        total = int(flow[0][3])
        assert total == clip.num_frames * (clip.num_frames - 1)
        # 56 ordered pairs, one every 10 % (5 pairs) or more: 10-12 lines, the last one 56/56.
        assert 10 <= len(flow) <= 12
        assert flow[-1][2] == flow[-1][3]
        done = [int(m[2]) for m in flow]
        assert done == sorted(done)
        assert {m[1] for m in lines} == {"flow", "chain", "match"}
        assert "ETA" in caplog.text and "pairs/s" in caplog.text
        assert stderr.getvalue() == ""  # no bar written to a non-terminal

    def test_a_slow_stage_logs_every_30_seconds(
        self, clip, make_flow, tmp_path, caplog, stderr, monkeypatch
    ):
        # A clock that moves 31 s per reading: every update is past the 30 s interval.
        ticks = iter(range(0, 10**6, 31))
        monkeypatch.setattr(pair_progress_module, "_clock", lambda: float(next(ticks)))
        caplog.set_level(logging.INFO, logger=stage_module.__name__)
        config = PreprocessConfig(batch_pairs=2, chain=False, max_interval=1)
        preprocess(clip, make_flow(clip.frames), None, None, config, tmp_path)
        flow = [m for m in progress_lines(caplog) if m[1] == "flow"]
        total = 2 * (clip.num_frames - 1)
        assert [int(m[2]) for m in flow] == list(range(1, total + 1))
        assert "ETA" in caplog.text

    def test_progress_false_is_silent(self, clip, make_flow, tmp_path, caplog, stderr):
        caplog.set_level(logging.INFO, logger=stage_module.__name__)
        preprocess(clip, make_flow(clip.frames), None, None, CONFIG, tmp_path, progress=False)
        assert progress_lines(caplog) == []
        assert stderr.getvalue() == ""

    def test_resumed_stage_counts_from_what_is_on_disk(
        self, clip, make_flow, tmp_path, caplog, stderr
    ):
        failing = make_flow(clip.frames, fail_after=20)
        with pytest.raises(RuntimeError):
            preprocess(clip, failing, None, None, CONFIG, tmp_path, progress=False)
        caplog.set_level(logging.INFO, logger=stage_module.__name__)
        preprocess(clip, make_flow(clip.frames), None, None, CONFIG, tmp_path)
        flow = [m for m in progress_lines(caplog) if m[1] == "flow"]
        assert int(flow[0][2]) > 20  # starts above the 20 pairs already stored
        assert flow[-1][2] == flow[-1][3]

    @pytest.mark.parametrize(("seconds", "text"), [(5, "5s"), (65, "1m05s"), (3600 + 120, "1h02m")])
    def test_duration(self, seconds, text):
        assert format_duration(seconds) == text
