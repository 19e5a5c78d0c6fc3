"""Training cost: seconds per optimisation step of test-time optimisation, per preset and
precision, next to the arithmetic floor.

Usage::

    python benchmarks/bench_train.py                      # fast + paper, fp32 + bf16, 3 steps
    python benchmarks/bench_train.py --presets paper --steps 3
    python benchmarks/bench_train.py --presets paper,paper:affine8   # + the reference's affine
    python benchmarks/bench_train.py --quick --out /tmp/t.json   # seconds (tests)

What one step is: exactly what :class:`tapkit.engine.module.TTOModule` does per batch, without
Lightning's loop around it: the forward pass of B pairs x N points x K samples
(:func:`~tapkit.engine.forward.forward_pairs`), every loss term with a non-zero weight (the
weights of the run's last step, plus the SurgMotion terms: mask, ARAP, long-term, so the
number is the most a step costs), backward, and the Adam step. The batch is random (the cost
does not depend on the data) and the model randomly initialised, at the sizes of each preset
(``tapkit/conf/preset/*.yaml``: its ``deformation``, ``render``, ``train`` and ``loss``
nodes over SurgMotion's ``deformation`` node, ``conf/method/surgmotion.yaml``, and the schema
defaults). Not timed: the tool-motion term (its targets need a clip's estimate; a gather per
step, about 1 % of the fast preset's step, docs/results.md). Median of ``--steps`` timed steps after two warm-up steps, in
``fp32`` and under ``torch.autocast(dtype=bfloat16)`` (Lightning's ``bf16-mixed``), on the
CPU and on CUDA when present.

The floor: FLOPs per step counted from the model's ``nn.Linear`` layers during one forward
(hooks: rows x in x out MACs), x 2 (FLOPs per MAC) x 3 (backward ~ 2 x forward), over the
machine's 2048^2 GEMM rate in the same precision measured in the same run. ``x floor`` is
time / floor. ``speedup_vs_reference`` divides the reference implementation's step at its
own sizes by ours at the paper presets: measured on this machine by ``bench_reference.py``
when ``--reference-result`` names its JSON (run the two back to back: this host's speed
varies from day to day by 2x), else REFERENCE.md 8.3's 24 s (2.4 TFLOP; another day).
The steps run with the host allocator a training run uses (``train.host_allocator: tuned``,
:mod:`tapkit.engine.allocator`); ``--host-allocator system`` times them without it.
``bf16_error`` compares the bf16 forward to the fp32 one on the same batch (max |xy_j|
difference in pixels and relative difference of the total loss).
The JSON (``--out``, default ``benchmarks/results/train.json``) holds every number.
"""

from __future__ import annotations

import contextlib
import json
import sys
from dataclasses import fields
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
METHOD = ROOT / "tapkit" / "conf" / "method" / "surgmotion.yaml"
HEIGHT, WIDTH, FRAMES = 256, 320, 40
#: The reference's measured CPU step at its sizes (REFERENCE.md 8.3), seconds.
REFERENCE_STEP_S = 24.0


