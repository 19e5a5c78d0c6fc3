"""The value rules of tapkit's own config dataclasses (:mod:`tapkit.validate` applies them).

Kept apart from the dataclasses so that the config modules stay light and their fields' rules
are read in one place. A plugin's config adds its own checks with a ``validate()`` method or
:func:`tapkit.validate.register_rules`.
"""

from __future__ import annotations

from tapkit.builtin import config as builtin
from tapkit.components.base import WeightedConfig
from tapkit.config import EvalConfig, OutputConfig
from tapkit.data import config as data
from tapkit.engine import config as engine
from tapkit.engine.config import Ramp, RenderConfig, TrainConfig
from tapkit.engine.precision import PRECISIONS  # Lightning's names, and auto
from tapkit.models.config import KMeansARAPConfig, RealNVPConfig
from tapkit.preprocess.config import PreprocessConfig
from tapkit.trackers import config as trackers
from tapkit.validate import (
    Rule,
    at_least,
    between,
    each,
    finite,
    one_of,
    positive,
    register_rules,
)

#: Seeds Lightning's ``seed_everything`` takes; outside them it picks a random seed instead.
SEED = Rule(lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**32,
            "it must be an integer in [0, 4294967295]")

_COUNT = at_least(1, integer=True)
_NON_NEGATIVE_INT = at_least(0, integer=True)
_WEIGHT = at_least(0)
_SHARE = between(0, 1)


def _device(value: object) -> bool:
    text = str(value)
    return text in ("auto", "cpu", "cuda") or (text.startswith("cuda:") and text[5:].isdigit())


DEVICE = Rule(_device, "choose auto, cpu, cuda or cuda:N")

register_rules(TrainConfig, {
    "steps": at_least(1, integer=True, optional=True), "steps_per_frame": positive(),
    "pairs_per_step": _COUNT, "points_per_pair": _COUNT,
    "lr_code": positive(), "lr_deform": positive(), "lr_field": positive(),
    "lr_decay": between(0, 1, open_low=True), "lr_decay_every": positive(),
    "start_interval": _COUNT, "interval_growth": at_least(0, optional=True),
    "interval_reach": between(0, 1, open_low=True),
    "adjacent_share": _SHARE, "tool_point_share": _SHARE,
    "tool_flow_max_interval": at_least(1, integer=True, optional=True),
    "match_min_score": finite(), "match_pair_share": _SHARE, "tool_match_share": _SHARE,
    "preload_max_mb": _NON_NEGATIVE_INT, "lazy_cache_pairs": _COUNT, "grad_clip": at_least(0),
    "precision": Rule(lambda v: str(v) in PRECISIONS, f"choose one of {', '.join(PRECISIONS)}"),
    "host_allocator": one_of(("tuned", "system")),
    "nan_policy": one_of(("skip", "stop")),
    "checkpoint_every": _COUNT, "log_every": _COUNT, "seed": SEED,
    "num_workers": _NON_NEGATIVE_INT,
})

register_rules(Ramp, {"value": _WEIGHT, "start": at_least(0), "end": at_least(0)})

# Loss terms: every weight is a finite number, schedules are fractions of train.steps.
register_rules(engine.TermConfig, {"value": _WEIGHT})
register_rules(engine.RampedTermConfig, {"start": at_least(0), "end": at_least(0)})
register_rules(engine.FlowTermConfig, {"validity": one_of(("and", "or"))})
register_rules(engine.FlowGradTermConfig, {"validity": one_of(("and", "or"))})
register_rules(engine.SceneFlowTermConfig, {"points": _COUNT})
register_rules(engine.MaskTermConfig, {"form": one_of(("distance", "reference")),
                                       "tissue_weight": _WEIGHT, "margin": at_least(0)})
register_rules(engine.LayersTermConfig, {"margin": at_least(0)})
register_rules(engine.LongTermTermConfig, {"match_fraction": _SHARE})

register_rules(RenderConfig, {
    "samples_per_ray": _COUNT, "min_depth": finite(), "max_depth": finite(),
    "correspondence_samples": at_least(1, integer=True, optional=True),
    "layer_split": finite(optional=True),
    "occlusion_epsilon": positive(optional=True),
})

register_rules(PreprocessConfig, {
    "schedule": one_of(("auto", "all", "window")), "window_intervals": each(_COUNT),
    "all_pairs_max_frames": _COUNT, "match_budget_per_frame": positive(optional=True),
    "match_max_interval": at_least(1, integer=True, optional=True),
    "max_interval": at_least(1, integer=True, optional=True), "batch_pairs": _COUNT,
    "chain_threads": at_least(1, integer=True, optional=True),
    "cycle_threshold": positive(), "occlusion_factor": positive(),
    "occlusion_max_interval": _NON_NEGATIVE_INT, "appearance_min_interval": _COUNT,
    "appearance_patch": Rule(lambda v: isinstance(v, int) and v >= 1 and v % 2 == 1,
                             "it must be a positive odd integer"),
    "appearance_threshold": between(-1, 1), "appearance_flat_std": at_least(0),
    "appearance_flat_rgb": at_least(0), "chain_rgb_threshold": positive(),
    "matcher_pairs": one_of(("all", "budget")), "min_match_interval": _COUNT,
    "match_budget": _COUNT, "match_flow_check_px": positive(),
})


