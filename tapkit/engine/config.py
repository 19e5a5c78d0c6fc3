"""The ``train`` and ``render`` config nodes of test-time optimisation, and the configs of
the built-in loss terms (the ``loss.<term>`` nodes).

Loss schedules are given as fractions of ``train.steps``, so that a preset with fewer steps
reaches every term (the reference's absolute step numbers are these fractions of 100k:
``preset=paper`` reproduces them exactly).

Fields that cannot change what is trained (logging, checkpointing, loading, inference-only
options) are marked ``metadata=NOT_TRAINED``: the checkpoint fingerprint leaves them out
(:func:`tapkit.engine.checkpoint.trained_fields`), so changing one resumes a run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tapkit.components.base import ComponentConfig
from tapkit.tools.config import ToolMotionConfig

#: Field metadata of options that do not change what is trained (not fingerprinted).
NOT_TRAINED = {"trained": False}


@dataclass
class Ramp:
    """A loss weight over training: 0 before ``start``, then linear to ``value`` at ``end``
    (a step function when ``end <= start``), constant after. Fractions of ``train.steps``.

    The reference's ``weight_scheduler(step, s0, slope, lo, hi)`` is ``Ramp(value=hi,
    start=s0/steps, end=(s0 + hi/slope)/steps)``.
    """

    value: float = 1.0  # the weight once ramped up
    start: float = 0.0  # fraction of train.steps where it starts (weight 0 before)
    end: float = 0.0  # fraction of train.steps where it reaches value
    # An initialising term: linear from value at fade_start down to 0 at fade_end, 0 after.
    fade_start: float | None = None  # fraction of train.steps where it fades (None: never)
    fade_end: float | None = None  # fraction where it is 0 (at once when <= fade_start)


@dataclass
class RenderConfig:
    """Rays, compositing and correspondences (docs/reference.md §2.4)."""

    samples_per_ray: int = 32  # K: depth samples per ray
    min_depth: float = 0.0  # near end of the orthographic depth range
    max_depth: float = 2.0  # far end
    stratified: bool = True  # jitter training samples within their bins (inference: fixed)
    alpha_uses_interval: bool = False  # alpha = 1 - exp(-sigma * delta) (reference: no delta)
    renormalize: bool = False  # divide composited points by the sum of weights (reference: no)
    # inference takes the max-weight sample (reference)
    max_weight_inference: bool = field(default=True, metadata=NOT_TRAINED)
    # depth margin of the occlusion test (null: the reference's 1.1 * depth range / K)
    occlusion_epsilon: float | None = field(default=None, metadata=NOT_TRAINED)
    correspondence_samples: int | None = None  # training: map only each ray's M highest-
    #     weight samples to frame j (null: all K, the reference). Density and colour still
    #     see all K; the M carry the ray's whole weight. Fast-preset step, fp32, 2-core
    #     AVX2 host: K=16 2.17 s, K=16 M=4 1.21 s, K=8 0.91 s (docs/results.md).
    layer_split: float | None = None  # depth between the tool and tissue layers (null: the
    #                                   middle of [min_depth, max_depth])
    layered_correspondence: bool = False  # training: each point moves with its own layer
    #                                       (tool points: samples in front of layer_split;
    #                                       tissue: behind)

    def layer_split_depth(self) -> float:
        """The depth between the tool and tissue layers (``layer_split``, else the middle)."""
        if self.layer_split is not None:
            return float(self.layer_split)
        return (self.min_depth + self.max_depth) / 2


# -- loss terms --------------------------------------------------------------------------
# Each term of test-time optimisation is a registered ``loss`` component
# (tapkit.components.loss): its config below is the ``loss.<name>`` node, found through the
# registry like any component, so a plugin adds a term by registering its own config and class.


@dataclass
class TermConfig(ComponentConfig):
    """A loss term with a constant weight (``value`` from the first step on)."""

    value: float = 0.0  # the term's weight; 0 = the term is never computed

    def ramp(self) -> Ramp | None:
        """The weight schedule, or None for a constant weight."""
        return None


@dataclass
class RampedTermConfig(TermConfig):
    """A loss term whose weight follows a :class:`Ramp` (fractions of ``train.steps``)."""

    start: float = 0.0  # fraction of train.steps where it starts (weight 0 before)
    end: float = 0.0  # fraction of train.steps where it reaches value

    def ramp(self) -> Ramp | None:
        return Ramp(self.value, self.start, self.end)


@dataclass
class FlowTermConfig(TermConfig):
    """Flow L1 in pixels between the prediction and the flow supervisor's target."""

    name: str = "flow"
    value: float = 1.0  # the weight (reference: the same)
    validity: str = "and"  # "and": loader validity AND in range; "or": the reference bug (7.2)


