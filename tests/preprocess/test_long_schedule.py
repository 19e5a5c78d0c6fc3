"""Long clips (issue 17): ``preprocess.schedule=auto`` keeps all pairs on short clips and a
bounded window on long ones, the match budget follows the length, and the cache keys of
explicit configs are what they were."""

from __future__ import annotations

import dataclasses
import math

import pytest

from tapkit.preprocess import cache as c
from tapkit.preprocess.config import PreprocessConfig, resolve_for_clip
from tapkit.preprocess.matches import match_schedule
from tapkit.preprocess.pairs import flow_calls, flow_schedule


class FakeFlow:
    """A weight-free flow supervisor for the key documents."""

    def __init__(self) -> None:
        self.config = None

    def describe(self) -> dict:
        return {"name": "fake"}


@pytest.mark.parametrize("frames", [2, 8, 40, 60])
def test_auto_is_every_pair_on_short_clips(frames):
    auto = flow_schedule(frames, PreprocessConfig())
    every = flow_schedule(frames, PreprocessConfig(schedule="all"))
    assert auto == every
    assert auto.flow_calls == frames * (frames - 1)
    assert resolve_for_clip(PreprocessConfig(), frames).schedule == "all"


NO_ANCHORS = PreprocessConfig(anchor_intervals=None)


@pytest.mark.parametrize("frames", [61, 100, 200, 500])
def test_auto_is_the_bounded_window_on_long_clips(frames):
    config = resolve_for_clip(NO_ANCHORS, frames)
    assert (config.schedule, config.max_interval, config.match_max_interval) == ("window", 32, 32)
    schedule = flow_schedule(frames, NO_ANCHORS)
    assert schedule == flow_schedule(frames, PreprocessConfig(schedule="window", max_interval=32))
    assert schedule.max_interval == 32 and schedule.anchors == ()
    assert max(abs(i - j) for i, j in schedule.direct + schedule.chained_only) == 32
    # Every pair up to 32 frames apart has flow, direct or chained, and nothing further.
    assert schedule.stored_pairs == sum(2 * (frames - d) for d in range(1, 33))


@pytest.mark.parametrize(("frames", "anchors"), [
    (61, (48,)), (100, (48, 64, 96)), (200, (48, 64, 96, 128, 192)),
    (500, (48, 64, 96, 128, 192, 256, 384)),
])
def test_long_clips_get_anchor_intervals_beyond_the_window(frames, anchors):
    """By default a long clip also gets direct flow (never chained) at a few intervals past the
    window, so frames further apart than 32 are tied; nothing else changes."""
    schedule = flow_schedule(frames, PreprocessConfig())
    window = flow_schedule(frames, NO_ANCHORS)
    assert schedule.anchors == anchors and schedule.max_interval == 32
    assert schedule.longest_interval == anchors[-1]
    assert schedule.chained_only == window.chained_only
    added = set(schedule.direct) - set(window.direct)
    assert {abs(i - j) for i, j in added} == set(anchors)
    assert len(added) == sum(2 * (frames - a) for a in anchors)
    assert flow_calls(frames, PreprocessConfig()) == schedule.flow_calls
    assert set(window.direct) <= set(schedule.direct)


def test_explicit_anchor_intervals_apply_to_any_window():
    schedule = flow_schedule(100, PreprocessConfig(schedule="window", max_interval=8,
                                                   anchor_intervals=[4, 20, 150]))
    # 4 is inside the window (already dense), 150 is past the clip: only 20 is an anchor.
    assert schedule.anchors == (20,) and schedule.max_interval == 8
    assert {abs(i - j) for i, j in schedule.direct} == {1, 2, 3, 4, 6, 8, 20}
    # "auto" adds nothing to an explicit schedule (MFT's window keeps its pairs and key).
    explicit = PreprocessConfig(schedule="window", max_interval=8)
    assert flow_schedule(100, explicit).anchors == ()


def test_auto_grows_linearly_where_all_pairs_grow_quadratically():
    calls = {t: flow_calls(t, NO_ANCHORS) for t in (100, 200, 400)}
    stored = {t: flow_schedule(t, NO_ANCHORS).stored_pairs for t in (100, 200, 400)}
    # Differences are constant: linear in T (20 direct and 64 stored pairs per extra frame).
    assert calls[400] - calls[200] == 2 * (calls[200] - calls[100]) == 2 * 100 * 20
    assert stored[400] - stored[200] == 2 * (stored[200] - stored[100]) == 2 * 100 * 64
    assert flow_calls(400, PreprocessConfig(schedule="all")) == 400 * 399
    # The anchors add O(T log T): two intervals per doubling of the clip past the window.
    for frames in (200, 500, 1000, 2000):
        anchors = 2 * math.ceil(math.log2(frames / 32))
        assert flow_calls(frames, PreprocessConfig()) <= 2 * frames * (10 + anchors)


