"""Inference cost: seconds per (query point x target frame) of ``track_points``.

Usage::

    python benchmarks/bench_inference.py                    # ~1-2 min on 2 CPU cores
    python benchmarks/bench_inference.py --quick --out /tmp/i.json   # seconds (tests)
    python benchmarks/bench_inference.py --presets fast --queries 256 --frames 100

What it measures: :func:`tapkit.engine.inference.track_points` (the TTO tracker's inference,
max-weight correspondences and the occlusion ray) on a **random-initialised**
:class:`~tapkit.models.realnvp.RealNVPDeformation`, whose cost does not depend on the
weights, at the model sizes and samples per ray of each preset (``tapkit/conf/preset/*.yaml``:
``fast`` 128-wide networks and 16 samples, ``paper`` the reference's 256/512 widths and 32
samples), for N random queries x T frames of a 320x256 clip (the demo's size; the cost does
not depend on it). Median of ``--repeats`` calls after one warm-up, in:

- ``fp32``: what the tracker runs (it calls ``track_points`` without autocast);
- ``bf16``: the same call under ``torch.autocast(dtype=bfloat16)``, which the model supports
  (its MLPs run in bf16, coordinates, the Gabor filters and the couplings' updates in fp32).

Next to each time, the MACs-based floor: the multiply-adds one point-frame needs, counted
from the model's ``Linear`` layers at the sizes used, at the machine's 2048^2 GEMM rate
measured in the same run. Three counts are reported per point-frame:

- ``reference_rule``: REFERENCE.md 8.5's rule, K (2 B + F) for the correspondence plus
  K (B + F) for the occlusion test, B and F the per-sample MACs of one bijection direction
  and of the field with every Linear applied per sample (as the reference does): 0.22 GMAC
  at the reference's sizes with its 8-layer affine, ~0.19 with the 2 tapkit keeps.
- ``tapkit``: what ``track_points`` does: K (B' + F) for the occlusion ray, one B' for the
  max-weight sample, and the query ray's K (B' + F) shared by the T frames, where B' leaves
  out the per-frame code and time columns (computed once per frame, not per sample).
- ``counted``: every matmul FLOP of one real call (``torch.utils.flop_counter``) / 2 / (N T),
  the check on the ``tapkit`` count (it also sees the Gabor filters' distance GEMMs).

The floor is ``2 x tapkit MACs / GEMM rate``; the ratio time / floor says how far the small
GEMMs (inner dimension 128-512) and the elementwise work are from the big-GEMM peak.
The JSON (``--out``, default ``benchmarks/results/inference.json``) holds every number.
"""

from __future__ import annotations

import random
import sys
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # noqa: E402
    ROOT,
    base_parser,
    load_average,
    load_report,
    machine_info,
    measure,
    print_header,
    table,
    write_json,
)

PRESETS = ROOT / "tapkit" / "conf" / "preset"
HEIGHT, WIDTH = 256, 320
#: Queries, frames and timed repeats per preset (full run; ``--quick`` shrinks them).
SIZES = {"fast": (64, 40, 3), "paper": (16, 40, 3), "test": (64, 40, 3)}


# Model and config from a preset ---------------------------------------------------------------


def preset_configs(name: str):
    """The RealNVPConfig and RenderConfig a preset gives (the schema defaults plus its
    ``deformation`` and ``render`` nodes)."""
    import yaml

    from tapkit.engine.config import RenderConfig
    from tapkit.models.config import RealNVPConfig

    path = PRESETS / f"{name}.yaml"
    node = yaml.safe_load(path.read_text()) or {}

    def build(cls, values: dict[str, Any] | None):
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in (values or {}).items() if k in known})

    # The widths the preset's `size` gives (the fields its deformation node leaves null).
    deformation = build(RealNVPConfig, node.get("deformation")).sized(node.get("size"))
    return deformation, build(RenderConfig, node.get("render"))


# MAC counts -----------------------------------------------------------------------------------


def linear_macs(module) -> int:
    """Sum of in x out over the ``nn.Linear`` layers of ``module`` (MACs per sample)."""
    from torch import nn

    return sum(m.in_features * m.out_features for m in module.modules() if isinstance(m, nn.Linear))


