"""The Lightning module of test-time optimisation: the sum of the run's loss terms (every loss
of docs/reference.md §3.2 is one, :mod:`tapkit.engine.losses.terms`) and the reference's
optimiser.

The module receives built components (the deformation model, the rigidity prior and the loss
terms, built by the run: :mod:`tapkit.pipeline`); it never instantiates one itself.

Per step, with w_t(.) term t's weight at the current step (its ``value``, or its ramp:
:func:`~tapkit.engine.schedule.weight_at`, fractions of ``train.steps``):

    L = sum over the run's terms t, in registration order, of w_t(step) * L_t
      (the built-ins: flow, flow_grad, photometric, depth_range, distortion, scene_flow,
       sphere, mask, rigidity, layers, long_term)

A term whose weight is 0 at this step is not computed at all (the reference computed its
K-means ARAP from step 1 with weight 0). Logging goes through ``self.log`` every
``train.log_every`` steps; nothing calls ``.item()``. A non-finite loss skips the step
(``nan_skipped`` is logged) or, with ``train.nan_policy=stop``, raises
:class:`TrainingDiverged` naming the terms that were not finite.

Every random draw of batch k (the sampler's, the stratified depths', and any global-RNG use by
a component, e.g. a K-means initialisation) is a function of ``(train.seed, rank, k)``, so a
resumed run continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import torch

from tapkit.components.deformation import DeformationModel
from tapkit.components.loss import LossTerm, TermInputs
from tapkit.components.rigidity import RigidityPrior
from tapkit.engine.batch import PairBatch, PairOutputs
from tapkit.engine.config import RenderConfig, TrainConfig
from tapkit.engine.forward import forward_pairs
from tapkit.engine.sampling import batch_generator, batch_seed
from tapkit.engine.schedule import lr_decay_period
from tapkit.errors import TapkitError

log = logging.getLogger(__name__)

#: Random streams drawn per batch (the sampler uses stream 0).
_STREAM_DEPTHS, _STREAM_GLOBAL = 1, 2


class TrainingDiverged(TapkitError):
    """The loss became non-finite and ``train.nan_policy`` is ``stop``."""


class TTOModule(L.LightningModule):
    """Optimises a deformation model on pair batches.

    Args:
        model: the deformation model (``context.build("deformation", num_frames=T)``).
        rigidity: the rigidity prior, or None (``rigidity=none``).
        terms: the loss terms (``loss`` components, :mod:`tapkit.components.loss`); those
            whose weight is 0 throughout are dropped.
        train: the ``train`` config.
        render: the ``render`` config.
        drop_max: ``loss.drop_max``, passed to every term.
        fingerprint: a string identifying the run's configuration; stored in checkpoints so
            a resume can refuse one made with a different configuration.
    """

    def __init__(
        self,
        model: DeformationModel,
        rigidity: RigidityPrior | None,
        terms: list[LossTerm],
        train: TrainConfig,
        render: RenderConfig,
        drop_max: bool = True,
        fingerprint: str = "",
    ) -> None:
        super().__init__()
        self.model = model
        self.rigidity = rigidity
        #: The run's loss terms (registered ``loss`` components), summed in this order.
        self.terms = [term for term in terms if term.enabled()]
        self.train_config = train
        self.render_config = render
        self.drop_max = bool(drop_max)
        self.fingerprint = fingerprint
        if train.nan_policy not in ("skip", "stop"):
            raise ValueError(f"train.nan_policy must be 'skip' or 'stop', got {train.nan_policy!r}")
        self.nan_skipped = 0

    # Losses -------------------------------------------------------------------------------

    def weights(self, step: int) -> dict[str, float]:
        """Every term's weight at ``step`` (Python floats: schedules never touch the device)."""
        total = self.train_config.steps
        return {term.name: term.weight(step, total) for term in self.terms}

    def losses(
        self, batch: PairBatch, out: PairOutputs, weights: dict[str, float]
    ) -> dict[str, torch.Tensor]:
        """The unweighted terms whose weight is non-zero and that apply (scalars), in the
        order of :attr:`terms`."""
        inputs = TermInputs(batch=batch, outputs=out, model=self.model, rigidity=self.rigidity,
                            render=self.render_config, drop_max=self.drop_max)
        return {term.name: term(inputs) for term in self.terms
                if weights[term.name] and term.applies(inputs)}

    # Lightning hooks ----------------------------------------------------------------------

    def training_step(self, batch: tuple[int, PairBatch], batch_idx: int) -> torch.Tensor | None:
        index, pairs = batch
        step = int(self.global_step)
        rank = int(self.global_rank)
        seed = self.train_config.seed
        # Components that draw from the global RNG (e.g. a K-means initialisation) see the
        # same numbers in a resumed run as in an uninterrupted one.
        torch.manual_seed(batch_seed(seed, rank, index, _STREAM_GLOBAL))
        generator = batch_generator(seed, rank, index, _STREAM_DEPTHS, device=pairs.xy_i.device)

        layer, split = self._layers(pairs)
        out = forward_pairs(self.model, pairs, self.render_config,
                            stratified=self.render_config.stratified, generator=generator,
                            layer=layer, layer_split=split)
        weights = self.weights(step)
        terms = self.losses(pairs, out, weights)
        total = sum(weights[name] * value.float() for name, value in terms.items())
        if not isinstance(total, torch.Tensor):  # every weight 0
            total = out.xy_j.sum() * 0.0

        if not bool(torch.isfinite(total)):
            return self._non_finite(step, terms)

        if step % max(1, self.train_config.log_every) == 0:
            size = int(pairs.frames_i.shape[0])
            self.log("loss/total", total.detach(), prog_bar=True, batch_size=size)
            for name, value in terms.items():
                self.log(f"loss/{name}", value.detach(), batch_size=size)
            for term in self.terms:
                if term.ramped:
                    self.log(f"weight/{term.name}", weights[term.name], batch_size=size)
            sampler = getattr(getattr(self._trainer, "datamodule", None), "sampler", None)
            if sampler is not None:
                self.log("train/max_interval", float(sampler.interval(index)), batch_size=size)
        return total

    def _layers(self, pairs: PairBatch) -> tuple[torch.Tensor | None, float | None]:
        """(layer int [B, N], split) for ``render.layered_correspondence``, else (None, None).
        Points on a tool in frame i are tool points (1), the others tissue (-1)."""
        r = self.render_config
        if not r.layered_correspondence or pairs.tool_field_j is None:  # no masks
            return None, None
        return torch.where(pairs.tool_i > 0.5, 1, -1), r.layer_split_depth()

    def _non_finite(self, step: int, terms: dict[str, torch.Tensor]) -> None:
        bad = [name for name, value in terms.items() if not bool(torch.isfinite(value))]
        if self.train_config.nan_policy == "stop":
            raise TrainingDiverged(
                f"the loss is not finite at step {step} (terms: {', '.join(bad) or 'total'})",
                hint="set train.nan_policy=skip to skip such steps, or lower the learning "
                "rates (train.lr_*) / enable train.grad_clip",
            )
        self.nan_skipped += 1
        log.warning("step %d: non-finite loss (%s), step skipped", step, ", ".join(bad) or "total")
        self.log("nan_skipped", float(self.nan_skipped))
        return None

    def configure_optimizers(self) -> dict[str, Any]:
        t = self.train_config
        groups = self._parameter_groups()
        lrs = {"code": t.lr_code, "deform": t.lr_deform, "field": t.lr_field}
        params = [
            {"params": p, "lr": lrs.get(name, t.lr_deform), "name": name}
            for name, p in groups.items() if p
        ]
        optimizer = torch.optim.Adam(params)
        scheduler = torch.optim.lr_scheduler.StepLR(
            optimizer, step_size=lr_decay_period(t.steps, t.lr_decay_every), gamma=t.lr_decay
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1},
        }

    def _parameter_groups(self) -> dict[str, list[torch.nn.Parameter]]:
        """The model's ``parameter_groups()`` (code / deform / field); a model without it
        trains every parameter at ``lr_deform``; a rigidity prior's parameters, if any, too."""
        if hasattr(self.model, "parameter_groups"):
            groups = {k: list(v) for k, v in self.model.parameter_groups().items()}
        else:
            groups = {"deform": list(self.model.parameters())}
        grouped = {id(p) for ps in groups.values() for p in ps}
        rest = [p for p in self.parameters() if id(p) not in grouped and p.requires_grad]
        if rest:
            groups["other"] = rest
        return groups

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["tapkit"] = {"fingerprint": self.fingerprint, "nan_skipped": self.nan_skipped}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.nan_skipped = int(checkpoint.get("tapkit", {}).get("nan_skipped", 0))
