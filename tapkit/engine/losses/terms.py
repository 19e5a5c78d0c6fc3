"""The built-in loss terms as registered ``loss`` components (:mod:`tapkit.components.loss`).

Each class is one term: it reads its own config (``loss.<name>``), says what it needs the
sampler to draw, and computes itself from the step's :class:`TermInputs`; the math is in the
sibling modules. They are registered by :mod:`tapkit.engine.plugin` in the order the engine
sums them (which fixes the float sum, so the same seed gives the same tracks).
"""

from __future__ import annotations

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
