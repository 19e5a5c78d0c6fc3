"""Long clips: time per stage, peak memory and AJ against clip length, for every method.

Usage::

    python benchmarks/bench_scaling.py                                  # 40,100,200,500 frames
    python benchmarks/bench_scaling.py --frames 40,100 --methods flow_chain,surgmotion
    python benchmarks/bench_scaling.py --report a.json b.json --out s.json   # merge, table, plot
    python benchmarks/bench_scaling.py --quick --out /tmp/s.json         # seconds (tests)

Each cell (method, T) is one ``python -m tapkit +method=<m> data.num_frames=<T>`` child
process on the built-in generator at its 320x256 default (``data.seed`` 0, ``medium``), with
its own empty cache (the clip generated and preprocessed from scratch, as on a first run) and
run dir, as :mod:`bench_e2e` runs the demo: ``wall_s`` (launch to exit), ``peak_rss_mib``
(``ru_maxrss`` of ``os.wait4`` on that child: its own peak), CPU seconds, ``metrics.json``'s
seconds per stage, the tools / tissue AJ, and for the TTO methods the steps and curriculum
the run resolved (``runtime.train_schedule``) and the preprocessing's pair counts.

The JSON (``--out``, default ``benchmarks/results/scaling.json``) is rewritten after every
cell, so a long sweep interrupted keeps what it measured; ``--resume`` skips cells already in
it. ``--report`` merges result files (later files win per cell) and prints the markdown table;
``--plot`` (default next to the JSON, ``.png``) draws time, memory and AJ against T with
:func:`tapkit.viz.plot_scaling`. A cell run with an explicit ``train.steps=`` override (to
time what depends on T when full training does not fit) has its AJ in parentheses in the
table, and only its memory is plotted: its AJ and wall time are not the method's. A failed or timed-out cell is recorded with its log's tail
and the sweep goes on; the exit status is then 1.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_e2e import WEIGHT_FREE, command, log_tail, read_metrics, run_child  # noqa: E402
from common import (  # noqa: E402
    base_parser,
    load_average,
    load_report,
    machine_info,
    print_header,
    split_overrides,
    write_json,
)

METHODS = ("flow_chain", "mft", "tool_chain", "surgmotion", "omnimotion")
FRAMES = (40, 100, 200, 500)
#: ``--quick``: tiny clips and two steps; proves the path works, measures nothing.
QUICK = ("preset=test", "data.width=96", "data.height=80", "train.steps=2")
QUICK_FRAMES = (6, 10)
#: Stages shown in the table, in pipeline order.
STAGES = ("load", "preprocess", "train_setup", "train", "inference", "track", "overlay")


def cell_key(method: str, frames: int) -> str:
    return f"{method}@{int(frames)}"


def run_cell(method: str, frames: int, work: Path, extra: list[str], quick: bool,
             timeout: float | None) -> dict[str, Any]:
    """Run one (method, T) cell in a child process; its measurements."""
    overrides = [*(QUICK if quick else ()), f"data.num_frames={int(frames)}"]
    if quick:
        overrides.append(f"data.max_frames={int(frames)}")  # preset=test keeps 8 otherwise
    overrides += [*WEIGHT_FREE.get(method, ()), *extra]
    folder = work / cell_key(method, frames).replace("@", "_")
    cache, run_dir = folder / "cache", folder / "run"
    folder.mkdir(parents=True, exist_ok=True)
    argv = command(method, None, overrides, cache, run_dir)
    print(f"running {method} at {frames} frames: {' '.join(argv[1:])}", flush=True)
    before = load_average()
    child = run_child(argv, folder / "stdout.log", timeout)
    entry: dict[str, Any] = {"method": method, "frames": int(frames),
                             "command": ["python", *argv[1:]], **child,
                             "load_average": load_report(before, load_average()),
                             **read_metrics(run_dir)}
    entry.update(run_details(run_dir))
    if child["returncode"] != 0 or "timing" not in entry:
        entry["error"] = log_tail(folder / "stdout.log")
        print(f"  FAILED (exit {child['returncode']}, timed out {child['timed_out']}):\n"
              f"{entry['error']}", flush=True)
    else:
        print(f"  {child['wall_s']:.0f} s, peak {child['peak_rss_mib']:.0f} MiB", flush=True)
    return entry


def run_details(run_dir: Path) -> dict[str, Any]:
    """What the run resolved for its length: steps and curriculum, the preprocessing's pairs."""
    path = run_dir / "metrics.json"
    if not path.is_file():
        return {}
    metrics = json.loads(path.read_text())
    runtime = metrics.get("runtime") or {}
    details: dict[str, Any] = {}
    for key in ("train_schedule", "supervision"):
        if key in runtime:
            details[key] = runtime[key]
    return details


