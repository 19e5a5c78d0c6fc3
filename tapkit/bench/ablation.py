"""Table III, the ablations: tool-mask loss / ARAP / long-term loss on or off, from run dirs.

Usage::

    python -m tapkit -m +method=surgmotion +experiment=ablation_grid flow=dis matcher=sift mask=files
    python -m tapkit.bench.ablation multirun/2026-12-13_10-00-00        # -> table3_ablation.{md,csv}
    python -m tapkit.bench.ablation multirun/A multirun/B --out docs/tables

Each run dir (one with a ``metrics.json``, found recursively) is put in a row by what actually
ran, read from its resolved config (``.hydra/config.yaml``, else ``config.yaml``): the mask
term is on when ``loss.mask.value > 0`` and a mask provider ran; ARAP when
``loss.rigidity.value > 0`` and a rigidity prior was configured; long-term when
``loss.long_term.value > 0`` and a matcher ran. Rows are the paper's order (none, mask,
mask + ARAP, mask + long-term, ARAP + long-term, all; any other combination after them), each
the mean over its runs (videos, seeds) of tools and tissue AJ, δ_avg and OA.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from tapkit.bench.collect import read_run
from tapkit.bench.tables import TABLE_GROUPS, TABLE_METRICS, Table, write_table

log = logging.getLogger(__name__)

#: (mask, ARAP, long-term) rows in the order of the table, with their ablation option names.
ROWS: tuple[tuple[tuple[bool, bool, bool], str], ...] = (
    ((False, False, False), "none"),
    ((True, False, False), "mask"),
    ((True, True, False), "mask_arap"),
    ((True, False, True), "mask_lt"),
    ((False, True, True), "arap_lt"),
    ((True, True, True), "all"),
)
_ORDER = {flags: k for k, (flags, _) in enumerate(ROWS)}


def _config_of(run_dir: Path) -> Any:
    for path in (run_dir / ".hydra" / "config.yaml", run_dir / "config.yaml"):
        if path.is_file():
            return OmegaConf.load(path)
    return None


def _weight(cfg: Any, term: str) -> float:
    node = OmegaConf.select(cfg, f"loss.{term}")
    if node is None:
        return 0.0
    value = node.get("value", 0.0) if hasattr(node, "get") else node
    try:
        return float(value)
    except (TypeError, ValueError):
        return 0.0


def _component(cfg: Any, kind: str) -> str:
    name = OmegaConf.select(cfg, f"{kind}.name")
    return "none" if name is None else str(name)


def terms_of(run_dir: str | os.PathLike) -> tuple[bool, bool, bool] | None:
    """(mask, ARAP, long-term) of a run, from its config; None without one."""
    cfg = _config_of(Path(run_dir))
    if cfg is None:
        return None
    return (
        _weight(cfg, "mask") > 0 and _component(cfg, "mask") != "none",
        _weight(cfg, "rigidity") > 0 and _component(cfg, "rigidity") != "none",
        _weight(cfg, "long_term") > 0 and _component(cfg, "matcher") != "none",
    )


def _mean(values: Sequence[float]) -> float | None:
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else None


def ablation_table(run_dirs: Sequence[str | os.PathLike]) -> Table | None:
    """Table III from the given run dirs (unfinished ones and non-TTO methods are skipped).

    Returns:
        A :class:`~tapkit.bench.tables.Table` (columns mask, ARAP, long-term, runs, then
        tools / tissue x AJ, δ_avg, OA, in percent), or None when no run qualifies.
    """
    rows: dict[tuple[bool, bool, bool], list[Any]] = {}
    sequences: set[str] = set()
    for run_dir in run_dirs:
        record = read_run(run_dir)
        if not record.finished:
            continue
        cfg = _config_of(Path(run_dir))
        if cfg is None or _component(cfg, "tracker") != "tto":
            continue
        flags = terms_of(run_dir)
        rows.setdefault(flags, []).append(record)
        sequences.add(str(record.sequence))
    if not rows:
        return None
    columns = ["mask", "ARAP", "long-term", "runs"] + [
        f"{group} {label}" for group in TABLE_GROUPS for label, _ in TABLE_METRICS
    ]
    body = []
    for flags in sorted(rows, key=lambda f: (_ORDER.get(f, len(ROWS)), f)):
        records = rows[flags]
        row: list[Any] = ["✓" if f else "–" for f in flags] + [len(records)]
        for group in TABLE_GROUPS:
            for _, metric in TABLE_METRICS:
                row.append(_mean([r.value(group, metric) for r in records]))
        body.append(row)
    table = Table("Table III: ablations (tool-mask loss / ARAP / long-term loss)", columns, body,
                  percent_columns=set(range(4, len(columns))))
    table.notes.append(
        f"Values in %, mean over runs ({len(sequences)} clip(s): {', '.join(sorted(sequences))})."
    )
    protocols = sorted({r.protocol for rs in rows.values() for r in rs if r.protocol})
    if protocols:
        table.notes.append(f"Scoring protocol: {', '.join(protocols)}.")
    return table


def find_run_dirs(roots: Sequence[str | os.PathLike]) -> list[Path]:
    """Every folder under ``roots`` (recursively, the roots included) with a metrics.json."""
    found: list[Path] = []
    for root in roots:
        root = Path(root)
        found += sorted(p.parent for p in root.rglob("metrics.json"))
    return list(dict.fromkeys(found))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tapkit.bench.ablation",
        description="Table III (ablations) from multirun dirs: markdown + CSV.",
    )
    parser.add_argument("roots", nargs="+", type=Path, help="multirun dir(s) or run dirs")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for table3_ablation.{md,csv} (default: the first root)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    run_dirs = find_run_dirs(args.roots)
    table = ablation_table(run_dirs)
    if table is None:
        print(f"no finished TTO runs under {', '.join(map(str, args.roots))}", file=sys.stderr)
        return 1
    written = write_table(table, args.out or args.roots[0], "table3_ablation")
    print(table.to_markdown())
    for path in written:
        log.info("wrote %s", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