def test_an_explicit_max_interval_and_threshold_are_honoured():
    config = resolve_for_clip(PreprocessConfig(max_interval=12), 100)
    assert (config.schedule, config.max_interval, config.match_max_interval) == ("window", 12, 12)
    config = resolve_for_clip(PreprocessConfig(all_pairs_max_frames=120), 100)
    assert config.schedule == "all" and config.max_interval is None
    config = resolve_for_clip(PreprocessConfig(match_max_interval=50), 100)
    assert config.match_max_interval == 50


@pytest.mark.parametrize("schedule", ["all", "window"])
def test_an_explicit_schedule_is_left_as_it_is(schedule):
    config = PreprocessConfig(schedule=schedule, matcher_pairs="budget", match_budget=17)
    assert resolve_for_clip(config, 300) is config


def test_resolving_twice_changes_nothing():
    for frames in (40, 100):
        once = resolve_for_clip(PreprocessConfig(match_budget_per_frame=7.5), frames)
        assert resolve_for_clip(once, frames) == once


def test_the_match_budget_follows_the_length_and_stays_in_the_window():
    config = PreprocessConfig(matcher_pairs="budget", match_budget_per_frame=7.5)
    assert resolve_for_clip(config, 40).match_budget == 300
    assert resolve_for_clip(config, 200).match_budget == 1500
    short, long = match_schedule(40, config), match_schedule(200, config)
    assert len(short) == 300 and max(abs(i - j) for i, j in short) == 39
    assert len(long) == 1500 and min(abs(i - j) for i, j in long) == 2
    # Within the window, and at the anchor intervals (the pairs beyond it that have flow).
    assert {abs(i - j) for i, j in long} == set(range(2, 33)) | {48, 64, 96, 128, 192}
    plain = match_schedule(200, dataclasses.replace(config, anchor_intervals=None))
    assert max(abs(i - j) for i, j in plain) == 32


def test_resolved_auto_has_the_key_of_the_explicit_config_it_stands_for():
    flow = FakeFlow()
    short = resolve_for_clip(PreprocessConfig(), 40)
    assert (c.key_of(c.flow_key_document("f", flow, short))
            == c.key_of(c.flow_key_document("f", flow, PreprocessConfig(schedule="all"))))
    long = resolve_for_clip(NO_ANCHORS, 100)
    window = PreprocessConfig(schedule="window", max_interval=32)
    assert (c.key_of(c.flow_key_document("f", flow, long))
            == c.key_of(c.flow_key_document("f", flow, window)))
    # ... and the match keys differ where the matched pairs do (within the window or not).
    assert (c.key_of(c.match_key_document(flow, long))
            != c.key_of(c.match_key_document(flow, window)))


def test_an_explicit_config_hashes_the_fields_it_always_had():
    """The new fields (the length rules, an unset match_max_interval) are not in the key:
    an explicit schedule's cache written before they existed is found again."""
    config = PreprocessConfig(schedule="all", matcher_pairs="budget", match_budget=300)
    flow_fields = c.flow_key_document("f", FakeFlow(), config)["preprocess"]
    match_fields = c.match_key_document(FakeFlow(), config)["preprocess"]
    new = {"all_pairs_max_frames", "match_budget_per_frame", "match_max_interval",
           "anchor_intervals", "chain_threads"}
    assert not new & (set(flow_fields) | set(match_fields))
    old = {f.name for f in dataclasses.fields(PreprocessConfig)} - new - {"batch_pairs"}
    assert set(flow_fields) | set(match_fields) == old
    assert flow_fields["schedule"] == "all" and match_fields["match_budget"] == 300


def test_an_unresolved_config_is_never_hashed():
    with pytest.raises(ValueError, match="resolve"):
        c.flow_key_document("f", FakeFlow(), PreprocessConfig())
    with pytest.raises(ValueError, match="resolve"):
        c.match_key_document(FakeFlow(), PreprocessConfig(schedule="all",
                                                          match_budget_per_frame=2.0))


@pytest.mark.parametrize(("field", "value"), [
    ("schedule", "sometimes"), ("all_pairs_max_frames", 0), ("match_budget_per_frame", 0.0),
    ("match_max_interval", 0), ("anchor_intervals", "sometimes"), ("anchor_intervals", [1]),
])
def test_bad_values_fail_at_construction(field, value):
    with pytest.raises(ValueError, match=f"preprocess.{field}"):
        PreprocessConfig(**{field: value})
