"""End-to-end demo: wall time and peak memory of ``python -m tapkit +method=<m>``.

Usage::

    python benchmarks/bench_e2e.py                          # the demo, preset=fast: ~10+ min each
    python benchmarks/bench_e2e.py --methods flow_chain,omnimotion --preset fast
    python benchmarks/bench_e2e.py --quick --out /tmp/e.json   # seconds (tests)
    python benchmarks/bench_e2e.py --weight-free -- device=cpu train.steps=500   # extra overrides

What it measures: each method runs as its own child process, the way a user runs the demo,
with a fresh, empty cache (``cache_dir=<temporary folder>``: the synthetic clip is generated
and preprocessed from scratch, as on a first run) and its own run dir. Per method:

- ``wall_s``: the child's wall-clock time, from launch to exit (Python start-up and imports
  included, which ``metrics.json``'s ``total`` leaves out);
- ``peak_rss_mib``: the child's peak resident memory (``ru_maxrss`` of ``os.wait4`` on that
  child, so one run's peak, not the largest so far; its own children such as ffmpeg count
  when larger), and its user and system CPU seconds (CPU < wall x cores means waiting, or a
  machine shared with other jobs);
- ``timing``: ``metrics.json``'s seconds per stage (load, preprocess, train, inference,
  overlay, eval, total), and the tools / tissue / all AJ, delta_avg and OA it scored.

``--quick`` runs ``preset=test data.num_frames=8 data.width=96 data.height=80
train.steps=2`` (seconds per method; it only proves the path works) and implies
``--weight-free``: ``flow=dis matcher=sift mask=files`` for surgmotion, whose defaults
(RAFT, LoFTR, SAM) are plugins. Anything after ``--`` is passed to every run as Hydra
overrides. The JSON (``--out``, default ``benchmarks/results/e2e.json``) holds every number,
the exact commands and the load average before and after; a failed run is recorded with the
tail of its log, the others still run, and the exit status is 1.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # noqa: E402
    ROOT,
    base_parser,
    load_average,
    load_report,
    machine_info,
    print_header,
    split_overrides,
    table,
    write_json,
)

METHODS = ("flow_chain", "omnimotion", "surgmotion")
QUICK = ("preset=test", "data.num_frames=8", "data.width=96", "data.height=80", "train.steps=2")
#: The weight-free components, for methods whose defaults are plugins with checkpoints.
WEIGHT_FREE = {"surgmotion": ("flow=dis", "matcher=sift", "mask=files")}
#: The order stages are shown in (pipeline order; any others follow, sorted).
STAGE_ORDER = (
    "load",
    "flow",
    "preprocess",
    "train_setup",
    "train",
    "inference",
    "track",
    "overlay",
    "eval",
    "total",
)
SCORES = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy")


def command(method: str, preset: str | None, overrides: list[str], cache: Path, run_dir: Path):
    """The argv of one demo run."""
    argv = [sys.executable, "-m", "tapkit", f"+method={method}"]
    if preset:
        argv.append(f"preset={preset}")
    argv += [*overrides, f"cache_dir={cache}", f"hydra.run.dir={run_dir}", "progress=false"]
    return argv


def run_child(argv: list[str], log_path: Path, timeout: float | None) -> dict[str, Any]:
    """Run ``argv``, its output to ``log_path``; wall time and that child's own rusage."""
    with open(log_path, "wb") as log:
        started = time.perf_counter()
        child = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        deadline = None if timeout is None else started + timeout
        timed_out = False
        while True:
            # wait4 on this pid gives this child's rusage, not the max over all children.
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid == child.pid:
                break
            if deadline is not None and time.perf_counter() > deadline and not timed_out:
                child.kill()
                timed_out = True
            time.sleep(0.05)
        wall = time.perf_counter() - started
    child.returncode = os.waitstatus_to_exitcode(status)
    # ru_maxrss is in KiB on Linux, bytes on macOS.
    scale = 1 if sys.platform == "darwin" else 1024
    return {
        "returncode": child.returncode,
        "timed_out": timed_out,
        "wall_s": wall,
        "peak_rss_mib": usage.ru_maxrss * scale / 2**20,
        "cpu_user_s": usage.ru_utime,
        "cpu_system_s": usage.ru_stime,
    }