@dataclass
class FlowGradTermConfig(RampedTermConfig):
    """The reference's flow "gradient" loss (differences of consecutive listed points)."""

    name: str = "flow_grad"
    value: float = 0.1  # the weight (reference: the same)
    end: float = 0.5  # full weight from here (fraction of train.steps)
    validity: str = "and"  # as loss.flow.validity


@dataclass
class PhotometricTermConfig(RampedTermConfig):
    """Rendered colour MSE plus its "gradient" loss."""

    name: str = "photometric"
    value: float = 10.0  # the weight (reference: the same)
    end: float = 0.5  # full weight from here (fraction of train.steps)


@dataclass
class DepthRangeTermConfig(TermConfig):
    """Keeps mapped samples inside [render.min_depth, render.max_depth]."""

    name: str = "depth_range"
    value: float = 10.0  # the weight (reference: the same)


@dataclass
class DistortionTermConfig(RampedTermConfig):
    """mip-NeRF 360's distortion loss on the compositing weights."""

    name: str = "distortion"
    value: float = 10.0  # the weight (reference: the same)
    start: float = 0.4  # ramp starts here (fraction of train.steps)
    end: float = 0.6  # full weight from here (fraction of train.steps)


@dataclass
class SceneFlowTermConfig(TermConfig):
    """Scene-flow smoothness of the samples between frames i - 1, i, i + 1."""

    name: str = "scene_flow"
    value: float = 20.0  # the reference sets 20
    points: int = 64  # points per pair the term uses (N / 4)


@dataclass
class SphereTermConfig(TermConfig):
    """Canonical-sphere prior (the reference computes it with weight 0)."""

    name: str = "sphere"
    value: float = 0.0  # weight (the reference computes it with weight 0)


@dataclass
class MaskTermConfig(RampedTermConfig):
    """SurgMotion's tool-mask loss: tool points land inside frame j's tool masks."""

    name: str = "mask"
    value: float = 0.0  # weight (off; SurgMotion sets 100: docs/methods.md)
    start: float = 0.2  # ramp starts here (fraction of train.steps)
    end: float = 0.2  # full weight from here (fraction of train.steps)
    form: str = "distance"  # "distance": signed-distance field; "reference": the reference's
    #                         one-sided bilinear MSE on the binary mask (7.4)
    tissue_weight: float = 0.0  # distance form: weight of keeping tissue points off the tools
    #                             (0 = one-sided: tissue a tool occludes in frame j
    #                             legitimately projects onto it)
    margin: float = 0.0  # distance form: how far inside the tool (normalised units) a tool
    #                      point must land


@dataclass
class RigidityTermConfig(RampedTermConfig):
    """The rigidity prior's cost (the ``rigidity`` component, e.g. K-means ARAP)."""

    name: str = "rigidity"
    value: float = 0.0  # weight (off; SurgMotion sets 100: docs/methods.md)
    start: float = 0.2  # ramp starts here (fraction of train.steps)
    end: float = 0.2  # full weight from here (fraction of train.steps)


@dataclass
class LayersTermConfig(RampedTermConfig):
    """tapkit's tool layer prior: tools in front of render.layer_split, tissue behind it."""

    name: str = "layers"
    value: float = 0.0  # weight (off; SurgMotion sets 1)
    margin: float = 0.1  # half the depth gap kept between the layers


@dataclass
class LongTermTermConfig(RampedTermConfig):
    """SurgMotion's long-term loss on long-range matches (pixels, like the flow loss)."""

    name: str = "long_term"
    value: float = 0.0  # weight (off; SurgMotion sets 0.3)
    match_fraction: float = 0.25  # share of each pair's points taken from matches (SM: 64/256)