def preset_configs(name: str):
    """(RealNVPConfig, RenderConfig, TrainConfig, loss nodes) of a preset: the schema
    defaults with the preset's nodes over them (interpolations such as ``${seed}`` skipped),
    the deformation's widths from the preset's ``size``; the loss nodes are the preset's
    ``loss.<term>`` nodes (for :func:`tapkit.engine.losses.terms.builtin_terms`).
    The deformation node is SurgMotion's (its 3-layer affine) under the preset's.
    ``<preset>:affineN`` gives the affine MLP N layers: ``affine8`` is the reference's
    accidental 8 (REFERENCE.md 7.13), i.e. the reference's exact architecture and outputs,
    ``affine2`` the intended design's (OmniMotion's)."""
    import yaml

    from tapkit.engine.config import RenderConfig, TrainConfig
    from tapkit.models.config import RealNVPConfig

    name, _, variant = name.partition(":")
    if variant and not (variant.startswith("affine") and variant[6:].isdigit()):
        raise SystemExit(f"unknown preset variant {variant!r} (known: affineN, e.g. affine8)")
    node = yaml.safe_load((PRESETS / f"{name}.yaml").read_text()) or {}
    method = yaml.safe_load(METHOD.read_text()) or {}
    node["deformation"] = {**(method.get("deformation") or {}), **(node.get("deformation") or {})}
    if variant:
        node["deformation"]["affine_layers"] = int(variant[6:])

    def plain(values):
        return {k: v for k, v in (values or {}).items()
                if not (isinstance(v, str) and "${" in v)}

    def build(cls, values):
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in plain(values).items() if k in known})

    deformation = build(RealNVPConfig, node.get("deformation")).sized(node.get("size"))
    loss = {term: plain(values) for term, values in (node.get("loss") or {}).items()
            if isinstance(values, dict)}  # loss.drop_max is not a term
    # steps: null (the fast preset: steps_per_frame x T) resolved for the benched clip, with
    # all pairs' flow, as a run on a FRAMES-frame clip resolves it (tapkit.engine.fit).
    train = build(TrainConfig, node.get("train")).resolved(FRAMES, FRAMES - 1)
    return deformation, build(RenderConfig, node.get("render")), train, loss


def random_batch(pairs: int, points: int, match_fraction: float, device: str, seed: int = 0):
    """A PairBatch of random points on a HEIGHT x WIDTH clip of FRAMES frames."""
    import torch

    from tapkit.engine.batch import PairBatch
    from tapkit.engine.losses import tool_distance_field

    g = torch.Generator().manual_seed(seed)
    frames_i = torch.randint(0, FRAMES, (pairs,), generator=g)
    frames_j = (frames_i + torch.randint(1, 10, (pairs,), generator=g)) % FRAMES
    size = torch.tensor([WIDTH - 1.0, HEIGHT - 1.0])
    xy_i = torch.rand(pairs, points, 2, generator=g) * size
    xy_j = (xy_i + torch.randn(pairs, points, 2, generator=g) * 5).clamp(min=0).minimum(size)
    is_match = torch.zeros(pairs, points, dtype=torch.bool)
    is_match[:, points - int(round(points * match_fraction)):] = True
    tool = torch.rand(pairs, points, generator=g) < 0.3
    mask = torch.zeros(HEIGHT, WIDTH, dtype=torch.bool)
    mask[80:160, 100:140] = True
    field = torch.as_tensor(tool_distance_field(mask.numpy())).expand(pairs, HEIGHT, WIDTH)
    batch = PairBatch(
        frames_i=frames_i, frames_j=frames_j, xy_i=xy_i.round(), xy_j=xy_j,
        rgb_i=torch.rand(pairs, points, 3, generator=g),
        weight=torch.rand(pairs, points, generator=g),
        flow_valid=torch.rand(pairs, points, generator=g) < 0.9, is_match=is_match,
        tool_i=tool.float(), tool_field_j=field.contiguous(), height=HEIGHT, width=WIDTH,
    )
    return batch.to(device)


class LinearMacs:
    """Counts rows x in x out of every nn.Linear call while active (forward hooks)."""

    def __init__(self, module) -> None:
        from torch import nn

        self.macs = 0
        self.handles = [m.register_forward_hook(self._hook) for m in module.modules()
                        if isinstance(m, nn.Linear)]

    def _hook(self, module, inputs, output) -> None:
        rows = inputs[0].numel() // inputs[0].shape[-1]
        self.macs += rows * module.in_features * module.out_features

    def close(self) -> None:
        for handle in self.handles:
            handle.remove()