def read_metrics(run_dir: Path) -> dict[str, Any]:
    """The timing and scores of a run's metrics.json (empty when there is none)."""
    path = run_dir / "metrics.json"
    if not path.is_file():
        return {}
    metrics = json.loads(path.read_text())
    out: dict[str, Any] = {
        "timing": metrics.get("timing", {}),
        "frames": metrics.get("frames"),
        "frame_size": metrics.get("frame_size"),
        "queries": metrics.get("queries"),
        "device": metrics.get("device"),
        "components": {k: v.get("name") for k, v in (metrics.get("components") or {}).items()},
        "substitutions": metrics.get("substitutions", []),
        # The precision that trained (train.precision=auto's choice on this CPU) and why.
        "precision": (metrics.get("runtime") or {}).get("precision"),
    }
    for group in ("tools", "tissue", "all"):
        row = metrics.get(group) or {}
        out[group] = {m: row.get(m) for m in SCORES if m in row}
    return out


def log_tail(path: Path, lines: int = 30) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def main(argv: list[str] | None = None) -> int:
    argv, extra = split_overrides(sys.argv[1:] if argv is None else argv)
    parser = base_parser(__doc__.split("\n")[0], "e2e.json")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated")
    parser.add_argument("--preset", default=None, help="preset=<name> (default: the config's)")
    parser.add_argument(
        "--weight-free",
        action="store_true",
        help="surgmotion with flow=dis matcher=sift mask=files (no plugins needed)",
    )
    parser.add_argument("--timeout", type=float, default=None, help="seconds per run")
    parser.add_argument("--keep", action="store_true", help="keep the run dirs and caches")
    args = parser.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    weight_free = args.weight_free or args.quick
    base = list(QUICK) if args.quick else []
    preset = None if args.quick else args.preset  # --quick sets preset=test itself

    work = Path(tempfile.mkdtemp(prefix="tapkit-bench-e2e-"))
    before = load_average()
    runs: dict[str, Any] = {}
    failed = False
    try:
        for method in methods:
            overrides = base + list(WEIGHT_FREE.get(method, ()) if weight_free else ()) + extra
            cache, run_dir = work / method / "cache", work / method / "run"
            run_dir.parent.mkdir(parents=True, exist_ok=True)
            cmd = command(method, preset, overrides, cache, run_dir)
            print(f"running {method}: {' '.join(cmd[1:])}", flush=True)
            child = run_child(cmd, work / method / "stdout.log", args.timeout)
            entry: dict[str, Any] = {
                "command": ["python", *cmd[1:]],
                **child,
                **read_metrics(run_dir),
            }
            if child["returncode"] != 0 or "timing" not in entry:
                failed = True
                entry["error"] = log_tail(work / method / "stdout.log")
                print(f"  FAILED (exit {child['returncode']}):\n{entry['error']}", flush=True)
            runs[method] = entry
    finally:
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    load = load_report(before, load_average())
    # The parent's own children's max, for reference (the per-run peaks above are exact).
    children_max = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    result = {
        "benchmark": "e2e",
        "quick": args.quick,
        "machine": machine_info(),
        "load_average": load,
        "preset": "test" if args.quick else (args.preset or "fast (the config's default)"),
        "overrides": base + extra,
        "weight_free": weight_free,
        "env": {
            k: os.environ[k]
            for k in ("TAPKIT_DISABLE_PLUGIN_AUTOLOAD", "OMP_NUM_THREADS", "CUDA_VISIBLE_DEVICES")
            if k in os.environ
        },
        "children_max_rss_mib": children_max * (1 if sys.platform == "darwin" else 1024) / 2**20,
        "runs": runs,
    }
    write_json(args.out, result)
    print_report(result)
    print(f"\nwrote {args.out}")
    return 1 if failed else 0


def print_report(result: dict[str, Any]) -> None:
    print_header("end-to-end demo", result["machine"], result["load_average"])
    seen = {s for r in result["runs"].values() for s in r.get("timing", {})}
    stages = [s for s in STAGE_ORDER if s in seen] + sorted(seen - set(STAGE_ORDER))
    rows = []
    for method, r in result["runs"].items():
        t = r.get("timing", {})
        aj = [(r.get(g) or {}).get("average_jaccard") for g in ("tools", "tissue")]
        rows.append(
            [
                method,
                r["wall_s"],
                r["peak_rss_mib"],
                r["cpu_user_s"] + r["cpu_system_s"],
                *[t.get(s) for s in stages],
                *[None if a is None else 100 * a for a in aj],
                (r.get("precision") or {}).get("ran", "-"),
            ]
        )
    print(f"\npreset {result['preset']}; seconds, MiB; AJ in percent")
    print(
        table(
            ["method", "wall", "peak MiB", "CPU s", *stages, "AJ tools", "AJ tissue",
             "precision"],
            rows,
        )
    )


if __name__ == "__main__":
    sys.exit(main())