@dataclass
class ToolMotionTermConfig(RampedTermConfig):
    """tapkit's tool-motion term (issue 13): tool points go where their instrument's estimated
    2-D similarity motion (tapkit.tools.motion) takes them, weighted by its uncertainty."""

    name: str = "tool_motion"
    value: float = 0.0  # weight (pixels, like the flow loss; off unless a run sets it)
    sigma_px: float = 8.0  # accumulated outline uncertainty (px) at which a target weighs 1/2
    mask_tolerance_px: int = 2  # a target within this of its instrument's mask at j is on it
    interior_px: int = 0  # only points this far inside their instrument's mask at i (0: all)
    max_interval: int | None = None  # only pairs with |i - j| <= this (null: every pair)
    # The term as an initialisation (measured no better: docs/results.md).
    fade_start: float | None = None  # fraction of train.steps where the weight starts to fade (null: never)
    fade_end: float | None = None  # fraction of train.steps where it reaches 0 (set with fade_start)
    motion: ToolMotionConfig = field(default_factory=ToolMotionConfig)  # the estimate's options

    def ramp(self) -> Ramp | None:
        return Ramp(self.value, self.start, self.end, self.fade_start, self.fade_end)

    def validate(self) -> None:
        """Checked with the rest of the config, before any data is read (tapkit.validate)."""
        if not float(self.sigma_px) > 0:
            raise ValueError(f"sigma_px={self.sigma_px} is not allowed: it must be > 0 (px; "
                             "the accumulated uncertainty at which a target weighs 1/2, e.g. 8)")
        if int(self.mask_tolerance_px) < 0:
            raise ValueError(f"mask_tolerance_px={self.mask_tolerance_px} is not allowed: it "
                             "must be >= 0 (px)")
        if int(self.interior_px) < 0:
            raise ValueError(f"interior_px={self.interior_px} is not allowed: it must be >= 0 "
                             "(px inside the instrument's mask, e.g. 3; 0 for every mask pixel)")
        if self.max_interval is not None and int(self.max_interval) < 1:
            raise ValueError(f"max_interval={self.max_interval} is not allowed: it must be >= 1, "
                             "or null for every pair the sampler draws")
        if (self.fade_start is None) != (self.fade_end is None):
            raise ValueError(f"fade_start={self.fade_start}, fade_end={self.fade_end} is not "
                             "allowed: set both (fractions of train.steps, e.g. 0.5 and 0.7) "
                             "or neither")
        if self.fade_start is not None:
            fade_start, fade_end = float(self.fade_start), float(self.fade_end)
            if not (float(self.end) <= fade_start <= fade_end <= 1.0):
                raise ValueError(
                    f"fade_start={self.fade_start}, fade_end={self.fade_end} is not allowed: "
                    f"they must satisfy end ({self.end}) <= fade_start <= fade_end <= 1")