def _protocols() -> tuple[str, ...]:
    from tapkit.eval.protocol import ScoreProtocol

    return tuple(p.value for p in ScoreProtocol)


def _oob_rules() -> tuple[str, ...]:
    from tapkit.eval.protocol import OutOfBoundsRule

    return tuple(r.value for r in OutOfBoundsRule)


register_rules(EvalConfig, {"protocol": one_of(_protocols()), "oob_rule": one_of(_oob_rules())})
register_rules(OutputConfig, {"trail": _NON_NEGATIVE_INT, "dense_grid": _NON_NEGATIVE_INT})

# Data -------------------------------------------------------------------------------------

_RESOLUTION = Rule(
    lambda v: len(v) == 2 and all(isinstance(x, int) for x in v)
    and all(x == -1 or x >= 1 for x in v) and list(v) != [-1, -1],
    "it must be [w, h] with positive pixels (one may be -1: keep the aspect), or null",
    optional=True,
)
register_rules(data.DataConfig, {"resolution": _RESOLUTION,
                                 "max_frames": at_least(2, integer=True, optional=True),
                                 "stride": _COUNT})
register_rules(data.DemoDataConfig, {
    "num_frames": at_least(2, integer=True), "width": at_least(16, integer=True),
    "height": at_least(16, integer=True), "difficulty": one_of(("easy", "medium", "hard")),
    "num_instruments": one_of((1, 2)), "out_of_view": one_of(("occluded", "unlabelled")),
})
register_rules(data.SurgicalMotionDataConfig, {
    "out_of_view": one_of(("occluded", "unlabelled")), "fps": positive(),
    "mask_threshold": finite()})
register_rules(data.VideoDataConfig, {"grid_step": positive(), "grid_frame": _NON_NEGATIVE_INT,
                                      "grid_margin": at_least(0, optional=True),
                                      "mask_threshold": finite()})
register_rules(data.TapVidDataConfig, {"query_mode": one_of(("first", "strided")),
                                       "query_stride": _COUNT})
register_rules(data.SparseDataConfig, {"fps": positive(), "mask_threshold": finite()})

# Components ---------------------------------------------------------------------------------

register_rules(WeightedConfig, {"device": DEVICE})
register_rules(builtin.DISConfig, {
    "preset": one_of(("ultrafast", "fast", "medium")),
    "finest_scale": at_least(0, integer=True, optional=True),
    "variational_iterations": at_least(0, integer=True, optional=True),
    "threads": _NON_NEGATIVE_INT})
register_rules(builtin.FarnebackConfig, {
    "pyr_scale": between(0, 1, open_low=True), "levels": _COUNT, "winsize": _COUNT,
    "iterations": _COUNT, "poly_n": _COUNT, "poly_sigma": positive()})
register_rules(builtin.SIFTConfig, {
    "max_features": _COUNT, "ratio": between(0, 1, open_low=True), "neighbours": _COUNT,
    "consistency_px": positive(), "contrast_threshold": at_least(0)})
register_rules(builtin.FileMasksConfig, {"threshold": finite()})
register_rules(builtin.ColorMasksConfig, {
    "max_saturation": _SHARE, "min_value": _SHARE, "max_redness": between(-1, 1),
    "open_radius": _NON_NEGATIVE_INT, "close_radius": _NON_NEGATIVE_INT,
    "min_area_fraction": _SHARE, "temporal_window": _COUNT, "work_width": _NON_NEGATIVE_INT})
register_rules(trackers.FlowChainConfig, {
    "cycle_threshold": positive(), "relative_threshold": at_least(0), "batch_pairs": _COUNT})
register_rules(trackers.TTOConfig, {
    "occlusion_threshold": between(0, 1), "query_batch": _COUNT,
    "mask_occlusion": one_of(("off", "tissue", "all")), "mask_occlusion_px": _NON_NEGATIVE_INT})
register_rules(RealNVPConfig, {
    "num_couplings": _COUNT, "coupling_hidden": _COUNT, "coupling_layers": _COUNT,
    "pe_freqs": _NON_NEGATIVE_INT, "pe_proj_dim": _COUNT, "code_dim": _COUNT,
    "code_hidden": _COUNT, "code_layers": _COUNT, "code_alpha": positive(),
    "affine_layers": _COUNT, "affine_hidden": _COUNT, "field_hidden": _COUNT,
    "field_layers": _COUNT, "field_alpha": positive(), "gabor_input_scale": positive(),
    "s_clamp": positive(),
    "coupling_order": Rule(lambda v: isinstance(v, str) and len(v) >= 1
                           and set(v) <= set("xyz"),
                           "it must be a string of x, y and z, one per coupling"),
})
register_rules(KMeansARAPConfig, {
    "clusters": _COUNT, "iterations": _COUNT, "form": one_of(("distance", "reference")),
    "max_points": at_least(2, integer=True)})
