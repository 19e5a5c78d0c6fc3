"""Pair schedules for flow and matches, and their costs."""

from __future__ import annotations

import pytest

from tapkit.preprocess.config import PreprocessConfig
from tapkit.preprocess.matches import match_schedule
from tapkit.preprocess.pairs import flow_calls, flow_schedule


class TestFlowSchedule:
    def test_all_pairs(self):
        schedule = flow_schedule(10, PreprocessConfig())
        assert schedule.flow_calls == 90 and not schedule.chained_only
        assert len(schedule.unordered_direct()) == 45

    def test_window_counts_and_chained_rest(self):
        config = PreprocessConfig(schedule="window", window_intervals=[1, 2, 4])
        schedule = flow_schedule(10, config)
        assert schedule.flow_calls == 2 * (9 + 8 + 6) == flow_calls(10, config)
        assert schedule.stored_pairs == 90
        assert {abs(i - j) for i, j in schedule.direct} == {1, 2, 4}
        assert all(abs(i - j) not in (1, 2, 4) for i, j in schedule.chained_only)

    def test_direct_pairs_are_closed_under_reversal(self):
        for config in (PreprocessConfig(), PreprocessConfig(schedule="window")):
            direct = set(flow_schedule(40, config).direct)
            assert all((j, i) in direct for i, j in direct)

    def test_max_interval(self):
        config = PreprocessConfig(schedule="window", window_intervals=[1, 3], max_interval=4)
        schedule = flow_schedule(10, config)
        assert max(abs(i - j) for i, j in schedule.direct + schedule.chained_only) == 4
        assert flow_schedule(10, PreprocessConfig(max_interval=2)).flow_calls == 2 * (9 + 8)

    def test_window_without_chaining_has_no_chained_pairs(self):
        config = PreprocessConfig(schedule="window", chain=False)
        assert not flow_schedule(20, config).chained_only

    def test_reference_sizes(self):
        assert flow_calls(60, PreprocessConfig()) == 3540
        assert flow_calls(60, PreprocessConfig(schedule="window")) == 984

    def test_window_needs_adjacent_flow(self):
        with pytest.raises(ValueError, match="must include 1"):
            PreprocessConfig(schedule="window", window_intervals=[2, 4])

    def test_single_frame(self):
        schedule = flow_schedule(1, PreprocessConfig())
        assert schedule.flow_calls == 0 and schedule.stored_pairs == 0


class TestMatchSchedule:
    def test_all_distant_pairs(self):
        pairs = match_schedule(10, PreprocessConfig(min_match_interval=3))
        assert len(pairs) == sum(2 * (10 - d) for d in range(3, 10))
        assert min(abs(i - j) for i, j in pairs) == 3

    def test_budget_is_spread_over_intervals(self):
        config = PreprocessConfig(matcher_pairs="budget", match_budget=58, min_match_interval=2)
        pairs = match_schedule(60, config)
        assert len(pairs) == 58 == len(set(pairs))
        assert {abs(i - j) for i, j in pairs} == set(range(2, 60))  # one per interval

    def test_budget_larger_than_the_candidates(self):
        config = PreprocessConfig(matcher_pairs="budget", match_budget=10_000)
        assert match_schedule(12, config) == match_schedule(12, PreprocessConfig())

    def test_budget_covers_both_directions(self):
        config = PreprocessConfig(matcher_pairs="budget", match_budget=200)
        pairs = match_schedule(40, config)
        assert sum(i < j for i, j in pairs) > 60 and sum(i > j for i, j in pairs) > 60
