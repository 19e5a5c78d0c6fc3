"""The Lightning module of test-time optimisation: every loss of REFERENCE.md section 3.2,
weighted and scheduled from the ``loss`` config, and the reference's optimiser.

The module receives built components (the deformation model and the rigidity prior are
built by :class:`~tapkit.engine.tracker.TTOTracker` through ``context.build``); it never
instantiates one itself.

Per step, with w(.) the term's schedule at the current step (:func:`weight_at`, fractions of
``train.steps``):

    L = flow * L_flow + w(flow_grad) L_fgrad + w(photometric) (L_rgb + L_rgbgrad)
      + depth_range * L_depth + w(distortion) L_dist + scene_flow * L_sf + sphere * L_sphere
      + w(mask) L_mask + w(rigidity) L_rigid + w(long_term) L_lt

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
from tapkit.components.rigidity import RigidityPrior
from tapkit.engine import losses as Lo
from tapkit.engine.batch import PairBatch, PairOutputs
from tapkit.engine.config import LossConfig, RenderConfig, TrainConfig
from tapkit.engine.forward import forward_pairs
from tapkit.engine.render import gather_samples, lift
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
        train: the ``train`` config.
        loss: the ``loss`` config.
        render: the ``render`` config.
        fingerprint: a string identifying the run's configuration; stored in checkpoints so
            a resume can refuse one made with a different configuration.
    """

    def __init__(
        self,
        model: DeformationModel,
        rigidity: RigidityPrior | None,
        train: TrainConfig,
        loss: LossConfig,
        render: RenderConfig,
        fingerprint: str = "",
    ) -> None:
        super().__init__()
        self.model = model
        self.rigidity = rigidity
        self.train_config = train
        self.loss_config = loss
        self.render_config = render
        self.fingerprint = fingerprint
        if train.nan_policy not in ("skip", "stop"):
            raise ValueError(f"train.nan_policy must be 'skip' or 'stop', got {train.nan_policy!r}")
        if loss.mask_loss not in ("distance", "reference"):
            raise ValueError(f"loss.mask_loss must be 'distance' or 'reference', got "
                             f"{loss.mask_loss!r}")
        self.nan_skipped = 0

    # Losses -------------------------------------------------------------------------------

    def weights(self, step: int) -> dict[str, float]:
        """Every term's weight at ``step`` (Python floats: schedules never touch the device)."""
        c, total = self.loss_config, self.train_config.steps
        return {
            "flow": float(c.flow),
            "flow_grad": Lo.weight_at(c.flow_grad, step, total),
            "photometric": Lo.weight_at(c.photometric, step, total),
            "depth_range": float(c.depth_range),
            "distortion": Lo.weight_at(c.distortion, step, total),
            "scene_flow": float(c.scene_flow),
            "sphere": float(c.sphere),
            "mask": Lo.weight_at(c.mask, step, total),
            "rigidity": Lo.weight_at(c.rigidity, step, total) if self.rigidity is not None
            else 0.0,
            "long_term": Lo.weight_at(c.long_term, step, total),
            "layers": Lo.weight_at(c.layers, step, total),
        }

    def losses(
        self, batch: PairBatch, out: PairOutputs, weights: dict[str, float]
    ) -> dict[str, torch.Tensor]:
        """The unweighted terms whose weight is non-zero (scalars)."""
        c = self.loss_config
        drop = c.drop_max
        terms: dict[str, torch.Tensor] = {}
        flow_sel = Lo.flow_mask(batch, out, c.flow_validity)
        if weights["flow"]:
            terms["flow"] = Lo.flow_loss(out.xy_j, batch.xy_j, batch.weight, flow_sel, drop)
        if weights["flow_grad"]:
            terms["flow_grad"] = Lo.gradient_loss(out.xy_j, batch.xy_j, batch.weight, flow_sel,
                                                  drop)
        if weights["photometric"]:
            terms["photometric"] = Lo.photometric(out.rgb, batch.rgb_i, Lo.query_in_frame(batch),
                                                  drop)
        if weights["depth_range"]:
            terms["depth_range"] = Lo.depth_range_loss(
                out.samples_j[..., 2], self.render_config.min_depth, self.render_config.max_depth
            )
        if weights["distortion"]:
            terms["distortion"] = Lo.distortion_loss(out.depths, out.weights)
        if weights["scene_flow"]:
            m = min(c.scene_flow_points, batch.xy_i.shape[1])
            depths, canonical = out.depths[:, :m], out.canonical[:, :m]
            if out.corr_index is not None:  # only the samples that carry the correspondence
                index = out.corr_index[:, :m]
                depths = depths.gather(2, index)
                canonical = gather_samples(canonical, index)
            samples_i = lift(batch.xy_i[:, :m], depths, batch.height, batch.width)
            terms["scene_flow"] = Lo.scene_flow_smoothness(
                self.model, canonical, samples_i, batch.frames_i, self.model.num_frames, drop,
            )
        if weights["sphere"]:
            terms["sphere"] = Lo.sphere_loss(out.canonical)
        if weights["mask"] and batch.tool_field_j is not None:
            if c.mask_loss == "reference":
                terms["mask"] = Lo.mask_loss_reference(
                    out.xy_j, batch.tool_i, batch.tool_field_j, out.in_range
                )
            else:
                terms["mask"] = Lo.mask_loss_distance(
                    out.xy_j, batch.tool_i, batch.tool_field_j, out.in_range,
                    tissue_weight=c.mask_tissue_weight, margin=c.mask_margin,
                )
        if weights["rigidity"] and self.rigidity is not None:
            terms["rigidity"] = self.rigidity(out.x_i, out.x_j, batch.tool_i > 0.5)
        if weights["layers"] and batch.tool_field_j is not None:
            r = self.render_config
            split = c.layer_split if c.layer_split is not None else (r.min_depth + r.max_depth) / 2
            terms["layers"] = Lo.layer_loss(
                out.x_i[..., 2], out.x_j[..., 2], batch.tool_i, out.in_range, split, c.layer_margin
            )
        if weights["long_term"] and bool(c.match_fraction):
            terms["long_term"] = Lo.long_term_loss(
                out.xy_j, batch.xy_j, batch.weight, Lo.match_mask(batch, out), drop
            )
        return terms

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
            for name in ("mask", "rigidity", "long_term", "layers", "distortion", "photometric"):
                self.log(f"weight/{name}", weights[name], batch_size=size)
            sampler = getattr(getattr(self._trainer, "datamodule", None), "sampler", None)
            if sampler is not None:
                self.log("train/max_interval", float(sampler.interval(index)), batch_size=size)
        return total

    def _layers(self, pairs: PairBatch) -> tuple[torch.Tensor | None, float | None]:
        """(layer int [B, N], split) for ``loss.layered_correspondence``, else (None, None).
        Points on a tool in frame i are tool points (1), the others tissue (-1)."""
        c = self.loss_config
        if not c.layered_correspondence or pairs.tool_field_j is None:  # no masks
            return None, None
        r = self.render_config
        split = c.layer_split if c.layer_split is not None else (r.min_depth + r.max_depth) / 2
        return torch.where(pairs.tool_i > 0.5, 1, -1), float(split)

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