def make_step(preset: str, device: str, precision: str):
    """(step function, module, batch, total loss function) at a preset's sizes."""
    import torch

    from tapkit.components.loss import combined_sampling
    from tapkit.engine.forward import forward_pairs
    from tapkit.engine.losses.terms import builtin_terms
    from tapkit.engine.module import TTOModule
    from tapkit.models.config import KMeansARAPConfig
    from tapkit.models.realnvp import RealNVPDeformation
    from tapkit.models.rigidity import KMeansARAP

    deformation, render, train, loss = preset_configs(preset)
    on = {"start": 0.0, "end": 0.0}  # from the first step
    loss = {**loss, "mask": {**loss.get("mask", {}), "value": 1.0, **on},
            "rigidity": {**loss.get("rigidity", {}), "value": 1.0, **on},
            "long_term": {**loss.get("long_term", {}), "value": 0.3, **on}}
    terms = builtin_terms(**loss)
    torch.manual_seed(0)
    model = RealNVPDeformation(deformation, num_frames=FRAMES).to(device)
    module = TTOModule(model, KMeansARAP(KMeansARAPConfig()).to(device), terms, train, render)
    optimizer = module.configure_optimizers()["optimizer"]
    batch = random_batch(train.pairs_per_step, train.points_per_pair,
                         combined_sampling(terms).match_fraction, device)
    weights = module.weights(train.steps)  # the last step: every ramp at its value
    autocast = (torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16)
                if precision == "bf16" else contextlib.nullcontext())
    generator = torch.Generator(device=device).manual_seed(0)

    def total(batch):
        with autocast:
            out = forward_pairs(model, batch, render, stratified=True, generator=generator)
            terms = module.losses(batch, out, weights)
        return sum(weights[n] * v.float() for n, v in terms.items()), out

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        value, _ = total(batch)
        value.backward()
        optimizer.step()

    return step, module, batch, total, (train, render)


def bench_case(preset: str, device: str, precision: str, steps: int,
               warmup: int = 2) -> dict[str, Any]:
    import torch

    step, module, batch, total, (train, render) = make_step(preset, device, precision)
    counter = LinearMacs(module.model)
    with torch.no_grad():
        total(batch)
    counter.close()
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    # Two warm-up steps: the first two grow the heap and Adam's state (20 s against 13 s
    # at the paper's sizes on 2 cores), the later ones are steady.
    timing = measure(step, repeats=steps, warmup=warmup, sync=sync)
    return {
        "preset": preset, "device": device, "precision": precision,
        "pairs": train.pairs_per_step, "points": train.points_per_pair,
        "samples": render.samples_per_ray,
        "parameters": sum(p.numel() for p in module.model.parameters()),
        "forward_linear_macs": counter.macs,
        "step_flop": counter.macs * 2 * 3,
        "seconds": timing.as_dict(),
    }