def load_runs(paths: list[Path]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The cells of result files merged (a later file wins per cell), and their headers."""
    runs: dict[str, Any] = {}
    headers = []
    for path in paths:
        data = json.loads(Path(path).read_text())
        headers.append({k: data.get(k) for k in ("machine", "load_average", "overrides")})
        runs.update(data.get("runs", {}))
    return runs, headers


def ordered_cells(runs: dict[str, Any]) -> list[dict[str, Any]]:
    methods = [m for m in METHODS if any(r["method"] == m for r in runs.values())]
    methods += sorted({r["method"] for r in runs.values()} - set(methods))
    return sorted(runs.values(), key=lambda r: (methods.index(r["method"]), r["frames"]))


def short_run(cell: dict[str, Any]) -> bool:
    """A cell trained with an explicit ``train.steps=`` override (to time the stages that
    depend on T when full training does not fit): its AJ is not the method's."""
    return cell.get("train_schedule") is not None and any(
        str(a).startswith("train.steps=") for a in cell.get("command", ()))


def markdown_table(runs: dict[str, Any]) -> str:
    """One row per cell: wall, peak memory, stage seconds, steps, AJ tools / tissue."""
    head = ["method", "frames", "wall s", "peak MiB", *[f"{s} s" for s in STAGES], "steps",
            "AJ tools", "AJ tissue"]
    lines = ["| " + " | ".join(head) + " |", "| --- | " + " | ".join("---:" for _ in head[1:])
             + " |"]
    for r in ordered_cells(runs):
        if r.get("error"):
            why = "timed out" if r.get("timed_out") else f"failed (exit {r.get('returncode')})"
            lines.append(f"| {r['method']} | {r['frames']} | {why} |" + " |" * (len(head) - 3))
            continue
        timing = r.get("timing", {})
        steps = (r.get("train_schedule") or {}).get("steps")
        aj = [(r.get(g) or {}).get("average_jaccard") for g in ("tools", "tissue")]
        # A short run's AJ in parentheses: the stages were timed, the method not trained.
        form = "({:.1f})" if short_run(r) else "{:.1f}"
        cells = [r["method"], str(r["frames"]), f"{r['wall_s']:.0f}", f"{r['peak_rss_mib']:.0f}",
                 *[_seconds(timing.get(s)) for s in STAGES], "-" if steps is None else str(steps),
                 *["-" if a is None else form.format(100 * a) for a in aj]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _seconds(value: Any) -> str:
    return "-" if value is None else f"{value:.1f}"


def plot(runs: dict[str, Any], path: Path) -> Path:
    """time, memory and AJ against T (:func:`tapkit.viz.plot_scaling`)."""
    from tapkit.viz import plot_scaling

    rows = [r for r in ordered_cells(runs) if not r.get("error")]
    series: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for r in rows:
        aj = {g: None if short_run(r) else (r.get(g) or {}).get("average_jaccard")
              for g in ("tools", "tissue")}
        values = {"wall time (min)": None if short_run(r) else r["wall_s"] / 60,
                  "peak memory (GiB)": r["peak_rss_mib"] / 1024,
                  "AJ tools (%)": None if aj["tools"] is None else 100 * aj["tools"],
                  "AJ tissue (%)": None if aj["tissue"] is None else 100 * aj["tissue"]}
        for panel, value in values.items():
            if value is not None:
                series.setdefault(panel, {}).setdefault(r["method"], []).append(
                    (float(r["frames"]), float(value)))
    return plot_scaling(series, path, x_label="frames (T)",
                        title="time, peak memory and AJ against clip length")


def main(argv: list[str] | None = None) -> int:
    argv, extra = split_overrides(sys.argv[1:] if argv is None else argv)
    parser = base_parser(__doc__.split("\n")[0], "scaling.json")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated")
    parser.add_argument("--frames", default=None,
                        help=f"comma-separated clip lengths (default {','.join(map(str, FRAMES))})")
    parser.add_argument("--timeout", type=float, default=None, help="seconds per cell")
    parser.add_argument("--resume", action="store_true", help="skip cells already in --out")
    parser.add_argument("--keep", action="store_true", help="keep the run dirs and caches")
    parser.add_argument("--plot", type=Path, default=None, help="PNG (default: --out's, .png)")
    parser.add_argument("--report", type=Path, nargs="+", default=None,
                        help="merge these result files into --out; table and plot only")
    args = parser.parse_args(argv)
    plot_path = args.plot or args.out.with_suffix(".png")

    if args.report:
        runs, headers = load_runs(args.report)
        write_json(args.out, {"benchmark": "scaling", "merged_from": [str(p) for p in args.report],
                              "headers": headers, "runs": runs})
        print(markdown_table(runs))
        print(f"\nwrote {args.out} and {plot(runs, plot_path)}")
        return 0

    methods = [m for m in args.methods.split(",") if m]
    default = QUICK_FRAMES if args.quick else FRAMES
    frames = [int(f) for f in args.frames.split(",")] if args.frames else list(default)
    runs: dict[str, Any] = {}
    if args.resume and args.out.is_file():
        runs = json.loads(args.out.read_text()).get("runs", {})
    result = {"benchmark": "scaling", "quick": args.quick, "machine": machine_info(),
              "overrides": extra, "frames": frames, "methods": methods, "runs": runs}
    before = load_average()
    work = Path(tempfile.mkdtemp(prefix="tapkit-bench-scaling-"))
    failed = False
    try:
        for method in methods:
            for count in frames:
                key = cell_key(method, count)
                if key in runs and not runs[key].get("error"):
                    print(f"{key}: already measured (--resume)")
                    continue
                runs[key] = run_cell(method, count, work, extra, args.quick, args.timeout)
                failed |= bool(runs[key].get("error"))
                if not args.keep:
                    shutil.rmtree(work / key.replace("@", "_"), ignore_errors=True)
                result["load_average"] = load_report(before, load_average())
                write_json(args.out, result)
    finally:
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    result["load_average"] = load_report(before, load_average())
    write_json(args.out, result)
    print_header("scaling", result["machine"], result["load_average"])
    print(markdown_table(runs))
    print(f"\nwrote {args.out} and {plot(runs, plot_path)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
