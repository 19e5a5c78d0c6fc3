"""``python -m tapkit.bench collect DIR [DIR ...] [--out FOLDER]``: one table over finished runs.

Reads every run dir under the given folders (a multirun's sweep dir, a benchmark's ``runs/``,
single run dirs) and prints a per-video table and the mean over videos, one row per *setting*:
the method plus the job's own overrides other than the clip (so ``loss.mask.value=0`` and
``=1`` of an ablation sweep over ``data.sequence=all`` are two rows, each averaged over every
sequence). With ``--out`` both tables are also written as markdown and CSV.
"""

from __future__ import annotations

import argparse
import copy
import sys
from collections.abc import Sequence
from pathlib import Path

from tapkit.bench.collect import RunRecord, find_runs
from tapkit.bench.tables import method_table, per_video_table, write_table
from tapkit.errors import DataError

__all__ = ["collect_main", "setting_of"]

#: Override keys that say which clip a job ran on, or where and how it ran (not its setting).
_CLIP_KEYS = ("data", "data.root", "data.sequence", "data.video", "data.path", "data.seed",
              "data.difficulty", "method", "hydra", "cache_dir", "device", "progress", "debug")


def setting_of(record: RunRecord) -> str:
    """The method and the job's overrides that are not about the clip, e.g.
    ``surgmotion loss.mask.value=0``."""
    rest = []
    for override in record.overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        if key in _CLIP_KEYS or key.startswith("hydra.") or key.startswith("hydra/"):
            continue
        rest.append(override)
    return " ".join([str(record.method or "?"), *rest])


def collect_main(argv: Sequence[str]) -> int:
    """The ``collect`` subcommand; returns the exit status (1 when no run is finished).

    Raises:
        DataError: a folder that does not exist.
    """
    parser = argparse.ArgumentParser(
        prog="python -m tapkit.bench collect",
        description="One table over finished tapkit runs (a multirun sweep dir, run dirs).")
    parser.add_argument("folders", nargs="+", help="sweep dirs or run dirs to read")
    parser.add_argument("--out", help="also write per_video.{md,csv} and mean.{md,csv} here")
    args = parser.parse_args(list(argv))
    records: list[RunRecord] = []
    for folder in map(Path, args.folders):
        if not folder.is_dir():
            raise DataError(f"{folder} does not exist",
                            hint="give a multirun sweep dir (hydra.sweep.dir) or run dirs")
        records += find_runs(folder)
    finished = [r for r in records if r.finished]
    unfinished = [r for r in records if not r.finished]
    rows = []
    for record in finished:
        row = copy.copy(record)
        row.method = setting_of(record)
        rows.append(row)
    tables = [per_video_table(rows),
              method_table(rows, "Mean over videos (tools / tissue)")]
    for table in tables:
        print(table.to_markdown())
    if args.out:
        for table, stem in zip(tables, ("per_video", "mean")):
            write_table(table, args.out, stem)
        print(f"tables: {Path(args.out) / 'per_video.md'}, {Path(args.out) / 'mean.md'}")
    for record in unfinished:
        print(f"unfinished (no metrics.json): {record.run_dir}", file=sys.stderr)
    return 0 if finished else 1
