"""The Lightning module: training lowers the flow loss, the NaN guard, schedules, optimiser
groups (tapkit.engine.module, tapkit.engine.datamodule)."""

from __future__ import annotations

import dataclasses
import math

import lightning as L
import pytest
import torch
from conftest import FakeSupervision, Loss, fake_frames

from tapkit.engine.config import RenderConfig, TrainConfig
from tapkit.engine.datamodule import PairDataModule
from tapkit.engine.forward import forward_pairs
from tapkit.engine.module import TrainingDiverged, TTOModule
from tapkit.engine.sampling import PairSampler
from tapkit.errors import ConfigError
from tapkit.models.config import KMeansARAPConfig, RealNVPConfig
from tapkit.models.realnvp import RealNVPDeformation
from tapkit.models.rigidity import KMeansARAP

TINY = RealNVPConfig(
    coupling_hidden=32, coupling_layers=2, pe_proj_dim=32, code_dim=16, code_hidden=32,
    affine_hidden=32, field_hidden=32, field_layers=2,
)
RENDER = RenderConfig(samples_per_ray=8)


def _module(train: TrainConfig, loss: Loss, rigidity: bool = False,
            render: RenderConfig = RENDER) -> TTOModule:
    torch.manual_seed(0)
    model = RealNVPDeformation(TINY, num_frames=6)
    prior = KMeansARAP(KMeansARAPConfig()) if rigidity else None
    return TTOModule(model, prior, loss.terms, train, render)


def _fit(module: TTOModule, sampler: PairSampler) -> L.Trainer:
    trainer = L.Trainer(
        accelerator="cpu", devices=1, max_steps=module.train_config.steps, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, limit_val_batches=0,
    )
    trainer.fit(module, datamodule=PairDataModule(sampler))
    return trainer


def _flow_loss(module: TTOModule, sampler: PairSampler, indices=range(100, 104)) -> float:
    total = 0.0
    with torch.no_grad():
        for index in indices:
            batch = sampler.sample(index)
            out = forward_pairs(module.model, batch, RENDER, stratified=False)
            total += float(module.losses(batch, out, {**module.weights(0), "flow": 1.0})["flow"])
    return total / len(indices)


@pytest.fixture
def supervision() -> FakeSupervision:
    return FakeSupervision(match_counts={(0, 2): 30, (2, 0): 30, (1, 3): 10})


def test_training_lowers_the_flow_loss(test_train, test_loss):
    supervision = FakeSupervision(velocity=(3.0, 2.0), match_counts={(0, 2): 30})
    # Flow-driven terms only, so 80 steps at high learning rates show the trend clearly.
    loss = test_loss.replace(photometric={"value": 0.0}, distortion={"value": 0.0},
                             flow_grad={"value": 0.0})
    train = dataclasses.replace(test_train, steps=80, lr_code=1e-2, lr_deform=3e-3,
                                lr_field=1e-3)
    sampler = PairSampler(supervision, fake_frames(supervision), train, loss.sampling)
    module = _module(train, loss)
    before = _flow_loss(module, sampler)
    trainer = _fit(module, sampler)
    after = _flow_loss(module, sampler)
    assert trainer.global_step == train.steps
    assert after < 0.7 * before, (before, after)


def test_surgmotion_terms_are_computed_when_weighted(supervision, test_train, test_loss):
    loss = test_loss.replace(
        mask={"value": 1.0, "start": 0.0, "end": 0.0, "form": "distance"},
        rigidity={"value": 1.0, "start": 0.0, "end": 0.0},
        long_term={"value": 0.3, "start": 0.0, "end": 0.0},
        layers={"value": 1.0, "start": 0.0, "end": 0.0},
    )
    sampler = PairSampler(supervision, fake_frames(supervision), test_train, loss.sampling)
    module = _module(test_train, loss, rigidity=True)
    batch = sampler.sample(0)
    out = forward_pairs(module.model, batch, RENDER, stratified=True)
    terms = module.losses(batch, out, module.weights(1))
    assert {"flow", "mask", "rigidity", "long_term", "layers", "scene_flow",
            "depth_range"} <= set(terms)
    assert "distortion" not in terms  # weight 0 before 40 % of the run: not computed
    for name, value in terms.items():
        assert value.dim() == 0 and torch.isfinite(value), name
    # Every SurgMotion term carries gradient to the model.
    for name in ("mask", "long_term", "rigidity", "layers"):
        module.model.zero_grad()
        terms = module.losses(batch, forward_pairs(module.model, batch, RENDER, False),
                              module.weights(1))
        terms[name].backward()
        grads = [p.grad for p in module.model.parameters() if p.grad is not None]
        assert any(g.abs().sum() > 0 for g in grads), name