@dataclass
class TrainConfig:
    """Optimisation and sampling (docs/reference.md §4)."""

    steps: int | None = 100_000  # optimisation steps (null: round(steps_per_frame x T))
    steps_per_frame: float = 15.0  # steps: null: steps per clip frame (preset fast: 600 on
    #                                the 40-frame demo; every frame keeps its share of pairs)
    pairs_per_step: int = 8  # B: frame pairs per step
    points_per_pair: int = 256  # N: points per pair (flow + match points)
    lr_code: float = 1e-3  # Adam learning rate of the per-frame latent-code network
    lr_deform: float = 1e-4  # ... of the bijections
    lr_field: float = 3e-4  # ... of the canonical colour/density field
    lr_decay: float = 0.5  # StepLR factor
    lr_decay_every: float = 0.2  # fraction of steps between decays (reference 20k of 100k)
    start_interval: int = 20  # the pair-interval curriculum starts at this max |i - j|
    interval_growth: float | None = 5e-4  # ... and grows by this per step (reference
    #     1/2000); null: reach the clip's longest flow interval at interval_reach x steps
    #     (rounded to 2 significant figures: 0.055 for 600 steps on 40 frames)
    interval_reach: float = 0.94  # interval_growth: null: the fraction of the run at which
    #                               the curriculum reaches the longest interval with flow
    adjacent_share: float = 0.5  # weight given to each adjacent frame before renormalising
    count_map_sampling: bool = True  # favour pixels with few valid correspondences
    tool_point_share: float = 0.0  # share of each pair's flow points drawn on tool pixels
    #                                (reference 0: tools get points only by their area)
    tool_flow_max_interval: int | None = None  # flow targets of tool pixels count as valid
    #                 only for |i - j| <= this (null: any interval, as the reference). Optical
    #                 flow on fast, blurred instruments is wrong at long intervals even where
    #                 it passes the cycle check; there the mask, rigidity and match terms lead
    match_min_score: float = 0.0  # matches with a lower score are not used (SM LoFTR: 0.5)
    match_pair_share: float = 0.0  # share of each step's pairs drawn uniformly among the pairs
    #                                that have matches, whatever their interval (reference 0:
    #                                matches are used only when the curriculum draws such a pair)
    tool_match_share: float = 0.0  # share of a pair's match points drawn among its matches
    #                                that start on a tool pixel (when it has any; reference 0)
    match_decay: bool = False  # match points get the pair's interval decay (reference: yes,
    #                            which mutes the long-term loss where it matters, docs/reference.md §7.7)
    # preload flows (torch, in RAM) when they fit; else read lazily (the on-disk supervision
    # at the sampled pixels only, memory-mapped)
    preload_max_mb: int = field(default=3072, metadata=NOT_TRAINED)
    # frame pairs kept in memory when reading lazily from a supervision that can only give
    # whole pairs (one without flow_at, e.g. a third party's)
    lazy_cache_pairs: int = field(default=256, metadata=NOT_TRAINED)
    grad_clip: float = 0.0  # global-norm gradient clipping (0 = off)
    precision: str = "auto"  # "auto" (bf16-mixed where the hardware runs bf16 natively, else
    #                          32-true: tapkit.engine.precision), "32-true", "bf16-mixed", ...
    tf32: bool = True  # allow TF32 matmuls on CUDA (the reference's torch 1.10 did)
    # "tuned": glibc keeps large CPU buffers in the heap (no page faults every step: the
    # paper step 24-32 -> 15-17 s on 2 cores); "system": malloc as it is
    # (tapkit.engine.allocator)
    host_allocator: str = field(default="tuned", metadata=NOT_TRAINED)
    nan_policy: str = "skip"  # "skip" the step and log it, or "stop" with a clear error
    # steps between checkpoints (resume source)
    checkpoint_every: int = field(default=1000, metadata=NOT_TRAINED)
    # continue from <run dir>/checkpoints/last.ckpt when it exists
    resume: bool = field(default=True, metadata=NOT_TRAINED)
    # or from this checkpoint file / run dir (weights-only load)
    resume_from: str | None = field(default=None, metadata=NOT_TRAINED)
    log_every: int = field(default=50, metadata=NOT_TRAINED)  # steps between logged scalars
    seed: int = 1234  # the seed of the batch draws (presets: the run's `seed`)
    # DataLoader workers (the sampler is cheap: 0 keeps it in-process; batches are a pure
    # function of (seed, rank, batch index) either way)
    num_workers: int = field(default=0, metadata=NOT_TRAINED)


    def resolved(self, num_frames: int, longest_interval: int) -> TrainConfig:
        """This config with ``steps`` and ``interval_growth`` made explicit for a clip.

        - ``steps`` null: ``max(1, round(steps_per_frame x T))``, linear in the clip, so each
          frame is drawn as often as on the 40-frame demo (600 steps there at 15 per frame).
        - ``interval_growth`` null: the growth that takes the curriculum from
          ``min(start_interval, L)`` to ``L`` (the longest |i - j| that has flow: T - 1 with
          all pairs, the window's 32 on a long clip) at ``interval_reach x steps``, rounded
          to two significant figures (so 600 steps on 40 frames keep the 0.055 the demo was
          tuned at); 0 when the curriculum starts at ``L``.

        Explicit values are kept as they are.

        Args:
            num_frames: T.
            longest_interval: L, the largest |i - j| among the supervision's flow pairs.

        Example:
            >>> t = TrainConfig(steps=None, interval_growth=None, start_interval=8)
            >>> r = t.resolved(40, 39)
            >>> r.steps, r.interval_growth
            (600, 0.055)
            >>> r = t.resolved(200, 32)
            >>> r.steps, r.interval_growth
            (3000, 0.0085)
        """
        from dataclasses import replace

        steps = self.steps
        if steps is None:
            steps = max(1, int(round(self.steps_per_frame * int(num_frames))))
        growth = self.interval_growth
        if growth is None:
            longest = max(1, int(longest_interval))
            rise = longest - min(int(self.start_interval), longest)
            growth = float(f"{rise / (self.interval_reach * steps):.2g}") if rise > 0 else 0.0
        return replace(self, steps=int(steps), interval_growth=growth)


@dataclass
class LossOptions:
    """What the ``loss`` node holds besides one node per registered term (``loss.<term>``)."""

    drop_max: bool = True  # robust L1 drops the largest residual (reference quantile=1, 7.16)
