"""Schedules of test-time optimisation that depend on the step: the pair-interval curriculum,
the pair probabilities and weights it implies, the learning-rate decay period and the
loss-weight ramps (:func:`weight_at`).

These are the reference's rules (docs/reference.md §4, "Pair and point sampling" steps 2
and 3.3), written as pure functions so the sampler, the tests and the docs share one copy.
"""

from __future__ import annotations

import math

import torch

from tapkit.engine.config import Ramp


def max_interval(step: int, start_interval: int, interval_growth: float, num_frames: int) -> int:
    """The curriculum's largest frame interval |i - j| at ``step``.

    ``start_interval + step * interval_growth`` (floored, as the reference's
    ``20 + step // 2000``), capped at ``num_frames - 1`` and at least 1.

    Args:
        step: the optimisation step (the sampler's batch index).
        start_interval: the interval at step 0 (reference 20).
        interval_growth: growth per step (reference 1/2000).
        num_frames: F, frames in the clip.

    Returns:
        M_int, an int in [1, F - 1] (1 for a one-frame clip, which has no pairs).
    """
    grown = int(math.floor(start_interval + step * interval_growth + 1e-9))
    return max(1, min(num_frames - 1, grown))


def pair_weight(interval: torch.Tensor, max_int: int) -> torch.Tensor:
    """The reference's per-pair weight ``cos((|i - j| - 1) / M_int * pi / 2)``.

    1 for adjacent frames, falling to about 0.078 at ``|i - j| = M_int = 20``.

    Args:
        interval: long or float [...], |i - j| >= 1.
        max_int: the current curriculum interval M_int.

    Returns:
        float32 [...], in (0, 1].
    """
    interval = interval.to(torch.float32).abs()
    return torch.cos((interval - 1.0) / float(max_int) * (math.pi / 2.0))


def pair_probabilities(
    stats: torch.Tensor, available: torch.Tensor, max_int: int, adjacent_share: float
) -> torch.Tensor:
    """P(j | i) for every query frame i (docs/reference.md §4, step 2).

    Candidates are frames with ``0 < |i - j| <= max_int`` that have a flow. Their
    probabilities are proportional to ``stats[i, j]`` (valid pixels of the pair),
    normalised; then each adjacent frame (|i - j| = 1) is set to ``adjacent_share`` and the
    row is renormalised, so the two neighbours get about half of the draws for the
    reference's 0.5. A row whose candidates all have zero stats falls back to uniform.

    Args:
        stats: float or int [T, T], valid pixels per ordered pair.
        available: bool [T, T], the pair has a flow.
        max_int: M_int.
        adjacent_share: the probability each adjacent frame is set to before renormalising
            (0 disables the boost).

    Returns:
        float64 [T, T]; each row sums to 1, or is all zero when frame i has no candidate.
    """
    num_frames = stats.shape[0]
    index = torch.arange(num_frames)
    interval = (index[None, :] - index[:, None]).abs()
    candidates = available.to(torch.bool) & (interval > 0) & (interval <= max_int)
    prob = torch.where(candidates, stats.to(torch.float64).clamp_min(0), 0.0)
    total = prob.sum(dim=1, keepdim=True)
    uniform = candidates.to(torch.float64)
    prob = torch.where(total > 0, prob / total.clamp_min(1e-300), uniform)
    if adjacent_share > 0:
        adjacent = candidates & (interval == 1)
        prob = torch.where(adjacent, torch.full_like(prob, float(adjacent_share)), prob)
    total = prob.sum(dim=1, keepdim=True)
    return torch.where(total > 0, prob / total.clamp_min(1e-300), torch.zeros_like(prob))


def lr_decay_period(total_steps: int, decay_every: float) -> int:
    """Steps between StepLR decays: ``decay_every`` (a fraction of the run) x ``total_steps``,
    at least 1 (reference: 0.2 x 100k = 20k)."""
    return max(1, int(round(total_steps * decay_every)))


def weight_at(ramp: Ramp, step: int, total_steps: int) -> float:
    """A loss weight at ``step``, as the reference's ``weight_scheduler``.

    0 while ``step <= start * total_steps``; then linear, reaching ``value`` at
    ``end * total_steps`` (at once when ``end <= start``), and constant after -- or, for a
    ramp with ``fade_start`` / ``fade_end``, linear back down to 0 between them, 0 after.

    Args:
        ramp: the schedule, in fractions of ``total_steps``.
        step: the current step.
        total_steps: ``train.steps``.

    Returns:
        The weight, a Python float (no tensor: schedules never touch the device).

    Example:
        >>> weight_at(Ramp(10.0, 0.0, 0.5), 25_000, 100_000)
        5.0
    """
    # Rounded so that 0.2 * 100_000 is 20000 exactly, as the reference's integer steps.
    start = round(ramp.start * total_steps, 6)
    end = round(ramp.end * total_steps, 6)
    if step <= start:
        return 0.0
    if end <= start:
        weight = float(ramp.value)
    else:
        weight = ramp.value * (step - start) / (end - start)
        low, high = min(0.0, ramp.value), max(0.0, ramp.value)
        weight = float(min(max(weight, low), high))
    if ramp.fade_start is not None and ramp.fade_end is not None:
        fade_start = round(ramp.fade_start * total_steps, 6)
        fade_end = round(ramp.fade_end * total_steps, 6)
        if step >= fade_end:
            return 0.0
        if step > fade_start:
            weight *= (fade_end - step) / (fade_end - fade_start)
    return float(weight)
