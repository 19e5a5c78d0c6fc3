"""Preprocessing cost: per-pair time of each flow supervisor and matcher, and whole-clip totals.

Usage::

    python benchmarks/bench_preprocess.py                      # a few minutes on 2 CPU cores
    python benchmarks/bench_preprocess.py --quick --out /tmp/p.json   # 1 s, built-ins only (tests)
    python benchmarks/bench_preprocess.py --device cuda --full-window

What it measures (wall-clock, after one warm-up call):

1. ``per_pair``: milliseconds per frame pair of every flow supervisor (dis, farneback, and
   raft small / large when ``tapkit_raft`` imports: **random weights**, which cost the same
   time as trained ones) and every matcher (sift, and loftr when ``tapkit_loftr`` imports:
   random weights with ``coarse_threshold=0`` so that matching does real work) at 256x256 and
   640x512, on synthetic surgical frames (textured frames when :mod:`tapkit.synthetic` is
   missing).
2. ``stage``: one real :func:`tapkit.preprocess.preprocess` run (all pairs, chaining, SIFT on
   a budget of pairs) on a short clip at 640x512 with DIS, which gives the per-pair cost of the
   stage's own work: cycle check and file writing per direct pair, one chaining step per
   chained pair, counts, and the disk used per pair.
3. ``clip_60``: the total for a 60-frame 640x512 clip, all-pairs and windowed schedules, per
   flow supervisor: flow-supervisor calls x per-pair time + direct pairs x stage overhead +
   chained pairs x chaining step. These are **extrapolated** from the measured pairs above
   (writing the 9.6 GB an all-pairs run stores is not a benchmark). With ``--full-window`` the
   windowed schedule with DIS is also run for real at 60 frames (about 9.6 GB in a temporary
   folder, removed afterwards) and its measured time is reported next to the extrapolation.

The JSON (``--out``, default ``benchmarks/results/preprocess.json``) holds every number, the
machine (CPU count, torch threads, device) and which entries are extrapolated.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
#: Components that take seconds per pair on a CPU: timed on one pair per size.
SLOW = {"raft_small", "raft_large", "loftr"}
log = logging.getLogger("bench_preprocess")


# Frames ---------------------------------------------------------------------------------------


def make_frames(num_frames: int, height: int, width: int) -> np.ndarray:
    """uint8 [T, H, W, 3]: a synthetic surgical scene, or a moving texture without one."""
    try:
        from tapkit.synthetic import SceneConfig, generate_scene

        scene = generate_scene(
            SceneConfig(seed=0, num_frames=num_frames, width=width, height=height)
        )
        return np.ascontiguousarray(scene.frames)
    except Exception as exc:  # the synthetic package is optional for this benchmark
        log.warning("synthetic scenes unavailable (%s); using a moving texture", exc)
    import cv2

    rng = np.random.default_rng(0)
    pad = 4 * num_frames + 8
    big = cv2.GaussianBlur(
        rng.random((height + 2 * pad, width + 2 * pad, 3)).astype(np.float32), (0, 0), 2.0
    )
    big = (big - big.min()) / (big.max() - big.min())
    frames = [
        (big[pad + t : pad + t + height, pad + 2 * t : pad + 2 * t + width] * 255).astype(np.uint8)
        for t in range(num_frames)
    ]
    return np.stack(frames)


# Components -----------------------------------------------------------------------------------


def flow_supervisors(device: str, plugins: bool = True) -> dict[str, Any]:
    """name -> (constructor, note); ``plugins=False`` leaves out (and never imports) plugins."""
    from tapkit.builtin.config import DISConfig, FarnebackConfig
    from tapkit.builtin.flow_opencv import DISFlow, FarnebackFlow

    out: dict[str, Any] = {
        "dis": (lambda: DISFlow(DISConfig(), device=device), "OpenCV DIS, preset medium (CPU)"),
        "dis_fast": (
            lambda: DISFlow(DISConfig(preset="fast"), device=device),
            "OpenCV DIS, preset fast (CPU)",
        ),
        "farneback": (
            lambda: FarnebackFlow(FarnebackConfig(), device=device),
            "OpenCV Farneback (CPU)",
        ),
    }
    if not plugins:
        return out
    try:
        from tapkit_raft._core import RAFTFlow
        from tapkit_raft.config import RAFTConfig
    except Exception as exc:  # an optional plugin
        log.info("tapkit_raft not importable (%s): skipping RAFT", exc)
        return out
    for model in ("small", "large"):
        out[f"raft_{model}"] = (
            lambda model=model: RAFTFlow(
                RAFTConfig(model=model, checkpoint=None, fallback=None, iters=20), device=device
            ),
            f"RAFT {model}, 20 iterations, RANDOM weights (same cost as trained), on {device}",
        )
    return out


def matchers(device: str, plugins: bool = True) -> dict[str, Any]:
    from tapkit.builtin.config import SIFTConfig
    from tapkit.builtin.match_sift import SIFTMatcher

    out: dict[str, Any] = {
        "sift": (lambda: SIFTMatcher(SIFTConfig()), "OpenCV SIFT, 2000 features (CPU)"),
    }
    if not plugins:
        return out
    try:
        from tapkit_loftr._core import LoFTRMatcher
        from tapkit_loftr.config import LoFTRConfig
    except Exception as exc:
        log.info("tapkit_loftr not importable (%s): skipping LoFTR", exc)
        return out
    out["loftr"] = (
        lambda: LoFTRMatcher(
            LoFTRConfig(checkpoint=None, fallback=None, coarse_threshold=0.0), device=device
        ),
        f"LoFTR outdoor, RANDOM weights, coarse_threshold 0 (real work), on {device}",
    )
    return out


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_flow(
    flow, frames: np.ndarray, pairs: int, batch: int, warm_up: bool, device: str
) -> dict[str, Any]:
    """ms per pair over ``pairs`` consecutive pairs, in batches (after a warm-up batch)."""
    images = torch.from_numpy(frames)
    count = min(pairs, len(frames) - 1)
    sources = [t % (len(frames) - 1) for t in range(count)]
    if warm_up:
        warm = sources[: min(batch, count)]
        flow(images[warm].to(flow.device), images[[t + 1 for t in warm]].to(flow.device))
    _sync(device)
    started = time.perf_counter()
    for start in range(0, count, batch):
        chunk = sources[start : start + batch]
        flow(images[chunk].to(flow.device), images[[t + 1 for t in chunk]].to(flow.device))
    _sync(device)
    elapsed = time.perf_counter() - started
    return {"ms_per_pair": 1e3 * elapsed / count, "pairs_timed": count, "batch": batch}


def time_matcher(matcher, frames: np.ndarray, pairs: int, warm_up: bool) -> dict[str, Any]:
    """ms per pair over ``pairs`` pairs half a clip apart (after a warm-up pair)."""
    if warm_up:
        matcher(frames[0], frames[-1])
    count = max(1, pairs)
    found = 0
    started = time.perf_counter()
    for k in range(count):
        i, j = k % len(frames), (k + len(frames) // 2) % len(frames)
        found += len(matcher(frames[i], frames[j]))
    elapsed = time.perf_counter() - started
    return {
        "ms_per_pair": 1e3 * elapsed / count,
        "pairs_timed": count,
        "matches_per_pair": found / count,
    }


# The stage ------------------------------------------------------------------------------------


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def time_stage(frames: np.ndarray, match_budget: int, device: str) -> dict[str, Any]:
    """One real preprocess run (all pairs + chaining + SIFT on a budget) and its breakdown."""
    from tapkit.builtin.config import DISConfig, SIFTConfig
    from tapkit.builtin.flow_opencv import DISFlow
    from tapkit.builtin.match_sift import SIFTMatcher
    from tapkit.preprocess import PreprocessConfig, preprocess
    from tapkit.types import Clip

    config = PreprocessConfig(matcher_pairs="budget", match_budget=match_budget)
    root = Path(tempfile.mkdtemp(prefix="tapkit-bench-"))
    try:
        supervision = preprocess(
            Clip("bench", frames),
            DISFlow(DISConfig(), device=device),
            SIFTMatcher(SIFTConfig()),
            None,
            config,
            root,
            progress=False,
        )
        t, n = supervision.timings, supervision.computed
        direct_bytes = folder_bytes(supervision.cache_dir / "direct")
        chain_bytes = folder_bytes(supervision.cache_dir / "chain")
        height, width = frames.shape[1:3]
        return {
            "frames": int(len(frames)),
            "size": [int(width), int(height)],
            "flow_pairs": n["flow_pairs"],
            "seconds": {k: round(v, 3) for k, v in t.items()},
            "overhead_ms_per_direct_pair": 1e3
            * (t["flow"] - t["flow_supervisor"])
            / max(1, n["flow_pairs"]),
            "chain_ms_per_pair": 1e3 * t["chain"] / max(1, n["chain_pairs"]),
            "counts_ms_per_pair": 1e3 * t["counts"] / max(1, n["flow_pairs"]),
            "direct_bytes_per_pair": direct_bytes / max(1, n["flow_pairs"]),
            # chained-only pairs store the whole flow, like a direct pair: same size.
            "chained_only_bytes_per_pair": direct_bytes / max(1, n["flow_pairs"]),
            "chain_delta_bytes_per_direct_pair": chain_bytes / max(1, n["chain_pairs"]),
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)


def clip_totals(
    per_pair_flow: dict[str, float], stage: dict[str, Any], num_frames: int
) -> dict[str, Any]:
    """Extrapolated totals for a clip of ``num_frames`` frames, per schedule and supervisor."""
    from tapkit.preprocess import PreprocessConfig
    from tapkit.preprocess.pairs import flow_schedule

    out: dict[str, Any] = {}
    for schedule in ("all", "window"):
        plan = flow_schedule(num_frames, PreprocessConfig(schedule=schedule))
        direct, chained_only = plan.flow_calls, len(plan.chained_only)
        stored = direct + chained_only
        disk = (
            direct * stage["direct_bytes_per_pair"]
            + chained_only * stage["chained_only_bytes_per_pair"]
            + direct * stage["chain_delta_bytes_per_direct_pair"]
        )
        rows = {}
        for name, ms in per_pair_flow.items():
            seconds = (
                direct * (ms + stage["overhead_ms_per_direct_pair"])
                + stored * (stage["chain_ms_per_pair"] + stage["counts_ms_per_pair"])
            ) / 1e3
            rows[name] = {
                "seconds": round(seconds, 1),
                "flow_supervisor_seconds": round(direct * ms / 1e3, 1),
            }
        out[schedule] = {
            "flow_calls": direct,
            "chained_only_pairs": chained_only,
            "disk_gb": round(disk / 1e9, 2),
            "by_flow": rows,
            "extrapolated": True,
        }
    return out


def full_window_run(frames: np.ndarray, device: str) -> dict[str, Any]:
    """The windowed schedule with DIS, run for real (no matcher), timed, then deleted."""
    from tapkit.builtin.config import DISConfig
    from tapkit.builtin.flow_opencv import DISFlow
    from tapkit.preprocess import PreprocessConfig, preprocess
    from tapkit.types import Clip

    root = Path(tempfile.mkdtemp(prefix="tapkit-bench-window-"))
    try:
        supervision = preprocess(
            Clip("bench60", frames),
            DISFlow(DISConfig(), device=device),
            None,
            None,
            PreprocessConfig(schedule="window"),
            root,
            progress=False,
        )
        return {
            "seconds": {k: round(v, 2) for k, v in supervision.timings.items()},
            "computed": supervision.computed,
            "disk_gb": round(folder_bytes(supervision.cache_dir) / 1e9, 2),
            "extrapolated": False,
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)


# Main -----------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/preprocess.json")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, seconds (for tests)")
    parser.add_argument("--device", default="cpu", help="device of torch components")
    parser.add_argument("--pairs", type=int, default=None, help="pairs timed per component")
    parser.add_argument(
        "--full-window",
        action="store_true",
        help="also run the 60-frame windowed schedule for real (~9.6 GB temp)",
    )
    parser.add_argument("--skip", default="", help="comma-separated component names to skip")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    skip = {s for s in args.skip.split(",") if s}
    if args.quick:
        sizes = [(64, 80)]
        pairs = args.pairs or 2
        stage_frames, match_budget = 3, 2
    else:
        sizes = [(256, 256), (512, 640)]
        pairs = args.pairs or 4
        stage_frames, match_budget = 6, 6

    result: dict[str, Any] = {
        "benchmark": "preprocess",
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "torch": torch.__version__,
            "device": args.device,
            "gpu": torch.cuda.get_device_name(0) if args.device.startswith("cuda") else None,
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        },
        "quick": args.quick,
        "per_pair": {},
    }
    # --quick leaves the plugins out: importing torchvision and kornia alone takes seconds.
    flows = flow_supervisors(args.device, plugins=not args.quick)
    matchers_ = matchers(args.device, plugins=not args.quick)
    built: dict[str, Any] = {}  # one instance per component, warmed up once (first size)
    for height, width in sizes:
        frames = make_frames(max(pairs + 1, 4), height, width)
        key = f"{width}x{height}"
        entry: dict[str, Any] = {"flow": {}, "matcher": {}}
        for kind, table in (("flow", flows), ("matcher", matchers_)):
            for name, (make, note) in table.items():
                if name in skip:
                    continue
                first = name not in built
                if first:
                    built[name] = make()
                # Seconds per pair on a CPU: time a single pair, warmed up at the first size.
                n = 1 if name in SLOW and not args.quick else pairs
                if kind == "flow":
                    batch = 1 if name in SLOW or name.startswith(("dis", "farneback")) else 2
                    timing = time_flow(built[name], frames, n, batch, first, args.device)
                else:
                    timing = time_matcher(built[name], frames, n, first)
                entry[kind][name] = {**timing, "note": note}
        result["per_pair"][key] = entry

    height, width = sizes[-1]
    stage_clip = make_frames(stage_frames, height, width)
    result["stage"] = time_stage(stage_clip, match_budget, args.device)
    largest = result["per_pair"][f"{width}x{height}"]
    per_pair_flow = {k: v["ms_per_pair"] for k, v in largest["flow"].items()}
    clip_frames = 6 if args.quick else 60
    result["clip"] = {
        "frames": clip_frames,
        "size": [width, height],
        "totals": clip_totals(per_pair_flow, result["stage"], clip_frames),
        "matching_all_pairs_seconds": {
            name: round(v["ms_per_pair"] * (clip_frames - 2) * (clip_frames - 1) / 1e3, 1)
            for name, v in largest["matcher"].items()
        },
    }
    if args.full_window and not args.quick:
        result["clip"]["measured_window_dis"] = full_window_run(
            make_frames(clip_frames, height, width), args.device
        )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print_table(result)
    print(f"\nwrote {args.out}")
    return 0


def print_table(result: dict[str, Any]) -> None:
    m = result["machine"]
    print(
        f"preprocessing benchmark, {m['cpus']} CPUs, torch threads {m['torch_threads']}, "
        f"device {m['device']}{' (' + m['gpu'] + ')' if m['gpu'] else ''}, load {m['load_average']}"
    )
    print("\nper frame pair (ms)")
    sizes = list(result["per_pair"])
    print(f"  {'component':<12}" + "".join(f"{s:>12}" for s in sizes))
    for kind in ("flow", "matcher"):
        names = sorted({n for s in sizes for n in result["per_pair"][s][kind]})
        for name in names:
            cells = [result["per_pair"][s][kind].get(name, {}).get("ms_per_pair") for s in sizes]
            print(
                f"  {name:<12}"
                + "".join(f"{c:>12.1f}" if c is not None else f"{'-':>12}" for c in cells)
            )
    stage = result["stage"]
    print(
        f"\nstage on {stage['frames']} frames {stage['size'][0]}x{stage['size'][1]} (DIS, all "
        f"pairs, chaining): cycle check + write {stage['overhead_ms_per_direct_pair']:.1f} "
        f"ms/pair, chaining {stage['chain_ms_per_pair']:.1f} ms/pair, counts "
        f"{stage['counts_ms_per_pair']:.1f} ms/pair, {stage['direct_bytes_per_pair'] / 1e6:.2f}"
        f" MB/pair on disk"
    )
    clip = result["clip"]
    print(
        f"\n{clip['frames']}-frame {clip['size'][0]}x{clip['size'][1]} clip, EXTRAPOLATED from "
        "the measured pairs above (flow + filtering + chaining + counts; no matching):"
    )
    for schedule, row in clip["totals"].items():
        flows = ", ".join(f"{n} {v['seconds']:.0f} s" for n, v in row["by_flow"].items())
        print(
            f"  {schedule:<7} {row['flow_calls']:>5} flow calls, {row['chained_only_pairs']:>5}"
            f" chained-only pairs, {row['disk_gb']:.1f} GB: {flows}"
        )
    if clip["matching_all_pairs_seconds"]:
        matching = ", ".join(
            f"{n} {s:.0f} s" for n, s in clip["matching_all_pairs_seconds"].items()
        )
        print(f"  matching all pairs |i-j| >= 2 (extrapolated): {matching}")
    if "measured_window_dis" in clip:
        run = clip["measured_window_dis"]
        print(
            f"  MEASURED windowed run with DIS: {run['seconds']['total']:.0f} s, "
            f"{run['disk_gb']:.1f} GB ({run['seconds']})"
        )


if __name__ == "__main__":
    sys.exit(main())