def per_sample_macs(model) -> dict[str, int]:
    """Per-sample MACs of one bijection direction and of the canonical field.

    ``bijection_reference`` applies every Linear of the couplings and the affine per sample
    (the code projectors excepted: per frame in the reference too, REFERENCE.md 8.1);
    ``bijection_tapkit`` leaves out the first s,t layer's code columns and the affine's time
    column, which tapkit applies once per frame (``row_bias``).
    """
    bijection = model.bijection
    reference = 0
    code_columns = 0
    for coupling in bijection.couplings:
        reference += linear_macs(coupling) - linear_macs(coupling.code_projector)
        code_columns += coupling.code_dim * coupling.st_in.out_features
    time_column = 0
    if bijection.affine is not None:
        reference += linear_macs(bijection.affine)
        time_column = bijection.affine.layers[0].out_features
    return {
        "bijection_reference": reference,
        "bijection_tapkit": reference - code_columns - time_column,
        "field": linear_macs(model.field),
    }


def point_frame_macs(macs: dict[str, int], samples: int, frames: int, max_loc: bool) -> dict:
    """MACs per (query, target frame) by the reference's rule and by what tapkit does."""
    b_ref, b, f = macs["bijection_reference"], macs["bijection_tapkit"], macs["field"]
    k = samples
    correspondence = b if max_loc else k * b
    return {
        "reference_rule": k * (2 * b_ref + f) + k * (b_ref + f),
        "tapkit": k * (b + f) + correspondence + k * (b + f) / frames,
    }


def counted_macs(model, render, queries: int, frames: int) -> float:
    """Matmul MACs per point-frame of one real ``track_points`` call (flop counter)."""
    from torch.utils.flop_counter import FlopCounterMode

    from tapkit.engine.inference import track_points

    xy, t = random_queries(queries, frames, seed=1)
    counter = FlopCounterMode(display=False)
    with counter:
        track_points(model, xy, t, frames, HEIGHT, WIDTH, render)
    return counter.get_total_flops() / 2.0 / (queries * frames)


# Timing ---------------------------------------------------------------------------------------


def random_queries(n: int, frames: int, seed: int = 0):
    """float [n, 2] pixels and long [n] frames, uniform over a HEIGHT x WIDTH clip."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=generator) * torch.tensor([WIDTH - 1.0, HEIGHT - 1.0])
    t = torch.randint(0, frames, (n,), generator=generator)
    return xy, t


def time_tracking(
    model, render, queries: int, frames: int, precision: str, repeats: int
) -> dict[str, Any]:
    """Seconds of ``track_points`` for ``queries`` x ``frames``, fp32 or under bf16 autocast."""
    import contextlib

    import torch

    from tapkit.engine.inference import track_points

    xy, t = random_queries(queries, frames)
    if precision == "bf16":
        context = lambda: torch.autocast("cpu", dtype=torch.bfloat16)  # noqa: E731
    else:
        context = contextlib.nullcontext

    def call() -> None:
        with context():
            out, score = track_points(model, xy, t, frames, HEIGHT, WIDTH, render)
        if not (torch.isfinite(out).all() and torch.isfinite(score).all()):
            raise FloatingPointError(f"non-finite tracks in {precision}")

    timing = measure(call, repeats=repeats, warmup=1)
    point_frames = queries * frames
    return {
        "seconds": timing.as_dict(),
        "s_per_point_frame": timing.median / point_frames,
        "us_per_point_frame": 1e6 * timing.median / point_frames,
        "point_frames_per_s": point_frames / timing.median,
    }


def bench_preset(
    name: str,
    queries: int,
    frames: int,
    repeats: int,
    precisions: list[str],
    rates: dict[str, float],
    count_queries: int,
) -> dict[str, Any]:
    """Every measurement of one preset's sizes."""
    import torch

    from tapkit.models.realnvp import RealNVPDeformation

    config, render = preset_configs(name)
    torch.manual_seed(0)
    model = RealNVPDeformation(config, num_frames=frames).eval()
    macs = per_sample_macs(model)
    per_pf = point_frame_macs(macs, render.samples_per_ray, frames, render.max_weight_inference)
    per_pf["counted"] = counted_macs(model, render, min(count_queries, queries), frames)
    entry: dict[str, Any] = {
        "preset": name,
        "model": {
            **model.describe(),
            "sizes": {k: v for k, v in asdict(config).items() if k != "name"},
        },
        "samples_per_ray": render.samples_per_ray,
        "max_weight_inference": render.max_weight_inference,
        "queries": queries,
        "frames": frames,
        "point_frames": queries * frames,
        "clip_size": [WIDTH, HEIGHT],
        "macs_per_sample": macs,
        "macs_per_point_frame": per_pf,
        "gmac_per_point_frame": {k: v / 1e9 for k, v in per_pf.items()},
        "results": {},
    }
    for precision in precisions:
        try:
            timed = time_tracking(model, render, queries, frames, precision, repeats)
        except (RuntimeError, FloatingPointError) as exc:
            entry["results"][precision] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        rate = rates.get(precision)
        floor = 2.0 * per_pf["tapkit"] / (rate * 1e9) if rate else None
        timed["floor_s_per_point_frame"] = floor
        timed["floor_gemm_gflops"] = rate
        timed["time_over_floor"] = timed["s_per_point_frame"] / floor if floor else None
        timed["achieved_gflops"] = 2.0 * per_pf["counted"] / timed["s_per_point_frame"] / 1e9
        entry["results"][precision] = timed
    return entry


