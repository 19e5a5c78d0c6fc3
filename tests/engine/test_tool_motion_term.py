"""``loss.tool_motion``: correspondences along an instrument's estimated 2-D motion.

The math on a known similarity (targets are exact), the weighting (absent instance, off the
instrument, off its mask at j, accumulated uncertainty), the ``loss`` contract, the config
checks, :meth:`prepare` on a supervision, and a tiny run that records it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tapkit.engine.losses.motion import correspondences, motion_targets
from tapkit.errors import ConfigError, DataError
from tapkit.testing.contracts import LossTermContract
from tapkit.tools.motion import FIRST, OUTLINE, ToolMotion


def similarity(angle: float, scale: float, dx: float, dy: float) -> np.ndarray:
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    return np.array([[c, -s, dx], [s, c, dy], [0.0, 0.0, 1.0]])


def box_motion(transforms: list[np.ndarray | None], size=(40, 50), box=(20, 18, 8, 5),
               uncertainty: list[float] | None = None) -> ToolMotion:
    """One instance: a box (cx, cy, half-w, half-h) at frame 0 moved by ``transforms[t]``
    (None: absent at t), as the estimate would give it."""
    height, width = size
    yy, xx = np.mgrid[:height, :width].astype(np.float64)
    cx, cy, hw, hh = box
    num_frames = len(transforms)
    masks = np.zeros((num_frames, height, width), bool)
    stack = np.full((num_frames, 3, 3), np.nan)
    for t, s in enumerate(transforms):
        if s is None:
            continue
        inv = np.linalg.inv(s)
        x = inv[0, 0] * xx + inv[0, 1] * yy + inv[0, 2]
        y = inv[1, 0] * xx + inv[1, 1] * yy + inv[1, 2]
        masks[t] = (np.abs(x - cx) < hw) & (np.abs(y - cy) < hh)
        stack[t] = s
    present = np.isfinite(stack[:, 0, 0])
    u = np.asarray(uncertainty if uncertainty is not None else [0.0] * num_frames, np.float32)
    motion = ToolMotion()
    motion.masks[1], motion.transforms[1] = masks, stack
    motion.uncertainty[1] = np.where(present, u, np.inf).astype(np.float32)
    first = int(np.flatnonzero(present)[0])
    source = np.where(present, OUTLINE, -1).astype(np.int8)
    source[first] = FIRST
    motion.source[1] = source
    return motion


def test_targets_follow_a_known_similarity_exactly():
    steps = [np.eye(3), similarity(0.1, 1.05, 2.0, 1.0), similarity(0.25, 1.1, 4.0, -1.5)]
    targets = motion_targets(box_motion(steps), tolerance_px=2)
    xy = torch.tensor([[[20.0, 18.0], [15.0, 16.0], [25.0, 21.0]],
                       [[20.0, 18.0], [15.0, 16.0], [25.0, 21.0]]])
    # Points of frame 0 to frame 2, and the same points moved to frame 1 back to frame 0.
    got, weight = correspondences(targets, torch.tensor([0, 0]), torch.tensor([2, 1]), xy, 4.0)
    for b, j in enumerate((2, 1)):
        want = xy[b].double().numpy() @ steps[j][:2, :2].T + steps[j][:2, 2]
        np.testing.assert_allclose(got[b].numpy(), want, atol=1e-4)
    assert bool((weight == 1.0).all())  # no uncertainty: full weight
    moved = torch.from_numpy((xy[0].double().numpy() @ steps[1][:2, :2].T
                              + steps[1][:2, 2]).astype(np.float32))[None]
    back, _ = correspondences(targets, torch.tensor([1]), torch.tensor([0]), moved, 4.0)
    np.testing.assert_allclose(back[0].numpy(), xy[0].numpy(), atol=0.5)  # rounding of i's pixel


def test_weight_is_zero_where_the_instance_is_absent_or_the_point_is_off_it():
    steps = [np.eye(3), similarity(0.0, 1.0, 3.0, 0.0), None]
    targets = motion_targets(box_motion(steps), tolerance_px=1)
    xy = torch.tensor([[[20.0, 18.0], [45.0, 35.0]]])  # on the box; on no instrument
    _, to_absent = correspondences(targets, torch.tensor([0]), torch.tensor([2]), xy, 4.0)
    assert bool((to_absent == 0).all())
    _, to_present = correspondences(targets, torch.tensor([0]), torch.tensor([1]), xy, 4.0)
    assert to_present.tolist() == [[1.0, 0.0]]


def test_weight_is_zero_where_the_target_leaves_the_instance_mask():
    """A mapped point off the instance's mask at j (hidden by another instrument, or the
    estimate is wrong there) is not supervised: here the mask of frame 1 loses its right half."""
    motion = box_motion([np.eye(3), similarity(0.0, 1.0, 2.0, 0.0)])
    motion.masks[1][1, :, 22:] = False
    targets = motion_targets(motion, tolerance_px=1)
    xy = torch.tensor([[[14.0, 18.0], [26.0, 18.0]]])  # left part stays on; right part leaves
    _, weight = correspondences(targets, torch.tensor([0]), torch.tensor([1]), xy, 4.0)
    assert weight.tolist() == [[1.0, 0.0]]


def test_weight_falls_with_the_accumulated_uncertainty():
    steps = [np.eye(3)] + [similarity(0.0, 1.0, float(t), 0.0) for t in (1, 2, 3)]
    targets = motion_targets(box_motion(steps, uncertainty=[0.0, 1.0, 2.0, 1.0]), 2)
    xy = torch.tensor([[[20.0, 18.0]]] * 3)
    _, weight = correspondences(targets, torch.tensor([0, 1, 3]), torch.tensor([1, 3, 0]),
                                xy, 2.0)
    # u = |U(j) - U(i)| with U = cumsum = [0, 1, 3, 4]: 1, 3, 4 px; w = 1 / (1 + (u / 2)^2).
    np.testing.assert_allclose(weight[:, 0].numpy(), [0.8, 1 / 3.25, 0.2], rtol=1e-5)


def test_two_overlapping_instances_each_keep_their_own_motion():
    """Where two instruments overlap, a pixel belongs to the smaller one; elsewhere each
    point follows its own instance."""
    a = box_motion([np.eye(3), similarity(0.0, 1.0, 3.0, 0.0)], box=(15, 18, 14, 6))
    b = box_motion([np.eye(3), similarity(0.0, 1.0, 0.0, -3.0)], box=(30, 20, 4, 4))
    a.masks[2], a.transforms[2] = b.masks[1], b.transforms[1]
    a.uncertainty[2], a.source[2] = b.uncertainty[1], b.source[1]
    assert a.masks[1][0, 20, 27] and a.masks[2][0, 20, 27]  # (27, 20) is on both
    targets = motion_targets(a, tolerance_px=2)
    xy = torch.tensor([[[10.0, 18.0], [27.0, 20.0], [32.0, 20.0]]])
    got, weight = correspondences(targets, torch.tensor([0]), torch.tensor([1]), xy, 4.0)
    np.testing.assert_allclose(got[0].numpy(), [[13.0, 18.0], [27.0, 17.0], [32.0, 17.0]],
                               atol=1e-5)
    assert weight.tolist() == [[1.0, 1.0, 1.0]]


def term(**node):
    from tapkit.engine.losses.terms import builtin_terms

    terms = builtin_terms(tool_motion={"value": 1.0, **node})
    return next(t for t in terms if t.name == "tool_motion")


def contract_motion(contract, uncertainty=None) -> ToolMotion:
    steps = [similarity(0.02 * t, 1.0, 0.5 * t, 0.3 * t) for t in range(contract.num_frames)]
    return box_motion(steps, size=(contract.height, contract.width), box=(13.5, 9.5, 6, 4),
                      uncertainty=uncertainty)


class TestToolMotionContract(LossTermContract):
    """The ``loss`` contract on the contract's own clip (4 frames of 24 x 32, a tool box at
    rows 6-13, columns 8-19 moving by a known similarity)."""

    def make_component(self):
        made = term()
        made.set_motion(contract_motion(self, uncertainty=[0.0, 0.5, 0.5, 0.5]))
        return made


def test_an_unprepared_term_does_not_apply():
    inputs = TestToolMotionContract().make_inputs()
    assert not term().applies(inputs)


def test_term_value_is_the_weighted_pixel_error_and_moves_predictions():
    """The term is the confidence-weighted mean L1 (px) between the prediction and the target
    (no residual dropped here), with gradient to the prediction only where supervised."""
    from dataclasses import replace

    contract = TestToolMotionContract()
    made = contract.make_component()
    inputs = contract.make_inputs()
    target, confidence = correspondences(made.targets, inputs.batch.frames_i,
                                         inputs.batch.frames_j, inputs.batch.xy_i,
                                         made.config.sigma_px)
    assert bool((confidence > 0).any()) and bool((confidence == 0).any())
    pred = inputs.outputs.xy_j.detach().clone().requires_grad_(True)
    shifted = replace(inputs, outputs=replace(inputs.outputs, xy_j=pred), drop_max=False)
    value = made(shifted)
    err = (pred - target).abs().mean(-1).detach()
    want = float((err * confidence).sum() / confidence.sum())
    assert float(value.detach()) == pytest.approx(want, rel=1e-5)
    value.backward()
    assert bool((pred.grad[confidence == 0] == 0).all())
    assert bool((pred.grad[confidence > 0].abs().sum(-1) > 0).all())
    exact = replace(inputs, outputs=replace(inputs.outputs, xy_j=target), drop_max=False)
    assert float(made(exact)) == pytest.approx(0.0, abs=1e-6)


def test_max_interval_limits_the_supervised_pairs():
    from dataclasses import replace

    contract = TestToolMotionContract()
    inputs = contract.make_inputs()  # pairs (1, 2) and (2, 0)
    near = term(max_interval=1)
    near.set_motion(contract_motion(contract))
    target, confidence = correspondences(near.targets, inputs.batch.frames_i,
                                         inputs.batch.frames_j, inputs.batch.xy_i, 8.0)
    moved = inputs.outputs.xy_j.detach().clone()
    moved[1] = target[1] + 5.0  # only the far pair is wrong: max_interval=1 ignores it
    shifted = replace(inputs, outputs=replace(inputs.outputs, xy_j=moved), drop_max=False)
    err = (moved[0] - target[0]).abs().mean(-1)
    want = float((err * confidence[0]).sum() / confidence[0].sum())
    assert bool((confidence[1] > 0).any())  # the far pair has supervised points ...
    assert float(near(shifted)) == pytest.approx(want, rel=1e-5)  # ... that do not count


@pytest.mark.parametrize(("node", "key"), [
    ({"sigma_px": 0.0}, "loss.tool_motion.sigma_px"),
    ({"sigma_px": -2.0}, "loss.tool_motion.sigma_px"),
    ({"mask_tolerance_px": -1}, "loss.tool_motion.mask_tolerance_px"),
    ({"interior_px": -1}, "loss.tool_motion.interior_px"),
    ({"max_interval": 0}, "loss.tool_motion.max_interval"),
    ({"fade_start": 0.5}, "loss.tool_motion.fade_start"),
    ({"fade_start": 0.7, "fade_end": 0.5}, "loss.tool_motion.fade_start"),
    ({"fade_start": 0.5, "fade_end": 1.5}, "loss.tool_motion.fade_start"),
    ({"end": 0.6, "fade_start": 0.5, "fade_end": 0.7}, "loss.tool_motion.fade_start"),
])
def test_bad_values_are_config_errors_naming_the_key(node, key):
    field = key.rsplit(".", 1)[1]
    with pytest.raises(ConfigError, match=rf"loss\.tool_motion: {field}=.* is not allowed"):
        term(**node)


def test_unknown_options_are_config_errors():
    with pytest.raises(ConfigError, match="no option.*bogus"):
        term(bogus=1)
    with pytest.raises(ConfigError, match="tool_motion"):
        term(motion={"ransac_px": "fast"})


class FakeSupervision:
    """What :meth:`prepare` reads: masks, adjacent flows (here exact: the box's shift)."""

    def __init__(self, motion: ToolMotion, shift: np.ndarray, masks=True, gap=None):
        self.masks = motion.masks[1] if masks else None
        self.num_frames, self.height, self.width = motion.masks[1].shape
        self.shift, self.gap = shift, gap

    def has_flow(self, i, j):
        return self.gap is None or {i, j} != set(self.gap)

    def flow(self, i, j):
        from types import SimpleNamespace

        field = np.broadcast_to((j - i) * self.shift, (self.height, self.width, 2))
        return SimpleNamespace(flow=np.ascontiguousarray(field, np.float32))


def test_prepare_estimates_the_motion_from_the_supervision():
    shift = np.array([2.0, 1.0])
    steps = [similarity(0.0, 1.0, *(t * shift)) for t in range(5)]
    motion = box_motion(steps, size=(64, 80), box=(30, 30, 12, 6))
    made = term()
    record = made.prepare(FakeSupervision(motion, shift))
    assert record["ran"] is True and record["instances"] == 1
    assert record["steps_from_flow"] + record["steps_from_outline"] == 4
    xy = torch.tensor([[[26.0, 30.0], [36.0, 32.0]]])
    got, weight = correspondences(made.targets, torch.tensor([0]), torch.tensor([4]), xy, 8.0)
    np.testing.assert_allclose(got[0].numpy(), xy[0].numpy() + 4 * shift, atol=0.6)
    assert bool((weight > 0.5).all())


def test_prepare_without_masks_records_that_it_did_not_run():
    motion = box_motion([np.eye(3)] * 3)
    made = term()
    assert made.prepare(FakeSupervision(motion, np.zeros(2), masks=False))["ran"] is False
    assert made.targets is None


def test_prepare_needs_adjacent_flows():
    motion = box_motion([np.eye(3)] * 3)
    with pytest.raises(DataError, match="adjacent frames 1 and 2"):
        term().prepare(FakeSupervision(motion, np.zeros(2), gap=(1, 2)))


class ArraySupervision:
    """What :meth:`prepare` reads, from arrays: masks bool [T, H, W] and adjacent flows."""

    def __init__(self, masks, forward, backward):
        self.masks, self.forward, self.backward = masks, forward, backward
        self.num_frames, self.height, self.width = masks.shape

    def has_flow(self, i, j):
        return abs(i - j) == 1

    def flow(self, i, j):
        from types import SimpleNamespace

        return SimpleNamespace(flow=self.forward[i] if j == i + 1 else self.backward[j])


def test_given_the_frames_the_targets_follow_the_texture_where_the_flow_falls_short():
    """A textured band slides along itself at 4 px a frame, its outline blind to the slide and
    its flow 10 % short: without the frames the targets drift by that 10 %, with them the
    texture holds them to the truth (the estimate's drift correction, as tool_chain's)."""
    from tests.tools.test_appearance import sliding_band

    frames, masks, forward, backward, offsets = sliding_band(12, 4.0, 0.9)
    supervision = ArraySupervision(masks, forward, backward)
    xy = torch.tensor([[[30.0, 44.0], [50.0, 50.0]]])
    errors = {}
    for given in (None, frames):
        made = term()
        assert made.prepare(supervision, given)["ran"] is True
        got, weight = correspondences(made.targets, torch.tensor([0]), torch.tensor([11]),
                                      xy, 8.0)
        assert bool((weight > 0).all())
        errors[given is None] = float((got[0, :, 0] - (xy[0, :, 0] + offsets[11])).abs().max())
    assert errors[True] > 3.0  # 10 % of 44 px, summed over the steps
    assert errors[False] < 0.5


def test_a_clip_without_instruments_records_that_the_term_did_not_run():
    masks = np.zeros((4, 32, 40), bool)
    flows = np.zeros((3, 32, 40, 2), np.float32)
    made = term()
    record = made.prepare(ArraySupervision(masks, flows, flows))
    assert record["ran"] is False and record["reason"] == "no instrument instance in the tool masks"
    assert made.targets is None


def test_of_too_many_instances_those_with_the_most_mask_pixels_are_supervised():
    from tapkit.engine.losses.motion import MAX_INSTANCES

    motion = ToolMotion()
    count = MAX_INSTANCES + 2
    for k in range(1, count + 1):  # instance k: a box 1 + (k % 5) px tall in column 2 k
        one = box_motion([np.eye(3)] * 2, size=(8, 2 * count + 2), box=(2 * k, 3, 1, 1 + k % 5))
        motion.masks[k], motion.transforms[k] = one.masks[1], one.transforms[1]
        motion.uncertainty[k], motion.source[k] = one.uncertainty[1], one.source[1]
    targets = motion_targets(motion, tolerance_px=0)
    assert targets.num_instances == MAX_INSTANCES
    pixels = sorted(int(motion.masks[k].sum()) for k in motion.masks)
    kept = [int((targets.owner == n).sum()) for n in range(1, MAX_INSTANCES + 1)]
    assert sorted(kept) == pixels[2:]  # the two smallest are left out
    record = term().set_motion(motion)
    assert record["instances"] == MAX_INSTANCES and record["instances_left_out"] == 2


def test_an_interior_margin_leaves_the_rim_of_the_mask_unsupervised():
    steps = [np.eye(3), similarity(0.0, 1.0, 3.0, 0.0)]
    targets = motion_targets(box_motion(steps), tolerance_px=2, interior_px=2)
    # The box is x in (12, 28), y in (13, 23) at frame 0: 14 and 26 are in its 2 px rim.
    xy = torch.tensor([[[20.0, 18.0], [14.0, 18.0], [26.0, 18.0], [20.0, 14.0]]])
    _, weight = correspondences(targets, torch.tensor([0]), torch.tensor([1]), xy, 8.0)
    assert weight[0].tolist() == [1.0, 0.0, 0.0, 0.0]
    _, everywhere = correspondences(motion_targets(box_motion(steps), 2), torch.tensor([0]),
                                    torch.tensor([1]), xy, 8.0)
    assert bool((everywhere[0] > 0).all())


def test_a_test_preset_run_records_the_term(host, tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tapkit.config import conf_dir, register_configs
    from tapkit.pipeline import run_pipeline

    register_configs(host)
    GlobalHydra.instance().clear()
    overrides = ["+method=surgmotion", "preset=test", "progress=false", "output.overlay=false",
                 "flow=dis", "matcher=sift", "mask=files", "loss.tool_motion.value=1.0"]
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = compose("config", overrides=overrides)
    finally:
        GlobalHydra.instance().clear()
    run_pipeline(cfg, host, run_dir=tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert "tool_motion" in metrics["components"]["loss"]["terms"]
    record = metrics["runtime"]["loss"]["tool_motion"]
    assert record["ran"] is True and record["instances"] >= 1
    assert record["steps_from_flow"] + record["steps_from_outline"] > 0
    assert "prepare_terms" in metrics["timing"]
    logged = (tmp_path / "run" / "logs").rglob("metrics.csv")
    header = next(iter(logged)).read_text().splitlines()[0]
    assert "loss/tool_motion" in header


def test_a_bad_value_stops_the_run_before_any_data_is_read(host):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tapkit.config import conf_dir, register_configs
    from tapkit.validate import validate_run

    register_configs(host)
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = compose("config", overrides=["+method=surgmotion",
                                                "loss.tool_motion.sigma_px=0"])
    finally:
        GlobalHydra.instance().clear()
    with pytest.raises(ConfigError, match=r"loss\.tool_motion: sigma_px=0"):
        validate_run(cfg, host.registry)
