"""Kind ``loss``: one term of test-time optimisation's loss.

A term is one registered object: its config dataclass (the ``loss.<name>`` node, with its
weight and schedule: :class:`~tapkit.engine.config.TermConfig` or
:class:`~tapkit.engine.config.RampedTermConfig`), what it needs the pair sampler to draw
(:meth:`LossTerm.sampling`), its compute (:meth:`LossTerm.__call__`) and its logged name
(``loss/<name>``, ``weight/<name>``). The engine sums ``weight(step) * term(inputs)`` over
the run's terms in registration order (tapkit's built-ins first), and never computes a term
whose weight is 0 at the step. A plugin adds a term without touching tapkit::

    @hookimpl
    def tapkit_register_components(registry):
        registry.add("loss", "smooth_depth", SmoothDepthConfig, "my_pkg.terms.SmoothDepth")

and it is switched on with ``loss.smooth_depth.value=1``. A term that needs something
computed once from the clip (not per step) does it in :meth:`LossTerm.prepare`.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from tapkit.components.deformation import DeformationModel
    from tapkit.components.rigidity import RigidityPrior
    from tapkit.engine.batch import PairBatch, PairOutputs
    from tapkit.engine.config import RenderConfig

#: The tool-mask targets a term may ask the sampler for: the binary mask or the signed
#: distance field of each frame (:func:`tapkit.engine.losses.tool_distance_field`).
TOOL_FIELDS = ("binary", "distance")


@dataclass(frozen=True)
class Sampling:
    """What a term needs the pair sampler to draw.

    Attributes:
        match_fraction: share of each pair's points to take from long-range matches (0: none
            for this term). The sampler takes the largest share any term asks for.
        tool_field: the per-frame tool target it samples at predictions (``batch.tool_field_j``),
            one of :data:`TOOL_FIELDS`, or None for no preference.
    """

    match_fraction: float = 0.0
    tool_field: str | None = None


@dataclass(frozen=True)
class TermInputs:
    """What a term computes from at one step.

    Attributes:
        batch: the pairs (:class:`~tapkit.engine.batch.PairBatch`: B pairs x N points).
        outputs: the forward pass (:class:`~tapkit.engine.batch.PairOutputs`).
        model: the deformation model (a term may run it again, e.g. scene flow).
        rigidity: the rigidity prior component, or None (``rigidity=none``).
        render: the ``render`` config (depth range, layer split).
        drop_max: ``loss.drop_max``: robust means drop the largest residual.
    """

    batch: PairBatch
    outputs: PairOutputs
    model: DeformationModel
    rigidity: RigidityPrior | None
    render: RenderConfig
    drop_max: bool = True


class LossTerm(ABC):
    """One loss term.

    Args:
        config: the term's config dataclass (``loss.<name>``); ``value`` is its weight and,
            for a ramped term, ``start`` / ``end`` its schedule in fractions of
            ``train.steps``.
    """

    #: The term needs tool masks (it is skipped in a run without them).
    needs_masks: bool = False

    def __init__(self, config: Any) -> None:
        self.config = config
        #: The weight schedule (None: the constant ``value``), made once: weight() runs
        #: every step.
        self.ramp = config.ramp() if hasattr(config, "ramp") else None

    @property
    def name(self) -> str:
        """The logged name (``loss/<name>``) and the config key (``loss.<name>``)."""
        return str(self.config.name)

    def weight(self, step: int, total_steps: int) -> float:
        """The weight at ``step`` (a Python float: schedules never touch the device)."""
        from tapkit.engine.schedule import weight_at

        if self.ramp is None:
            return float(self.config.value)
        return weight_at(self.ramp, step, total_steps)

    @property
    def ramped(self) -> bool:
        """The weight changes over the run (it is logged as ``weight/<name>``)."""
        return self.ramp is not None

    def enabled(self) -> bool:
        """The term can be non-zero at some step (a weight of 0 is never computed)."""
        return float(self.config.value) != 0.0

    def sampling(self) -> Sampling:
        """What this term needs the sampler to draw (nothing by default)."""
        return Sampling()

    def applies(self, inputs: TermInputs) -> bool:
        """Whether the term can be computed on these inputs (e.g. the run has tool masks)."""
        return not self.needs_masks or inputs.batch.tool_field_j is not None

    def prepare(self, supervision: Any, frames: Any = None) -> dict[str, Any] | None:
        """Precompute, once before training, what the term needs from the clip's supervision
        (flows, masks: :class:`~tapkit.preprocess.supervision.Supervision`) and its frames
        (uint8 [T, H, W, 3] RGB at the supervision's resolution, or None), e.g. an estimate
        every step reads. The TTO tracker calls it for every enabled term. Returns what
        metrics.json's ``runtime.loss.<name>`` records (None: nothing); by default nothing."""
        return None

    @abstractmethod
    def __call__(self, inputs: TermInputs) -> torch.Tensor:
        """The unweighted term, a scalar tensor with gradient to the model's parameters."""

    def describe(self) -> dict[str, Any]:
        """What metrics.json records for the term: its config."""
        return dataclasses.asdict(self.config)


def combined_sampling(terms: list[LossTerm]) -> Sampling:
    """What the sampler draws for a run's terms: the largest match share any term asks for,
    and the one tool field they ask for (the distance field when none does).

    Raises:
        ConfigError: two terms ask for different tool fields.
    """
    from tapkit.errors import ConfigError

    needs = {term.name: term.sampling() for term in terms}
    fields = {name: need.tool_field for name, need in needs.items() if need.tool_field}
    if len(set(fields.values())) > 1:
        asked = ", ".join(f"loss.{name} wants {field}" for name, field in sorted(fields.items()))
        raise ConfigError(f"the loss terms ask for different tool-mask targets ({asked})",
                          hint="give them the same form (e.g. loss.mask.form)")
    for name, field in fields.items():
        if field not in TOOL_FIELDS:
            raise ConfigError(f"loss.{name} asks for tool field {field!r}",
                              hint=f"a term's Sampling.tool_field is one of {TOOL_FIELDS}")
    return Sampling(
        match_fraction=max((need.match_fraction for need in needs.values()), default=0.0),
        tool_field=next(iter(fields.values()), "distance"),
    )
