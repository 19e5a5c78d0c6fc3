"""tapkit.progress: rate and ETA lines in a batch job, the listener, and the switch."""

from __future__ import annotations

import logging

import pytest

import tapkit.progress as progress_module
from tapkit.progress import Progress, format_duration, listening


@pytest.fixture
def clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(progress_module, "_clock", lambda: now[0])
    return now


def test_lines_with_rate_and_eta_without_a_terminal(clock, caplog):
    caplog.set_level(logging.INFO, logger="tapkit.progress")
    with Progress(100, "train", "step") as bar:  # pytest's stderr is not a terminal
        for _ in range(10):
            clock[0] += 1.0
            bar.update(10)
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "train: 10/100 steps (10 %), 10.0 steps/s, elapsed 1s, ETA 9s"
    assert lines[-1].startswith("train: 100/100 steps (100 %)")
    assert len(lines) == 10


def test_disabled_is_silent_but_the_listener_still_hears(clock, caplog):
    caplog.set_level(logging.INFO, logger="tapkit.progress")
    heard = []
    with listening(lambda *args: heard.append(args)), Progress(4, "track", "point",
                                                                enabled=False) as bar:
        clock[0] += 2.0
        bar.update(2)
    assert not caplog.records
    assert heard == [("track", 2, 4, 2.0)]


def test_a_failing_listener_does_not_stop_the_run(clock, caplog):
    def broken(*args):
        raise RuntimeError("boom")

    with listening(broken), Progress(2, "train", "step", enabled=False) as bar:
        bar.update(1)
    assert "boom" in caplog.text


def test_durations():
    assert format_duration(75) == "1m15s"
    assert format_duration(7300) == "2h01m"
    assert format_duration(float("inf")) == "unknown"


def test_inference_reports_every_point():
    torch = pytest.importorskip("torch")
    from tapkit.engine.config import RenderConfig
    from tapkit.engine.inference import track_points
    from tests.engine.test_inference import identity_model

    heard = []
    with listening(lambda *args: heard.append(args[:3])):
        track_points(identity_model(), torch.rand(5, 2) * 16, torch.zeros(5, dtype=torch.long),
                     4, 16, 16, RenderConfig(samples_per_ray=4), batch_size=2, progress=False)
    assert heard == [("track", 2, 5), ("track", 4, 5), ("track", 5, 5)]
