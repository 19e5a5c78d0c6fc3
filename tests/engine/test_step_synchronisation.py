"""A training step reads the device from the host only where tapkit/engine/module.py says.

On a GPU every host read of a tensor (``.item()``, ``bool(t)``, ``.tolist()``, ``.cpu()``, a
boolean-mask index with its data-dependent shape) stalls the CPU until the device catches up,
once per step, for 100k steps. ``TTOModule.training_step`` makes exactly one, on purpose:
``bool(torch.isfinite(total))``, the NaN guard that decides whether to skip the step.

On the CPU there is nothing to wait for, but the Python-level reads are the same calls: a
:class:`~torch.overrides.TorchFunctionMode` sees every one of them during one real training
step (forward, every loss term, the rigidity prior, backward), so a ``.item()`` added anywhere
in the step fails :func:`test_a_training_step_reads_the_device_once` without a GPU. Syncs made
inside C++ kernels (e.g. an op that checks its input on the host) are invisible to it; the
CUDA-only test counts those with ``torch.cuda.set_sync_debug_mode``.
"""

from __future__ import annotations

import sys
import warnings

import pytest
import torch
from conftest import FakeSupervision, Loss, fake_frames
from torch.overrides import TorchFunctionMode

from tapkit.engine.batch import PairBatch
from tapkit.engine.config import RenderConfig, TrainConfig
from tapkit.engine.module import TTOModule
from tapkit.engine.sampling import PairSampler
from tapkit.models.config import KMeansARAPConfig, RealNVPConfig
from tapkit.models.realnvp import RealNVPDeformation
from tapkit.models.rigidity import KMeansARAP

#: Where a training step may read the device: (operation, function), as documented in
#: tapkit/engine/module.py (the NaN guard). Change it only with that documentation.
DOCUMENTED_READS = [("__bool__", "training_step")]

#: Tensor methods and functions that copy a device value to the host (a sync on CUDA).
_READS = {
    "item", "tolist", "numpy", "cpu", "__bool__", "__int__", "__float__", "__index__",
    "__complex__", "__array__", "nonzero", "argwhere", "masked_select", "unique",
    "unique_consecutive", "bincount",
}

#: Every loss term on from the first step (a Ramp starting at 0 is 0 at step 0, so the step
#: runs as step 1), masks and matches on, the mask loss in both of its forms.
_ON = {"value": 1.0, "start": 0.0, "end": 0.0}
_STEP = 1


class HostReads(TorchFunctionMode):
    """Records each tensor operation that reads device data on the host, with its caller."""

    def __init__(self) -> None:
        super().__init__()
        self.reads: list[tuple[str, str, str]] = []  # (operation, function, "file:line")

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if name in _READS or self._boolean_index(name, args) or self._to_host(name, args,
                                                                              kwargs):
            caller = sys._getframe(1)  # the Python code that called the tensor operation
            where = f"{caller.f_code.co_filename}:{caller.f_lineno}"
            self.reads.append((name, caller.f_code.co_name, where))
        return func(*args, **kwargs)

    @staticmethod
    def _boolean_index(name: str, args: tuple) -> bool:
        """``x[mask]`` / ``x[mask] = v``: the result's shape depends on the mask's data."""
        if name not in ("__getitem__", "__setitem__") or len(args) < 2:
            return False
        index = args[1] if isinstance(args[1], tuple) else (args[1],)
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in index)

    @staticmethod
    def _to_host(name: str, args: tuple, kwargs: dict) -> bool:
        """``t.to("cpu")`` (a copy to the host, whatever device the test runs on)."""
        if name != "to":
            return False
        targets = [*args[1:], kwargs.get("device")]
        return any(str(t).startswith("cpu") for t in targets
                   if isinstance(t, str | torch.device))


def test_the_recorder_sees_host_reads():
    x = torch.arange(4.0)
    with HostReads() as mode:
        (x * 2).sum()  # device-side work only
        x.sum().item()
        bool(x.any())
        x[x > 1]
        x.tolist()
    assert [name for name, _, _ in mode.reads] == ["item", "__bool__", "__getitem__", "tolist"]
    assert all(function == "test_the_recorder_sees_host_reads" for _, function, _ in mode.reads)


def _step_inputs(mask_loss: str, device: str) -> tuple[TTOModule, tuple[int, PairBatch]]:
    """A tiny TTOModule with the rigidity prior and every term weighted, and one real batch
    from the pair sampler (flow, matches and tool masks)."""
    supervision = FakeSupervision(match_counts={(0, 2): 30, (2, 0): 30, (1, 3): 10})
    train = TrainConfig(steps=20, pairs_per_step=4, points_per_pair=32, start_interval=2,
                        log_every=1, seed=7)
    loss = Loss({
        "flow_grad": _ON, "photometric": _ON, "distortion": _ON, "sphere": {"value": 1.0},
        "mask": {**_ON, "form": mask_loss}, "rigidity": _ON,
        "long_term": {**_ON, "match_fraction": 0.25}, "layers": _ON,
        "scene_flow": {"points": 8}, "tool_motion": _ON,
    })
    for term in loss.terms:  # tool_motion's estimate is made once, before the steps
        term.prepare(supervision)
    sampler = PairSampler(supervision, fake_frames(supervision), train, loss.sampling)
    batch = sampler.sample(0)
    assert batch.tool_field_j is not None and bool(batch.is_match.any())
    torch.manual_seed(0)
    model = RealNVPDeformation(
        RealNVPConfig(coupling_hidden=32, coupling_layers=2, pe_proj_dim=32, code_dim=16,
                      code_hidden=32, affine_hidden=32, field_hidden=32, field_layers=2),
        num_frames=supervision.num_frames,
    )
    render = RenderConfig(samples_per_ray=8, correspondence_samples=4,
                          layered_correspondence=True)
    module = TTOModule(model, KMeansARAP(KMeansARAPConfig()), loss.terms, train, render,
                       ).to(device)
    weights = module.weights(_STEP)
    # Every built-in term is computed in the step.
    assert set(weights) == {term.name for term in loss.terms}, weights
    assert all(weights.values()), weights
    return module, (0, batch.to(device))


@pytest.fixture
def at_step_one(monkeypatch):
    """Without a Trainer, LightningModule.global_step is 0, where every Ramp is still 0."""
    monkeypatch.setattr(TTOModule, "global_step", property(lambda self: _STEP))


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
@pytest.mark.parametrize("mask_loss", ["distance", "reference"])
def test_a_training_step_reads_the_device_once(mask_loss, at_step_one):
    module, batch = _step_inputs(mask_loss, "cpu")
    with HostReads() as mode:
        total = module.training_step(batch, 0)
        assert total is not None  # a finite step: the whole step ran, logging included
        total.backward()
    found = [(name, function) for name, function, _ in mode.reads]
    assert found == DOCUMENTED_READS, (
        "a training step reads the device on the host where tapkit/engine/module.py does not "
        "say so (each one stalls a GPU every step):\n"
        + "\n".join(f"  {name} in {function} at {where}" for name, function, where in mode.reads)
    )


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
def test_a_cuda_training_step_synchronises_once(at_step_one):
    """CUDA only: also counts the syncs made inside kernels, which the CPU test cannot see."""
    module, batch = _step_inputs("distance", "cuda")
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            total = module.training_step(batch, 0)
            assert total is not None
            total.backward()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    syncs = [str(w.message) for w in caught if "synchroniz" in str(w.message)]
    assert len(syncs) == len(DOCUMENTED_READS), syncs