def test_layered_correspondence_labels_points_by_the_masks(supervision, test_train, test_loss):
    # With masks, tool points (frame i's mask > 0.5) are layer 1 and the others -1; without
    # the switch, or without masks, there is no restriction.
    render = dataclasses.replace(RENDER, layered_correspondence=True, layer_split=0.8)
    sampler = PairSampler(supervision, fake_frames(supervision), test_train,
                          test_loss.sampling)
    batch = sampler.sample(0)
    assert batch.tool_field_j is not None and (batch.tool_i > 0.5).any()
    layer, split = _module(test_train, test_loss, render=render)._layers(batch)
    assert split == 0.8
    assert torch.equal(layer, torch.where(batch.tool_i > 0.5, 1, -1))
    assert _module(test_train, test_loss)._layers(batch) == (None, None)
    no_masks = dataclasses.replace(batch, tool_field_j=None)
    assert _module(test_train, test_loss, render=render)._layers(no_masks) == (None, None)


def test_weights_follow_fractions_of_the_run(test_train):
    loss = Loss({"mask": {"value": 1.0, "start": 0.2, "end": 0.2},
                 "distortion": {"value": 10.0, "start": 0.4, "end": 0.6}})
    train = dataclasses.replace(test_train, steps=1000)
    module = _module(train, loss, rigidity=False)
    assert module.weights(200)["mask"] == 0.0
    assert module.weights(201)["mask"] == 1.0
    assert module.weights(500)["distortion"] == pytest.approx(5.0)
    assert module.weights(0)["flow_grad"] == 0.0
    # Terms whose weight is 0 throughout (rigidity, long_term ... by default) are dropped.
    assert "rigidity" not in module.weights(999)
    assert set(module.weights(0)) == {"flow", "flow_grad", "photometric", "depth_range",
                                      "distortion", "scene_flow", "mask"}


def test_optimizer_groups_and_step_lr(test_train, test_loss):
    train = dataclasses.replace(test_train, steps=100, lr_decay_every=0.2)
    module = _module(train, test_loss)
    config = module.configure_optimizers()
    groups = {g["name"]: g for g in config["optimizer"].param_groups}
    assert groups["code"]["lr"] == train.lr_code
    assert groups["deform"]["lr"] == train.lr_deform
    assert groups["field"]["lr"] == train.lr_field
    n_params = sum(len(g["params"]) for g in groups.values())
    assert n_params == len(list(module.model.parameters()))
    scheduler = config["lr_scheduler"]
    assert scheduler["interval"] == "step" and scheduler["scheduler"].step_size == 20


class _PoisonedModule(TTOModule):
    """The flow term is NaN at step 3 (as a diverging model's would be)."""

    def losses(self, batch, out, weights):
        terms = super().losses(batch, out, weights)
        if self.global_step == 3:
            terms["flow"] = terms["flow"] * math.nan
        return terms


def _poisoned(train: TrainConfig, loss: Loss) -> _PoisonedModule:
    torch.manual_seed(0)
    return _PoisonedModule(RealNVPDeformation(TINY, num_frames=6), None, loss.terms, train,
                           RENDER)


def test_nan_guard_skips_the_step(supervision, test_train, test_loss):
    train = dataclasses.replace(test_train, steps=6)
    sampler = PairSampler(supervision, fake_frames(supervision), train, test_loss.sampling)
    module = _poisoned(train, test_loss)
    trainer = _fit(module, sampler)
    assert module.nan_skipped == 1
    assert trainer.global_step == train.steps  # the skipped batch did not count as a step
    assert all(torch.isfinite(p).all() for p in module.model.parameters())


def test_nan_policy_stop_raises(supervision, test_train, test_loss):
    train = dataclasses.replace(test_train, steps=6, nan_policy="stop")
    sampler = PairSampler(supervision, fake_frames(supervision), train, test_loss.sampling)
    with pytest.raises(TrainingDiverged, match="not finite at step 3.*flow"):
        _fit(_poisoned(train, test_loss), sampler)


def test_bad_switches_are_config_errors(test_train, test_loss):
    with pytest.raises(ValueError, match="nan_policy"):
        _module(dataclasses.replace(test_train, nan_policy="pdb"), test_loss)
    with pytest.raises(ConfigError, match="form='blur' is not allowed"):
        _module(test_train, test_loss.replace(mask={"form": "blur"}))
