"""The built-in loss terms as registered ``loss`` components (:mod:`tapkit.components.loss`).

Each class is one term: it reads its own config (``loss.<name>``), says what it needs the
sampler to draw, and computes itself from the step's :class:`TermInputs`; the math is in the
sibling modules. They are registered by :mod:`tapkit.engine.plugin` in the order the engine
sums them (which fixes the float sum, so the same seed gives the same tracks).
"""

from __future__ import annotations

import numpy as np
import torch

from tapkit.components.loss import LossTerm, Sampling, TermInputs
from tapkit.engine.losses import data, geometry, robust, tools
from tapkit.engine.render import gather_samples, lift


class FlowTerm(LossTerm):
    """Flow L1 in pixels on the flow points (``loss.flow``)."""

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        b, out = inputs.batch, inputs.outputs
        selected = data.flow_mask(b, out, self.config.validity)
        return data.flow_loss(out.xy_j, b.xy_j, b.weight, selected, inputs.drop_max)


class FlowGradTerm(LossTerm):
    """The reference's flow "gradient" loss on the flow points (``loss.flow_grad``)."""

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        b, out = inputs.batch, inputs.outputs
        selected = data.flow_mask(b, out, self.config.validity)
        return robust.gradient_loss(out.xy_j, b.xy_j, b.weight, selected, inputs.drop_max)


class PhotometricTerm(LossTerm):
    """Rendered colour of the query pixels inside frame i (``loss.photometric``)."""

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        b = inputs.batch
        return data.photometric(inputs.outputs.rgb, b.rgb_i, data.query_in_frame(b),
                                inputs.drop_max)


class DepthRangeTerm(LossTerm):
    """Mapped sample depths inside the render depth range (``loss.depth_range``)."""

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        r = inputs.render
        return geometry.depth_range_loss(inputs.outputs.samples_j[..., 2], r.min_depth,
                                         r.max_depth)


class DistortionTerm(LossTerm):
    """mip-NeRF 360's distortion of the compositing weights (``loss.distortion``)."""

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        return geometry.distortion_loss(inputs.outputs.depths, inputs.outputs.weights)


class SceneFlowTerm(LossTerm):
    """Scene-flow smoothness of the first ``points`` points of each pair (``loss.scene_flow``)."""

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        b, out = inputs.batch, inputs.outputs
        m = min(int(self.config.points), b.xy_i.shape[1])
        depths, canonical = out.depths[:, :m], out.canonical[:, :m]
        if out.corr_index is not None:  # only the samples that carry the correspondence
            index = out.corr_index[:, :m]
            depths = depths.gather(2, index)
            canonical = gather_samples(canonical, index)
        samples_i = lift(b.xy_i[:, :m], depths, b.height, b.width)
        return geometry.scene_flow_smoothness(inputs.model, canonical, samples_i, b.frames_i,
                                              inputs.model.num_frames, inputs.drop_max)


class SphereTerm(LossTerm):
    """Canonical points kept near the unit sphere (``loss.sphere``)."""

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        return geometry.sphere_loss(inputs.outputs.canonical)


class MaskTerm(LossTerm):
    """SurgMotion's tool-mask loss (``loss.mask``): the reference's one-sided MSE on the binary
    mask (``form=reference``) or tapkit's signed-distance form."""

    needs_masks = True

    def sampling(self) -> Sampling:
        return Sampling(tool_field="binary" if self.config.form == "reference" else "distance")

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        b, out, c = inputs.batch, inputs.outputs, self.config
        if c.form == "reference":
            return tools.mask_loss_reference(out.xy_j, b.tool_i, b.tool_field_j, out.in_range)
        return tools.mask_loss_distance(out.xy_j, b.tool_i, b.tool_field_j, out.in_range,
                                        tissue_weight=c.tissue_weight, margin=c.margin)


class RigidityTerm(LossTerm):
    """The ``rigidity`` component's cost on the tool points (``loss.rigidity``); skipped
    with ``rigidity=none``."""

    def applies(self, inputs: TermInputs) -> bool:
        return inputs.rigidity is not None

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        out = inputs.outputs
        return inputs.rigidity(out.x_i, out.x_j, inputs.batch.tool_i > 0.5)


class LayersTerm(LossTerm):
    """Tools in front of ``render.layer_split``, tissue behind it (``loss.layers``)."""

    needs_masks = True

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        out = inputs.outputs
        return tools.layer_loss(out.x_i[..., 2], out.x_j[..., 2], inputs.batch.tool_i,
                                out.in_range, inputs.render.layer_split_depth(),
                                self.config.margin)


class LongTermTerm(LossTerm):
    """SurgMotion's long-term loss on the match points (``loss.long_term``); the sampler
    draws ``match_fraction`` of each pair's points from matches while the term is on."""

    def enabled(self) -> bool:
        return super().enabled() and bool(self.config.match_fraction)

    def sampling(self) -> Sampling:
        # A run whose long-term weight is 0 draws no match points: an OmniMotion run or an
        # ablation row without the term keeps every point for flow.
        return Sampling(match_fraction=float(self.config.match_fraction) if self.enabled()
                        else 0.0)

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        b, out = inputs.batch, inputs.outputs
        return data.flow_loss(out.xy_j, b.xy_j, b.weight, data.match_mask(b, out),
                              inputs.drop_max)


