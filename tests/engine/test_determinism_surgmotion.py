"""Determinism of SurgMotion's training step (issue 14): with every SurgMotion term on (mask,
rigidity K-means ARAP, layers, long-term matches, tool points, match pairs), the same batch
index gives the same batch and, at a fixed thread count, bit-identical loss terms and
gradients, however the heap was used in between (so neither the K-means initialisation, the
sampler's state nor buffer alignment makes runs differ). The gradient does depend on the
number of threads (docs/robustness.md, "Determinism")."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
from conftest import TINY_REALNVP, FakeSupervision, Loss, fake_frames

from tapkit.engine.config import RenderConfig, TrainConfig
from tapkit.engine.forward import forward_pairs
from tapkit.engine.module import TTOModule
from tapkit.engine.sampling import PairSampler, batch_generator

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


@pytest.fixture
def surgmotion_step(host):
    """step(index) -> (batch digest, loss terms as hex, gradient digest)."""
    supervision = FakeSupervision(match_counts={(0, 3): 40, (3, 0): 3, (1, 4): 50, (2, 5): 0})
    train = TrainConfig(steps=300, pairs_per_step=4, points_per_pair=32, start_interval=4,
                        interval_growth=0.2, seed=0, tool_point_share=0.25,
                        match_pair_share=0.25, tool_match_share=0.5)
    loss = Loss({"long_term": {"value": 0.3, "start": 0, "end": 0, "match_fraction": 0.25},
                 "mask": {"value": 100, "start": 0.02, "end": 0.1},
                 "rigidity": {"value": 100, "start": 0.02, "end": 0.1},
                 "layers": {"value": 1, "start": 0.02, "end": 0.1}})
    render = RenderConfig(samples_per_ray=8, layered_correspondence=True)
    torch.manual_seed(0)
    model = host.registry.build("deformation", TINY_REALNVP, num_frames=supervision.num_frames)
    rigidity = host.registry.build("rigidity", {"name": "kmeans_arap"})
    module = TTOModule(model, rigidity, loss.terms, train, render)

    def step(index: int, sampler: PairSampler | None = None):
        sampler = sampler or PairSampler(supervision, fake_frames(supervision), train,
                                         loss.sampling)
        module.zero_grad()
        pairs = sampler.sample(index)
        layer, split = module._layers(pairs)
        out = forward_pairs(model, pairs, render, stratified=True,
                            generator=batch_generator(0, 0, index, 1), layer=layer,
                            layer_split=split)
        weights = module.weights(index)
        terms = module.losses(pairs, out, weights)
        assert {"mask", "rigidity", "layers", "long_term"} <= set(terms)
        sum(weights[k] * v for k, v in terms.items()).backward()
        batch = hashlib.sha1(pairs.xy_j.numpy().tobytes()
                             + pairs.frames_j.numpy().tobytes()).hexdigest()
        grads = hashlib.sha1(b"".join(p.grad.numpy().tobytes() for p in module.parameters()
                                      if p.grad is not None)).hexdigest()
        return batch, {k: float(v.detach()).hex() for k, v in terms.items()}, grads

    return step


def test_a_surgmotion_step_is_bit_identical_when_repeated(surgmotion_step):
    threads = torch.get_num_threads()
    try:
        for index in (10, 19, 40):  # before, at and after the curriculum reaches T - 1
            first = surgmotion_step(index)
            churn = [torch.empty(int(n)) for n in
                     np.random.default_rng(index).integers(1, 10**6, 20)]
            again = surgmotion_step(index)
            del churn
            assert first == again
    finally:
        torch.set_num_threads(threads)