def main(argv: list[str] | None = None) -> int:
    parser = base_parser(__doc__.split("\n")[0], "inference.json")
    parser.add_argument("--presets", default=None, help="comma-separated (fast,paper)")
    parser.add_argument("--queries", type=int, default=None, help="N (per preset default)")
    parser.add_argument("--frames", type=int, default=None, help="T (default 40)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls (3)")
    parser.add_argument("--precisions", default="fp32,bf16", help="fp32 and/or bf16")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args(argv)

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    random.seed(0)
    presets = (args.presets or "fast,paper").split(",")
    precisions = [p for p in args.precisions.split(",") if p]
    unknown = set(precisions) - {"fp32", "bf16"}
    if unknown:
        parser.error(f"unknown precisions {sorted(unknown)}")

    from bench_machine import gemm_rate

    before = load_average()
    gemm_size = 256 if args.quick else 2048
    rates = {
        p: gemm_rate(gemm_size, p, "cpu", repeats=2 if args.quick else 5, warmup=1)["gflops"]
        for p in precisions
    }
    entries = []
    for name in presets:
        queries, frames, repeats = SIZES.get(name, (64, 40, 3))
        if args.quick:
            queries, frames, repeats = 4, 4, 1
        entries.append(
            bench_preset(
                name,
                args.queries or queries,
                args.frames or frames,
                args.repeats or repeats,
                precisions,
                rates,
                count_queries=2 if args.quick else 4,
            )
        )
    load = load_report(before, load_average())
    result = {
        "benchmark": "inference",
        "quick": args.quick,
        "machine": machine_info(),
        "load_average": load,
        "device": "cpu",
        "gemm_gflops": {"size": gemm_size, **rates},
        "note": (
            "random-initialised model (cost does not depend on the weights); the TTO "
            "tracker itself runs inference in fp32"
        ),
        "presets": {e["preset"]: e for e in entries},
    }
    write_json(args.out, result)
    print_report(result)
    print(f"\nwrote {args.out}")
    return 0


def print_report(result: dict[str, Any]) -> None:
    print_header("track_points inference", result["machine"], result["load_average"])
    rates = result["gemm_gflops"]
    print(
        f"GEMM {rates['size']}^2 in this run: "
        + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in rates.items() if k != "size")
    )
    rows = []
    for name, e in result["presets"].items():
        g = e["gmac_per_point_frame"]
        for precision, r in e["results"].items():
            if "error" in r:
                rows.append([name, precision, e["queries"], e["frames"], r["error"]])
                continue
            rows.append(
                [
                    name,
                    precision,
                    f"{e['queries']}x{e['frames']}",
                    e["samples_per_ray"],
                    r["us_per_point_frame"],
                    1e6 * r["floor_s_per_point_frame"] if r["floor_s_per_point_frame"] else None,
                    r["time_over_floor"],
                    1e3 * g["tapkit"],
                    1e3 * g["counted"],
                    1e3 * g["reference_rule"],
                    r["achieved_gflops"],
                ]
            )
    print()
    print(
        table(
            [
                "preset",
                "prec",
                "N x T",
                "K",
                "us/pt-frame",
                "floor us",
                "x floor",
                "MMAC tapkit",
                "MMAC counted",
                "MMAC ref rule",
                "GFLOP/s",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    sys.exit(main())
