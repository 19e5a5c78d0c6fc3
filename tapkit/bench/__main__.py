"""``python -m tapkit.bench``: methods x clips through Hydra multirun, then the paper's tables.

Usage::

    python -m tapkit.bench --methods flow_chain,omnimotion,surgmotion --suite synthetic \\
        --seeds 0,1,2 --difficulties easy,medium,hard --out bench/synthetic --launcher joblib
    python -m tapkit.bench --methods flow_chain,surgmotion --suite surgicalmotion --root DATA \\
        --out bench/sm --launcher submitit_slurm hydra.launcher.partition=gpu trainer=gpu
    python -m tapkit.bench --methods flow_chain --suite tapvid --path tapvid_davis.pkl --out bench/davis
    python -m tapkit.bench collect multirun/2026-01-01_12-00-00 --out tables/   # any sweep dir
    python -m tapkit.bench --methods flow_chain,omnimotion,surgmotion --ablations --suite synthetic \
        --seeds 0 --difficulties medium --out bench/all flow=dis matcher=sift mask=files

Runs go to ``OUT/runs/launch-NNN/<job num>/`` (one sweep dir per launch); finished runs
(``metrics.json`` present, same overrides) are never launched again, so rerunning the same
command resumes an interrupted benchmark and adding a method runs only that method. Then
``--ablations`` adds Table III's rows (the method with each of the tool-mask, ARAP and
long-term terms on or off, ``+experiment/ablation=<row>``) on every clip. Then
``OUT/tables/`` (Tables I-III and per-video results, markdown and CSV), ``OUT/plots/``
(per-video metric plots), ``OUT/compare/<clip>.mp4`` (methods side by side) and
``OUT/benchmark.md`` (everything in one page). Extra ``key=value`` arguments go to every run
(``hydra.*`` / ``hydra/...`` ones only to the launch). docs/benchmark.md has the details.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tapkit.bench.ablation import ablation_table
from tapkit.bench.collect import (
    RunRecord,
    find_runs,
    missing_jobs,
    per_video_rows,
    read_clip,
    read_tracks,
    records_for_jobs,
)
from tapkit.bench.suite import (
    ABLATION_ROWS,
    LAUNCHERS,
    SUITES,
    Case,
    Job,
    LaunchOptions,
    ablation_jobs,
    build_jobs,
    check_launcher_installed,
    multirun_command,
    product_blocks,
    shell_line,
    surgicalmotion_cases,
    synthetic_cases,
    tapvid_cases,
)
from tapkit.bench.tables import (
    CHALLENGING_THRESHOLD,
    DEFAULT_BASELINE,
    Table,
    challenging_table,
    main_table,
    per_video_table,
    write_table,
)
from tapkit.data.atomic import atomic_write_text
from tapkit.errors import TapkitError

log = logging.getLogger("tapkit.bench")

#: Metrics plotted per video.
PLOTTED_METRICS = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy")


def _split_list(text: str | None) -> list[str]:
    return [part.strip() for part in (text or "").split(",") if part.strip()]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m tapkit.bench",
        description="Run methods on every clip of a suite (Hydra multirun) and build the "
        "paper's tables, plots and comparison videos.",
    )
    parser.add_argument(
        "--methods",
        required=True,
        help="comma-separated +method options, e.g. flow_chain,mft,omnimotion,surgmotion",
    )
    parser.add_argument(
        "--ablations",
        nargs="?",
        const=",".join(ABLATION_ROWS),
        default=None,
        metavar="ROWS",
        help="also run Table III's ablation rows on every clip (default all six: "
        f"{','.join(ABLATION_ROWS)})",
    )
    parser.add_argument(
        "--ablation-method",
        default="surgmotion",
        help="the method whose terms the ablations switch (default surgmotion)",
    )
    parser.add_argument("--suite", required=True, choices=SUITES, help="which clips")
    parser.add_argument("--out", required=True, help="benchmark folder (runs, tables, plots)")
    parser.add_argument("--seeds", default="0,1,2", help="synthetic: scene seeds (default 0,1,2)")
    parser.add_argument(
        "--difficulties",
        default="easy,medium,hard",
        help="synthetic: difficulty levels (default easy,medium,hard)",
    )
    parser.add_argument("--root", help="surgicalmotion: the dataset root (data/ and Anotation/)")
    parser.add_argument("--sequences", help="surgicalmotion: only these sequences (default all)")
    parser.add_argument("--path", help="tapvid: the TAP-Vid .pkl (or .npz) file")
    parser.add_argument("--videos", help="tapvid: only these videos (default all)")
    parser.add_argument(
        "--preset", help="preset for every run (e.g. fast, paper); default: the config's"
    )
    parser.add_argument(
        "--launcher",
        default="joblib",
        choices=sorted(LAUNCHERS),
        help="Hydra launcher (default joblib: parallel on this machine)",
    )
    parser.add_argument("--jobs", type=int, help="joblib: runs at once (default: one per core)")
    parser.add_argument(
        "--baseline",
        default=DEFAULT_BASELINE,
        help=f"Table II baseline method (default {DEFAULT_BASELINE})",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=CHALLENGING_THRESHOLD,
        help="Table II: baseline tools δ_avg under this fraction (default 0.75)",
    )
    parser.add_argument(
        "--codec",
        default="auto",
        choices=("auto", "h264", "mp4v"),
        help="comparison video codec (default auto: H.264 where available)",
    )
    parser.add_argument("--no-videos", action="store_true", help="skip the comparison videos")
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="print the multirun commands and exit without running them",
    )
    parser.add_argument(
        "--tables-only",
        action="store_true",
        help="launch nothing; build the outputs from the finished runs",
    )
    parser.add_argument(
        "overrides",
        nargs="*",
        help="extra key=value overrides for every run (hydra.* ones: launch only)",
    )
    return parser.parse_args(argv)


def suite_cases(args: argparse.Namespace) -> list[Case]:
    """The clips of the chosen suite."""
    if args.suite == "synthetic":
        try:
            seeds = [int(s) for s in _split_list(args.seeds)]
        except ValueError as exc:
            raise TapkitError(f"--seeds must be integers, got {args.seeds!r}") from exc
        return synthetic_cases(seeds, _split_list(args.difficulties))
    if args.suite == "surgicalmotion":
        if not args.root:
            raise TapkitError("--suite surgicalmotion needs --root DIR (the dataset root)")
        return surgicalmotion_cases(args.root, _split_list(args.sequences) or None)
    if not args.path:
        raise TapkitError("--suite tapvid needs --path FILE.pkl (or FILE.npz)")
    return tapvid_cases(args.path, _split_list(args.videos) or None)


def split_overrides(overrides: Sequence[str]) -> tuple[list[str], list[str]]:
    """(task overrides, launch-only ``hydra.*`` / ``hydra/...`` overrides)."""
    task, hydra = [], []
    for override in overrides:
        if "=" not in override:
            raise TapkitError(f"{override!r} is not a key=value override")
        key = override.split("=", 1)[0].lstrip("+~")
        (hydra if key == "hydra" or key.startswith(("hydra.", "hydra/")) else task).append(override)
    return task, hydra


def next_launch_number(runs: Path) -> int:
    """One past the highest ``runs/launch-NNN`` number (1 for a new folder)."""
    numbers = [
        int(p.name.split("-", 1)[1])
        for p in runs.glob("launch-*")
        if p.name.split("-", 1)[1].isdigit()
    ]
    return max(numbers, default=0) + 1


def launch(
    missing: Sequence[Job],
    runs: Path,
    options: LaunchOptions,
    dry_run: bool = False,
    run: Callable[[list[str]], int] | None = None,
) -> list[list[str]]:
    """Launch the missing jobs, one multirun per product block; returns the commands.

    A failing multirun is logged and the next block still runs: the tables say what is missing.
    """
    run = run or (lambda argv: subprocess.run(argv, check=False).returncode)
    commands = []
    first = next_launch_number(runs)
    for index, block in enumerate(product_blocks(missing)):
        sweep_dir = runs / f"launch-{first + index:03d}"
        argv = multirun_command(block, sweep_dir, options)
        commands.append(argv)
        log.info("launch: %s", shell_line(argv))
        if dry_run:
            continue
        sweep_dir.mkdir(parents=True, exist_ok=True)  # reserves the number before the run
        status = run(argv)
        if status != 0:
            log.warning("the multirun in %s exited with status %d", sweep_dir, status)
    return commands


def comparison_videos(
    records: Sequence[RunRecord],
    folder: Path,
    codec: str = "auto",
    load_clip: Callable[[Path], Any] = read_clip,
) -> dict[str, dict]:
    """One side-by-side video per clip, every method's tracks on the clip's frames.

    Returns:
        clip name -> the written video's description (path, codec ...).
    """
    from tapkit.viz import write_side_by_side

    by_clip: dict[str, list[RunRecord]] = {}
    for record in records:
        by_clip.setdefault(str(record.sequence), []).append(record)
    written = {}
    for name, runs in by_clip.items():
        try:
            clip = load_clip(runs[0].run_dir)
            tracks_by_method, group = {}, None
            for record in runs:
                tracks, run_group = read_tracks(record.run_dir)
                if tracks.num_frames != clip.num_frames or (
                    group is not None and len(run_group) != len(group)
                ):
                    log.warning(
                        "%s: %s tracks do not match the clip; left out of the video",
                        name,
                        record.method,
                    )
                    continue
                group = run_group if group is None else group
                tracks_by_method[str(record.method)] = tracks
            if not tracks_by_method:
                continue
            info = write_side_by_side(
                folder / f"{_safe_name(name)}.mp4",
                clip.frames,
                tracks_by_method,
                group,
                clip.fps,
                codec=codec,
            )
            written[name] = info.to_dict()
        except TapkitError as error:
            log.warning("no comparison video for %s: %s", name, error)
    return written


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "clip"


def write_outputs(
    records: Sequence[RunRecord],
    out: Path,
    methods: Sequence[str],
    baseline: str,
    threshold: float,
    videos: bool = True,
    codec: str = "auto",
    ablation_records: Sequence[RunRecord] = (),
) -> list[Table]:
    """Tables, plots, comparison videos and OUT/benchmark.md from the chosen runs.

    ``records`` are the methods' runs (Tables I and II, plots, videos); ``ablation_records``
    the ablation rows' runs (Table III, left out when there are none).
    """
    from tapkit.viz import plot_per_video_metrics
    from tapkit.viz.plots import metric_label

    tables_dir, plots_dir = out / "tables", out / "plots"
    tables = [
        main_table(records, methods),
        challenging_table(records, methods, baseline, threshold),
    ]
    ablations = ablation_table([r.run_dir for r in ablation_records]) if ablation_records else None
    if ablations is not None:
        tables.append(ablations)
    stems = ["table1_main", "table2_challenging", "table3_ablation"]
    for table, stem in zip(tables, stems):
        write_table(table, tables_dir, stem)
    appendix = per_video_table(records)
    write_table(appendix, tables_dir, "per_video")

    plots = []
    rows = [row for row in per_video_rows(records) if row["group"] in ("tools", "tissue")]
    for metric in PLOTTED_METRICS:
        if any(metric in row for row in rows):
            plots.append(
                plot_per_video_metrics(
                    plots_dir / f"per_video_{metric}.png",
                    rows,
                    metric=metric,
                    threshold=threshold if metric == "average_pts_within_thresh" else None,
                    title=f"{metric_label(metric)} per video",
                )
            )
    compare = comparison_videos(records, out / "compare", codec) if videos else {}

    lines = ["# Benchmark", ""]
    for table in [*tables, appendix]:
        lines += [table.to_markdown(), ""]
    for path in plots:
        lines += [f"![{path.stem}]({path.relative_to(out).as_posix()})", ""]
    for name, info in compare.items():
        note = "" if info["browser_playable"] else " (mp4v: plays in VLC, not in most browsers)"
        lines.append(
            f"- {name}: [{Path(info['path']).name}]"
            f"({Path(info['path']).relative_to(out).as_posix()}){note}"
        )
    (out / "benchmark.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return tables


def run_benchmark(args: argparse.Namespace, program: Sequence[str] | None = None) -> int:
    """The whole command; returns the exit status (1 when some runs are still missing)."""
    methods = _split_list(args.methods)
    task_overrides, hydra_overrides = split_overrides(args.overrides)
    common = ([f"preset={args.preset}"] if args.preset else []) + task_overrides
    cases = suite_cases(args)
    jobs = build_jobs(methods, cases, common)
    ablations = (
        ablation_jobs(args.ablation_method, cases, common, _split_list(args.ablations))
        if args.ablations is not None
        else []
    )
    # An ablation row that is a method's own job ("all") runs once.
    every_job = list({job.key: job for job in [*jobs, *ablations]}.values())
    out = Path(args.out).expanduser().resolve()
    runs = out / "runs"
    missing = missing_jobs(every_job, find_runs(runs))
    log.info(
        "%d jobs (%d methods x %d clips, %d ablation runs): %d finished, %d to run",
        len(every_job),
        len(methods),
        len(cases),
        len(ablations),
        len(every_job) - len(missing),
        len(missing),
    )
    commands: list[list[str]] = []
    options = LaunchOptions(launcher=args.launcher, jobs=args.jobs, hydra_overrides=hydra_overrides)
    if program is not None:
        options.program = list(program)
    if args.dry_run:
        for argv in launch(missing, runs, options, dry_run=True):
            print(shell_line(argv))
        if not missing:
            print("# every run is finished: nothing to launch")
        return 0
    if missing and not args.tables_only:
        check_launcher_installed(args.launcher)
        commands = launch(missing, runs, options)
    records = find_runs(runs)
    still_missing = missing_jobs(every_job, records)
    chosen = records_for_jobs(jobs, records)
    chosen_ablations = records_for_jobs(ablations, records)
    out.mkdir(parents=True, exist_ok=True)
    _write_plan(out, args, every_job, commands, still_missing)
    if not chosen:
        log.error("no finished run to build tables from (see the run logs under %s)", runs)
        return 1
    tables = write_outputs(
        chosen,
        out,
        methods,
        args.baseline,
        args.threshold,
        videos=not args.no_videos,
        codec=args.codec,
        ablation_records=chosen_ablations,
    )
    for table in tables:
        print(table.to_markdown())
    print(f"outputs: {out / 'benchmark.md'}")
    if still_missing:
        log.warning(
            "%d runs did not finish: %s",
            len(still_missing),
            "; ".join(" ".join(job.overrides) for job in still_missing[:10]),
        )
        return 1
    return 0


def _write_plan(
    out: Path,
    args: argparse.Namespace,
    jobs: Sequence[Job],
    commands: Sequence[Sequence[str]],
    missing: Sequence[Job],
) -> None:
    plan = {
        "argv": sys.argv[1:],
        "suite": args.suite,
        "methods": _split_list(args.methods),
        "clips": list(dict.fromkeys(job.case.name for job in jobs)),
        "launched": [shell_line(c) for c in commands],
        "unfinished": [list(job.overrides) for job in missing],
    }
    atomic_write_text(out / "bench.json", json.dumps(plan, indent=2) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (2 for errors in the user's input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["collect"]:  # one table over finished runs (tapkit.bench.collect_cli)
        from tapkit.bench.collect_cli import collect_main

        try:
            return collect_main(argv[1:])
        except TapkitError as error:
            print(f"tapkit.bench: error: {error}", file=sys.stderr)
            return 2
    args = parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run_benchmark(args)
    except TapkitError as error:
        if os.environ.get("TAPKIT_DEBUG", "") not in ("", "0"):
            raise
        print(f"tapkit.bench: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
