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

This module is the command line; jobs are planned in :mod:`tapkit.bench.suite`, launched by
:mod:`tapkit.bench.launch`, read back by :mod:`tapkit.bench.collect` and reported by
:mod:`tapkit.bench.report`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from tapkit.bench.collect import find_runs, missing_jobs, records_for_jobs
from tapkit.bench.launch import launch, split_overrides
from tapkit.bench.report import write_outputs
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
    shell_line,
    surgicalmotion_cases,
    synthetic_cases,
    tapvid_cases,
)
from tapkit.bench.tables import CHALLENGING_THRESHOLD, DEFAULT_BASELINE
from tapkit.data.atomic import atomic_write_text
from tapkit.errors import TapkitError

log = logging.getLogger("tapkit.bench")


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