def bf16_error(preset: str, device: str) -> dict[str, float]:
    """bf16 forward vs fp32 forward of one batch at a preset's sizes."""
    import torch

    _, _, batch, total32, _ = make_step(preset, device, "fp32")
    _, _, _, total16, _ = make_step(preset, device, "bf16")
    with torch.no_grad():
        loss32, out32 = total32(batch)
        loss16, out16 = total16(batch)
    return {
        "max_xy_px": float((out32.xy_j - out16.xy_j.float()).abs().max()),
        "median_xy_px": float((out32.xy_j - out16.xy_j.float()).abs().median()),
        "loss_relative": float((loss32 - loss16).abs() / loss32.abs().clamp_min(1e-12)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = base_parser(__doc__.split("\n")[0], "train.json")
    parser.add_argument("--presets", default="fast,paper", help="comma-separated presets")
    parser.add_argument("--precisions", default="fp32,bf16", help="fp32,bf16")
    parser.add_argument("--steps", type=int, default=3, help="timed steps after 2 warm-up steps")
    parser.add_argument("--no-cuda", action="store_true", help="CPU only, even with a GPU")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--host-allocator", choices=("tuned", "system"), default="tuned",
                        help="train.host_allocator for the steps (a run's default: tuned)")
    parser.add_argument("--reference-result", type=Path, default=None,
                        help="bench_reference.py's JSON: the reference's step measured on "
                        "this machine (else REFERENCE.md's 24 s, from another day)")
    args = parser.parse_args(argv)

    import torch
    from bench_machine import gemm_rate

    from tapkit.engine.allocator import tune_host_allocator

    if args.threads:
        torch.set_num_threads(args.threads)
    reference = reference_step(args.reference_result)
    allocator = tune_host_allocator(args.host_allocator)
    presets = ["test"] if args.quick else [p for p in args.presets.split(",") if p]
    precisions = [p for p in args.precisions.split(",") if p]
    steps = 1 if args.quick else args.steps
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() and not args.no_cuda else [])
    before = load_average()

    rates = {}
    for device in devices:
        for precision in precisions:
            rate = gemm_rate(512 if args.quick else 2048, precision, device,
                             repeats=3 if args.quick else 7, warmup=1,
                             tf32=None if device == "cpu" else True)
            rates[f"{device}_{precision}"] = rate["gflops"]

    cases = []
    for device in devices:
        for preset in presets:
            for precision in precisions:
                case = bench_case(preset, device, precision, steps,
                                  warmup=1 if args.quick else 2)
                floor = case["step_flop"] / (rates[f"{device}_{precision}"] * 1e9)
                case["floor_seconds"] = floor
                case["x_floor"] = case["seconds"]["median"] / floor
                if preset.partition(":")[0] == "paper" and device == "cpu":
                    case["speedup_vs_reference"] = reference["seconds"] / case["seconds"]["median"]
                cases.append(case)
                print(f"  {device} {preset} {precision}: {case['seconds']['median']:.3f} s/step",
                      flush=True)
    errors = {f"{device}_{preset}": bf16_error(preset, device)
              for device in devices for preset in presets} if "bf16" in precisions else {}

    result = {
        "benchmark": "train",
        "quick": bool(args.quick),
        "machine": machine_info(),
        "load_average": load_report(before, load_average()),
        "gemm_gflops": rates,
        "host_allocator": allocator,
        "reference_step": reference,
        "cases": cases,
        "bf16_error": errors,
    }
    write_json(args.out, result)
    print_report(result)
    return 0


def reference_step(path: Path | None) -> dict[str, Any]:
    """The reference's CPU step the "vs ref" column divides: measured by bench_reference.py
    (its as-shipped run) when ``path`` is given, else REFERENCE.md 8.3's 24 s."""
    if path is None:
        return {"seconds": REFERENCE_STEP_S, "source": "REFERENCE.md 8.3 (another day's host)"}
    try:
        data = json.loads(Path(path).read_text())
        run = data["runs"]["system"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise SystemExit(f"--reference-result {path}: not a bench_reference.py result with a "
                         f"'system' run ({error}); run benchmarks/bench_reference.py --repo ..."
                         ) from None
    return {"seconds": float(run["median"]), "source": str(path),
            "measured": data["machine"].get("date"), "gemm_gflops_fp32": run["gemm_gflops_fp32"]}


def print_report(result: dict[str, Any]) -> None:
    print_header("bench_train", result["machine"], result["load_average"])
    ref = result["reference_step"]
    print(f"host allocator: {result['host_allocator']}; reference step {ref['seconds']:.1f} s "
          f"({ref['source']})")
    rows = [
        [c["device"], c["preset"], c["precision"], f"{c['pairs']}x{c['points']}x{c['samples']}",
         c["step_flop"] / 1e12, c["seconds"]["median"], c["seconds"]["min"],
         c["floor_seconds"], c["x_floor"], c.get("speedup_vs_reference")]
        for c in result["cases"]
    ]
    print(table(["device", "preset", "precision", "BxNxK", "TFLOP", "s/step", "min",
                 "floor s", "x floor", "vs ref"], rows))
    for key, err in result["bf16_error"].items():
        print(f"bf16 vs fp32 {key}: max |dxy| {err['max_xy_px']:.3g} px, median "
              f"{err['median_xy_px']:.3g} px, loss rel {err['loss_relative']:.2e}")


if __name__ == "__main__":
    sys.exit(main())
