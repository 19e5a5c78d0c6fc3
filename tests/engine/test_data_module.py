"""Pair and point sampling: curriculum, pair probabilities, split, weights, validity, masks,
determinism (tapkit.engine.schedule, tapkit.engine.sampling)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import FakeSupervision, fake_frames

from tapkit.engine.config import TrainConfig
from tapkit.engine.sampling import PairSampler, PairStream
from tapkit.engine.schedule import lr_decay_period, max_interval, pair_probabilities, pair_weight


class TestSchedule:
    def test_curriculum_matches_reference_and_caps(self):
        # Reference: 20 + step // 2000, capped at F - 1.
        for step in (0, 1999, 2000, 50_000, 100_000):
            assert max_interval(step, 20, 1 / 2000, 250) == 20 + step // 2000
        assert max_interval(100_000, 20, 1 / 2000, 40) == 39
        assert max_interval(0, 20, 0.0, 6) == 5
        assert max_interval(0, 0, 0.0, 6) == 1

    def test_pair_weight(self):
        w = pair_weight(torch.tensor([1, 20, 10]), 20)
        assert w[0] == pytest.approx(1.0)
        assert w[1] == pytest.approx(math.cos(19 / 20 * math.pi / 2), abs=1e-6)
        assert w[1] == pytest.approx(0.078, abs=1e-3)
        assert 0 < w[2] < 1

    def test_adjacent_boost(self):
        t = 9
        stats = torch.ones(t, t)
        available = ~torch.eye(t, dtype=torch.bool)
        prob = pair_probabilities(stats, available, 3, 0.5)
        assert torch.allclose(prob.sum(1), torch.ones(t, dtype=torch.float64))
        # Middle frame: 6 candidates of 1/6 each; the 2 adjacent set to 0.5, renormalised.
        expected_adjacent = 0.5 / (2 * 0.5 + 4 / 6)
        assert prob[4, 3] == pytest.approx(expected_adjacent)
        assert prob[4, 5] == pytest.approx(expected_adjacent)
        assert prob[4, 0] == 0 and prob[4, 4] == 0  # outside the window / itself
        # First frame: one neighbour.
        assert prob[0, 1] == pytest.approx(0.5 / (0.5 + 2 / 3))
        assert pair_probabilities(stats, available, 3, 0.0)[4, 3] == pytest.approx(1 / 6)

    def test_probabilities_follow_stats_and_survive_zero_rows(self):
        stats = torch.tensor([[0, 0, 0], [0, 0, 30], [0, 10, 0]])
        available = torch.tensor([[False, True, True], [True, False, True], [True, True, False]])
        prob = pair_probabilities(stats, available, 2, 0.0)
        assert prob[0].tolist() == [0, 0.5, 0.5]  # all-zero stats: uniform over candidates
        assert prob[1, 2] == pytest.approx(30 / 30)

    def test_lr_decay_period(self):
        assert lr_decay_period(100_000, 0.2) == 20_000
        assert lr_decay_period(3, 0.2) == 1


def _sampler(supervision, train, loss, **kwargs):
    return PairSampler(supervision, fake_frames(supervision), train, loss.sampling, **kwargs)


def _flow_only(loss):
    """``loss`` without match points (a long-term match_fraction of 0)."""
    return loss.replace(long_term={"match_fraction": 0.0})


class TestPairSampler:
    def test_shapes_and_types(self, fake_supervision, test_train, test_loss):
        batch = _sampler(fake_supervision, test_train, test_loss).sample(0)
        b, n = test_train.pairs_per_step, test_train.points_per_pair
        assert batch.xy_i.shape == batch.xy_j.shape == (b, n, 2)
        assert batch.rgb_i.shape == (b, n, 3) and batch.rgb_i.max() <= 1
        for name in ("weight", "flow_valid", "is_match", "tool_i"):
            assert getattr(batch, name).shape == (b, n)
        assert batch.flow_valid.dtype == batch.is_match.dtype == torch.bool
        assert batch.tool_field_j.shape == (b, fake_supervision.height, fake_supervision.width)
        assert (batch.height, batch.width) == (fake_supervision.height, fake_supervision.width)

    def test_intervals_stay_within_curriculum(self, fake_supervision, test_train, test_loss):
        sampler = _sampler(fake_supervision, test_train, test_loss)
        for index in range(0, 40, 3):
            batch = sampler.sample(index)
            interval = (batch.frames_i - batch.frames_j).abs()
            assert (interval >= 1).all()
            assert (interval <= sampler.interval(index)).all()
        assert sampler.interval(10_000) == fake_supervision.num_frames - 1

    def test_only_the_current_intervals_table_is_kept(self, fake_supervision, test_train,
                                                     test_loss):
        # A T x T table per interval would grow with T^2 x intervals on a long clip.
        sampler = _sampler(fake_supervision, test_train, test_loss)
        seen = set()
        for index in range(0, 10_000, 250):
            sampler.sample(index)
            seen.add(sampler.interval(index))
            assert list(sampler._prob_cache) == [sampler.interval(index)]
        assert len(seen) > 1
        # Going back (a resumed run's first batch, a test) recomputes the same table.
        again = _sampler(fake_supervision, test_train, test_loss)
        assert torch.equal(sampler.sample(0).xy_i, again.sample(0).xy_i)

    def test_adjacent_share_of_draws(self, test_loss):
        supervision = FakeSupervision(num_frames=12)
        train = dataclasses.replace(
            _draw_config(), start_interval=11, interval_growth=0.0
        )
        sampler = _sampler(supervision, train, test_loss)
        batches = [sampler.sample(k) for k in range(60)]
        intervals = torch.cat([(b.frames_i - b.frames_j).abs() for b in batches])
        adjacent = (intervals == 1).float().mean().item()
        prob_j, prob_i = sampler.probabilities(11)
        index = torch.arange(12)
        expected = float((prob_i[:, None] * prob_j * ((index[None] - index[:, None]).abs() == 1))
                         .sum())
        assert expected > 0.45
        assert adjacent == pytest.approx(expected, abs=0.06)

    def test_flow_targets_and_validity(self, fake_supervision, test_train, test_loss):
        sampler = _sampler(fake_supervision, test_train, _flow_only(test_loss))
        for index in range(10):
            batch = sampler.sample(index)
            d = (batch.frames_j - batch.frames_i).float()[:, None]
            vx, vy = fake_supervision.velocity
            assert torch.allclose(batch.xy_j[..., 0] - batch.xy_i[..., 0], d * vx)
            assert torch.allclose(batch.xy_j[..., 1] - batch.xy_i[..., 1], d * vy)
            assert (batch.xy_i == batch.xy_i.round()).all()  # pixel centres
            adjacent = ((batch.frames_j - batch.frames_i).abs() == 1)[:, None]
            invalid_column = batch.xy_i[..., 0] >= fake_supervision.width - 4
            expected = adjacent | ~invalid_column  # occluded columns count as valid
            assert torch.equal(batch.flow_valid, expected.expand_as(batch.flow_valid))
            assert not batch.is_match.any()

    def test_pair_weights(self, fake_supervision, test_train, test_loss):
        sampler = _sampler(fake_supervision, test_train, test_loss)
        for index in range(10):
            batch = sampler.sample(index)
            w = pair_weight((batch.frames_j - batch.frames_i).abs(), sampler.interval(index))
            flow_points = ~batch.is_match
            assert torch.allclose(batch.weight[flow_points],
                                  w[:, None].expand_as(batch.weight)[flow_points])
            assert (batch.weight[batch.is_match] == 1).all()  # match_decay off

    def test_no_match_points_without_a_long_term_weight(self, test_train, test_loss):
        # Match points are only supervised by the long-term term: without it (OmniMotion, an
        # ablation row) every point is a flow point.
        supervision = FakeSupervision(num_frames=3, match_counts={(0, 1): 40, (1, 0): 3})
        train = dataclasses.replace(test_train, start_interval=1, interval_growth=0.0)
        off = test_loss.replace(long_term={"value": 0.0})
        sampler = _sampler(supervision, train, off)
        assert sampler.num_match_points == 0
        assert not any(sampler.sample(i).is_match.any() for i in range(10))
        assert _sampler(supervision, train, test_loss).num_match_points == round(
            train.points_per_pair * test_loss.sampling.match_fraction)

    def test_match_split_counts(self, test_train, test_loss):
        # Pairs (0,1)/(1,0) only: 40 matches one way, 3 the other, none for the rest.
        supervision = FakeSupervision(num_frames=3, match_counts={(0, 1): 40, (1, 0): 3})
        train = dataclasses.replace(test_train, start_interval=1, interval_growth=0.0)
        sampler = _sampler(supervision, train, test_loss)
        need = round(train.points_per_pair * test_loss.sampling.match_fraction)
        seen = set()
        for index in range(30):
            batch = sampler.sample(index)
            for b in range(train.pairs_per_step):
                pair = (int(batch.frames_i[b]), int(batch.frames_j[b]))
                seen.add(pair)
                matches = batch.is_match[b]
                if pair in supervision.match_counts:
                    assert matches.sum() == need
                    assert matches[-need:].all()  # flow points first, matches last
                    xy_i, xy_j = batch.xy_i[b, matches], batch.xy_j[b, matches]
                    d = pair[1] - pair[0]
                    assert torch.allclose(xy_j - xy_i, d * torch.tensor(supervision.velocity))
                    assert batch.flow_valid[b, matches].all()
                    unique = len({tuple(p) for p in xy_i.tolist()})
                    if pair == (1, 0):
                        assert unique <= 3  # with replacement
                    else:
                        assert unique == need  # without replacement
                else:
                    assert not matches.any()  # filled with flow points
        assert {(0, 1), (1, 0)} <= seen

    def test_zero_matches_anywhere_does_not_crash(self, test_train, test_loss):
        supervision = FakeSupervision(match_counts={(0, 2): 0, (2, 0): 0})
        sampler = _sampler(supervision, test_train, test_loss)
        assert sampler.num_match_points == 0
        batch = sampler.sample(3)
        assert not batch.is_match.any()

    def test_low_score_matches_are_dropped(self, test_train, test_loss):
        supervision = FakeSupervision(num_frames=3, match_counts={(0, 1): 20})
        train = dataclasses.replace(test_train, match_min_score=0.95)
        assert _sampler(supervision, train, test_loss).num_match_points == 0

    def test_deterministic_by_index(self, fake_supervision, test_train, test_loss):
        a = _sampler(fake_supervision, test_train, test_loss)
        b = _sampler(fake_supervision, test_train, test_loss)
        for index in (0, 5, 17):
            x, y = a.sample(index), b.sample(index)
            for f in dataclasses.fields(x):
                u, v = getattr(x, f.name), getattr(y, f.name)
                assert torch.equal(u, v) if isinstance(u, torch.Tensor) else u == v
        assert not torch.equal(a.sample(1).xy_i, a.sample(2).xy_i)
        other_rank = _sampler(fake_supervision, test_train, test_loss, rank=1)
        assert not torch.equal(a.sample(1).xy_i, other_rank.sample(1).xy_i)

    def test_lazy_equals_preloaded(self, fake_supervision, test_train, test_loss):
        eager = _sampler(fake_supervision, test_train, test_loss, preload=True)
        lazy_supervision = dataclasses.replace(fake_supervision)
        lazy = _sampler(lazy_supervision, dataclasses.replace(test_train, lazy_cache_pairs=3),
                        test_loss, preload=False)
        calls = lazy_supervision.flow_calls
        for index in range(8):
            assert torch.equal(eager.sample(index).xy_j, lazy.sample(index).xy_j)
            assert torch.equal(eager.sample(index).flow_valid, lazy.sample(index).flow_valid)
        assert lazy_supervision.flow_calls > calls  # loaded on demand
        assert len(lazy.flows._cache) <= 3

    def test_count_map_weighting(self, test_loss):
        # Columns with few valid correspondences (the invalid band) are favoured.
        supervision = FakeSupervision(num_frames=6, invalid_columns=8, occluded_columns=0)
        train = dataclasses.replace(_draw_config(), points_per_pair=64)
        sampler = _sampler(supervision, train, _flow_only(test_loss))
        xs = torch.cat([sampler.sample(k).xy_i[..., 0].flatten() for k in range(20)])
        band = (xs >= supervision.width - 8).float().mean().item()
        assert band > 8 / supervision.width * 1.3
        flat = _sampler(supervision, dataclasses.replace(train, count_map_sampling=False),
                        _flow_only(test_loss))
        xs = torch.cat([flat.sample(k).xy_i[..., 0].flatten() for k in range(20)])
        assert (xs >= supervision.width - 8).float().mean().item() == pytest.approx(
            8 / supervision.width, abs=0.05)

    def test_tool_point_share_and_mask_values(self, fake_supervision, test_train, test_loss):
        train = dataclasses.replace(test_train, tool_point_share=0.5)
        sampler = _sampler(fake_supervision, train, _flow_only(test_loss))
        batch = sampler.sample(0)
        assert batch.tool_i.mean() >= 0.5
        masks = torch.from_numpy(fake_supervision.masks)
        x, y = batch.xy_i[..., 0].long(), batch.xy_i[..., 1].long()
        truth = masks[batch.frames_i[:, None], y, x].float()
        assert torch.equal(batch.tool_i, truth)
        # Reference mask loss: frame j's binary mask is the field.
        assert torch.equal(batch.tool_field_j, masks[batch.frames_j].float())

    def test_without_masks(self, test_train, test_loss):
        supervision = FakeSupervision(with_masks=False)
        batch = _sampler(supervision, dataclasses.replace(test_train, tool_point_share=0.5),
                         test_loss).sample(0)
        assert batch.tool_field_j is None and not batch.tool_i.any()

    def test_no_pairs_is_a_clear_error(self, test_train, test_loss):
        supervision = FakeSupervision(num_frames=1)
        with pytest.raises(ValueError, match="no frame pair"):
            _sampler(supervision, test_train, test_loss)


def _draw_config() -> TrainConfig:
    return TrainConfig(pairs_per_step=8, points_per_pair=32, seed=3)


class TestPairStream:
    def test_stream_starts_at_index_and_workers_keep_order(self, fake_supervision, test_train,
                                                           test_loss):
        sampler = _sampler(fake_supervision, test_train, test_loss)
        stream = PairStream(sampler, start=5)
        first = [item[0] for _, item in zip(range(4), stream)]
        assert first == [5, 6, 7, 8]
        loader = torch.utils.data.DataLoader(PairStream(sampler, start=2), batch_size=None,
                                             num_workers=2)
        got = []
        for index, batch in loader:
            got.append((index, batch.xy_i))
            if len(got) == 4:
                break
        assert [g[0] for g in got] == [2, 3, 4, 5]
        for index, xy in got:
            assert torch.equal(xy, sampler.sample(index).xy_i)


def test_sampling_is_cheap(fake_supervision, test_train, test_loss):
    # No timing assertion (CI machines vary); just many draws without error.
    sampler = _sampler(fake_supervision, test_train, test_loss)
    for index in range(50):
        sampler.sample(index)
    assert np.isfinite(sampler.sample(49).xy_j.numpy()).all()


def test_tool_flow_max_interval(fake_supervision, test_train, test_loss):
    train = dataclasses.replace(test_train, tool_point_share=0.5, tool_flow_max_interval=1,
                                start_interval=5)
    sampler = _sampler(fake_supervision, train, _flow_only(test_loss))
    seen_long_tool = False
    for index in range(10):
        batch = sampler.sample(index)
        long = ((batch.frames_j - batch.frames_i).abs() > 1)[:, None].expand_as(batch.tool_i)
        tool = batch.tool_i > 0.5
        assert not batch.flow_valid[tool & long].any()
        seen_long_tool |= bool((tool & long).any())
        assert batch.flow_valid[tool & ~long].all()
    assert seen_long_tool


def test_match_pair_share_draws_long_range_pairs(test_train, test_loss):
    supervision = FakeSupervision(num_frames=8, match_counts={(0, 7): 20, (7, 1): 20})
    train = dataclasses.replace(test_train, start_interval=1, interval_growth=0.0,
                                match_pair_share=0.5)
    sampler = _sampler(supervision, train, test_loss)
    for index in range(5):
        batch = sampler.sample(index)
        long = batch.frames_i[:2].tolist(), batch.frames_j[:2].tolist()
        for i, j in zip(*long):
            assert (i, j) in supervision.match_counts  # beyond the curriculum's interval 1
        assert batch.is_match[:2].any(dim=1).all()
        assert ((batch.frames_i[2:] - batch.frames_j[2:]).abs() == 1).all()
        assert (batch.weight > 0).all()


def test_tool_match_share(test_train, test_loss):
    supervision = FakeSupervision(num_frames=3, match_counts={(0, 1): 200, (1, 0): 200})
    train = dataclasses.replace(test_train, start_interval=1, interval_growth=0.0,
                                tool_match_share=0.5)
    sampler = _sampler(supervision, train, test_loss)
    batch = sampler.sample(0)
    need = sampler.num_match_points
    on_tool = batch.tool_i[batch.is_match].reshape(-1, need)
    assert (on_tool[:, : need // 2] > 0.5).all()  # the tool share comes first
    plain = _sampler(supervision, dataclasses.replace(train, tool_match_share=0.0), test_loss)
    share = plain.sample(0).tool_i[plain.sample(0).is_match].mean()
    assert on_tool.mean() > share
