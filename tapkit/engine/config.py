"""The ``train``, ``loss`` and ``render`` config nodes of test-time optimisation.

Loss schedules are given as fractions of ``train.steps``, so that a preset with fewer steps
reaches every term (the reference's absolute step numbers are these fractions of 100k:
``preset=paper`` reproduces them exactly).
"""

from __future__ import annotations

from dataclasses import dataclass, field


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


@dataclass
class RenderConfig:
    """Rays, compositing and correspondences (REFERENCE.md section 2.4)."""

    samples_per_ray: int = 32  # K: depth samples per ray
    min_depth: float = 0.0  # near end of the orthographic depth range
    max_depth: float = 2.0  # far end
    stratified: bool = True  # jitter training samples within their bins (inference: fixed)
    alpha_uses_interval: bool = False  # alpha = 1 - exp(-sigma * delta) (reference: no delta)
    renormalize: bool = False  # divide composited points by the sum of weights (reference: no)
    max_weight_inference: bool = True  # inference takes the max-weight sample (reference)
    occlusion_epsilon: float | None = None  # depth margin of the occlusion test (null:
    #                                        the reference's 1.1 * depth range / K)
    correspondence_samples: int | None = None  # training: map only each ray's M highest-
    #     weight samples to frame j (null: all K, the reference). Density and colour still
    #     see all K; the M carry the ray's whole weight. Fast-preset step, fp32, 2-core
    #     AVX2 host: K=16 2.17 s, K=16 M=4 1.21 s, K=8 0.91 s (docs/results.md).


@dataclass
class LossConfig:
    """Every loss term's weight and schedule, and the switches that reproduce the reference."""

    flow: float = 1.0  # flow L1 (pixels), constant
    flow_grad: Ramp = field(default_factory=lambda: Ramp(0.1, 0.0, 0.5))  # flow "gradient"
    photometric: Ramp = field(default_factory=lambda: Ramp(10.0, 0.0, 0.5))  # rgb + rgb grad
    depth_range: float = 10.0  # keep mapped samples inside [min_depth, max_depth]
    distortion: Ramp = field(default_factory=lambda: Ramp(10.0, 0.4, 0.6))  # mip-NeRF 360
    scene_flow: float = 20.0  # scene-flow smoothness (reference sets 20)
    scene_flow_points: int = 64  # points per pair the smoothness term uses (N/4)
    sphere: float = 0.0  # canonical-sphere prior (reference: computed, weight 0)
    mask: Ramp = field(default_factory=lambda: Ramp(0.0, 0.2, 0.2))  # tool-mask loss
    rigidity: Ramp = field(default_factory=lambda: Ramp(0.0, 0.2, 0.2))  # rigidity prior
    long_term: Ramp = field(default_factory=lambda: Ramp(0.0, 0.0, 0.0))  # long-range matches
    layers: Ramp = field(default_factory=lambda: Ramp(0.0, 0.0, 0.0))  # tools in front (masks)
    layer_split: float | None = None  # depth between tool and tissue layers (null: the middle)
    layer_margin: float = 0.1  # half the depth gap kept between the layers
    layered_correspondence: bool = False  # each point moves with its own layer (tool points:
    #                                       samples in front of layer_split; tissue: behind)
    match_fraction: float = 0.25  # share of each pair's points taken from matches (SM: 64/256)
    flow_validity: str = "and"  # "and": loader validity AND in range; "or": the reference bug
    mask_loss: str = "distance"  # "distance": signed-distance field; "reference": the
    #                               reference's one-sided bilinear MSE on the binary mask
    mask_tissue_weight: float = 0.0  # distance loss: weight of keeping tissue points off the
    #                                  tools (0 = one-sided: tissue a tool occludes in frame j
    #                                  legitimately projects onto it)
    mask_margin: float = 0.0  # distance loss: how far inside the tool (normalised units) a
    #                           tool point must land
    drop_max: bool = True  # robust L1 drops the largest residual (reference quantile=1)


@dataclass
class TrainConfig:
    """Optimisation and sampling (REFERENCE.md section 4)."""

    steps: int = 100_000  # optimisation steps
    pairs_per_step: int = 8  # B: frame pairs per step
    points_per_pair: int = 256  # N: points per pair (flow + match points)
    lr_code: float = 1e-3  # Adam learning rate of the per-frame latent-code network
    lr_deform: float = 1e-4  # ... of the bijections
    lr_field: float = 3e-4  # ... of the canonical colour/density field
    lr_decay: float = 0.5  # StepLR factor
    lr_decay_every: float = 0.2  # fraction of steps between decays (reference 20k of 100k)
    start_interval: int = 20  # the pair-interval curriculum starts at this max |i - j|
    interval_growth: float = 5e-4  # ... and grows by this per step (reference 1/2000)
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
    #                            which mutes the long-term loss where it matters, REFERENCE 7.7)
    preload_max_mb: int = 3072  # preload flows (torch, in RAM) when they fit; else load lazily
    lazy_cache_pairs: int = 256  # frame pairs kept in memory when loading lazily
    grad_clip: float = 0.0  # global-norm gradient clipping (0 = off)
    precision: str = "auto"  # "auto" (bf16-mixed where the hardware runs bf16 natively, else
    #                          32-true: tapkit.engine.precision), "32-true", "bf16-mixed", ...
    tf32: bool = True  # allow TF32 matmuls on CUDA (the reference's torch 1.10 did)
    host_allocator: str = "tuned"  # "tuned": glibc keeps large CPU buffers in the heap (no
    #                                page faults every step: the paper step 24-32 -> 15-17 s
    #                                on 2 cores); "system": malloc as it is
    #                                (tapkit.engine.allocator)
    nan_policy: str = "skip"  # "skip" the step and log it, or "stop" with a clear error
    checkpoint_every: int = 1000  # steps between checkpoints (resume source)
    resume: bool = True  # continue from <run dir>/checkpoints/last.ckpt when it exists
    resume_from: str | None = None  # or from this checkpoint file / run dir (weights-only load)
    log_every: int = 50  # steps between logged scalars
    seed: int = 1234  # the run's seed
    num_workers: int = 0  # DataLoader workers (the sampler is cheap: 0 keeps it in-process;
    #                       batches are a pure function of (seed, rank, batch index) either way)