class ToolMotionTerm(LossTerm):
    """tapkit's tool-motion term (``loss.tool_motion``, issue 13): each point on an instrument
    in frame i is supervised with where that instrument's estimated 2-D similarity motion
    takes it in frame j (:mod:`tapkit.engine.losses.motion`), an L1 in pixels weighted by the
    estimate's uncertainty. The estimate is made once, in :meth:`prepare`, from the run's
    tool masks and adjacent flows: flow RANSAC where most flow inside the mask agrees, the
    outline alignment of the masks where it does not (blur), so the term holds where flow
    fails; its drift is corrected against key frames by the instruments' texture. Skipped in
    a run without tool masks."""

    needs_masks = True

    def __init__(self, config) -> None:
        super().__init__(config)  # its values are checked by config.validate() (tapkit.validate)
        #: The estimate as tensors (:class:`~tapkit.engine.losses.motion.MotionTargets`),
        #: set by :meth:`prepare` or :meth:`set_motion`; None: the term does not apply.
        self.targets = None
        self._on_device: dict[str, object] = {}

    def set_motion(self, motion) -> dict:
        """Use this :class:`~tapkit.tools.motion.ToolMotion`; returns its summary."""
        from tapkit.engine.losses.motion import motion_targets
        from tapkit.tools.motion import FLOW, OUTLINE

        self._on_device = {}
        if not motion.masks:  # a clip without instruments: nothing to supervise
            self.targets = None
            return {"ran": False, "reason": "no instrument instance in the tool masks"}
        self.targets = motion_targets(motion, int(self.config.mask_tolerance_px),
                                      int(self.config.interior_px))
        steps = [u[(s == FLOW) | (s == OUTLINE)] for u, s in
                 zip(motion.uncertainty.values(), motion.source.values(), strict=True)]
        steps = np.concatenate(steps) if steps else np.zeros(0)
        return {
            "ran": True, "instances": self.targets.num_instances,
            "steps_from_flow": int(sum((s == FLOW).sum() for s in motion.source.values())),
            "steps_from_outline": int(sum((s == OUTLINE).sum() for s in motion.source.values())),
            "median_step_uncertainty_px": round(float(np.median(steps)), 3) if len(steps) else 0,
            # More than MAX_INSTANCES: those with the fewest mask pixels go unsupervised.
            "instances_left_out": len(motion.masks) - self.targets.num_instances,
        }

    def prepare(self, supervision, frames=None) -> dict:
        """Estimate the instruments' motion from the supervision's masks and adjacent flows,
        and, given the frames (uint8 [T, H, W, 3]), correct its drift by the instruments'
        texture (``motion.photometric``), as ``+method=tool_chain`` does."""
        import time

        from tapkit.errors import DataError
        from tapkit.tools.motion import estimate_tool_motion

        masks = getattr(supervision, "masks", None)
        if masks is None:
            self.targets = None
            return {"ran": False, "reason": "no tool masks (mask=none)"}
        started = time.perf_counter()
        num_frames = int(supervision.num_frames)
        for i, j in ((t, t + 1) for t in range(num_frames - 1)):
            if not (supervision.has_flow(i, j) and supervision.has_flow(j, i)):
                raise DataError(f"loss.{self.name}: the supervision has no flow between "
                                f"adjacent frames {i} and {j}",
                                hint="the preprocessing's schedule must include adjacent pairs")
        forward = np.stack([supervision.flow(t, t + 1).flow for t in range(num_frames - 1)])
        backward = np.stack([supervision.flow(t + 1, t).flow for t in range(num_frames - 1)])
        motion = estimate_tool_motion(np.asarray(masks, bool), forward, backward,
                                      self.config.motion, frames)
        record = self.set_motion(motion)
        record["seconds"] = round(time.perf_counter() - started, 2)
        return record

    def applies(self, inputs: TermInputs) -> bool:
        return self.targets is not None and super().applies(inputs)

    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        from tapkit.engine.losses.motion import correspondences

        b, out = inputs.batch, inputs.outputs
        device = str(b.xy_i.device)
        if device not in self._on_device:
            self._on_device[device] = self.targets.to(b.xy_i.device)
        target, confidence = correspondences(self._on_device[device], b.frames_i, b.frames_j,
                                             b.xy_i, float(self.config.sigma_px))
        selected = confidence > 0
        if self.config.max_interval is not None:
            near = (b.frames_j - b.frames_i).abs() <= int(self.config.max_interval)
            selected &= near[:, None]
        return robust.masked_l1(out.xy_j, target, confidence, selected, normalize=True,
                                drop_max=inputs.drop_max)


def builtin_terms(**nodes: dict) -> list[LossTerm]:
    """tapkit's built-in terms in the order the engine sums them, each with its defaults
    updated by ``nodes[name]`` (e.g. ``mask={"value": 1.0, "form": "reference"}``): the terms
    of :func:`tapkit.engine.fit.fit` outside a run (tests, notebooks).

    Raises:
        ConfigError: an unknown term or option, or a bad value.
    """
    from tapkit.engine.plugin import tapkit_register_components
    from tapkit.errors import ConfigError
    from tapkit.registry import Registry

    registry = Registry()
    tapkit_register_components(registry)
    names = registry.names_in_order("loss")
    unknown = sorted(set(nodes) - set(names))
    if unknown:
        raise ConfigError(f"no built-in loss term {unknown[0]!r}", hint=f"the terms: {names}")
    configs = [registry.config_of("loss", {"name": name, **nodes.get(name, {})},
                                  key=f"loss.{name}") for name in names]
    return [registry.build("loss", config) for config in configs]
