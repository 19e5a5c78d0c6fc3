"""The paper's tables from finished runs, as markdown and CSV.

- Table I: per method, tools and tissue x AJ, δ_avg, OA, each the mean over videos of the
  per-video values (as the SurgMotion paper averages; a video whose group has no visible
  ground truth is left out of that cell's mean, and the cell says over how many videos).
- Table II: the same on the *challenging cases*, the videos where a baseline's δ_avg on tools
  is under 75 % (docs/reference.md §6; the baseline is the paper's chained-flow "RAFT" row,
  ``flow_chain`` here).
- Table III: the ablations, built by :func:`tapkit.bench.ablation.ablation_table`.

Values are shown in percent (one decimal in markdown, two in CSV), as in the paper; the
per-video CSV keeps metrics.json's fractions.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tapkit.bench.collect import RunRecord
from tapkit.data.atomic import atomic_write_text

log = logging.getLogger(__name__)

#: (column label, metrics.json name) of the tables' metrics, in the paper's order.
TABLE_METRICS = (
    ("AJ", "average_jaccard"),
    ("δ_avg", "average_pts_within_thresh"),
    ("OA", "occlusion_accuracy"),
)
#: The groups of Tables I and II.
TABLE_GROUPS = ("tools", "tissue")
#: The paper's challenging-case rule: baseline δ_avg (tools) under this fraction.
CHALLENGING_THRESHOLD = 0.75
DEFAULT_BASELINE = "flow_chain"


@dataclass
class Table:
    """A table with a title, a header and rows of strings or numbers (None: no value).

    Attributes:
        title: one line, e.g. "Table I: ...".
        columns: header labels.
        rows: one list per row, as long as ``columns``; numbers are fractions shown in percent.
        notes: lines printed under the table.
        percent_columns: indices of the columns holding fractions (shown as percent).
    """

    title: str
    columns: list[str]
    rows: list[list[Any]]
    notes: list[str] = field(default_factory=list)
    percent_columns: set[int] = field(default_factory=set)

    def _cell(self, index: int, value: Any, digits: int) -> str:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return "–" if digits == 1 else ""
        if index in self.percent_columns:
            return f"{100.0 * float(value):.{digits}f}"
        return str(value)

    def to_markdown(self) -> str:
        """A GitHub-flavoured markdown table with its title and notes."""
        lines = [f"### {self.title}", ""]
        lines.append("| " + " | ".join(self.columns) + " |")
        align = ["---:" if i in self.percent_columns else "---" for i in range(len(self.columns))]
        lines.append("| " + " | ".join(align) + " |")
        for row in self.rows:
            lines.append("| " + " | ".join(self._cell(i, v, 1) for i, v in enumerate(row)) + " |")
        if not self.rows:
            lines.append("| " + " | ".join(["(no runs)"] + [""] * (len(self.columns) - 1)) + " |")
        if self.notes:
            lines.append("")
            lines.extend(self.notes)
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        """The table as CSV (percent with two decimals; empty cells for missing values)."""
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(
            [f"{c} (%)" if i in self.percent_columns else c for i, c in enumerate(self.columns)]
        )
        for row in self.rows:
            writer.writerow([self._cell(i, v, 2) for i, v in enumerate(row)])
        return buffer.getvalue()


def _mean(values: Sequence[float]) -> tuple[float, int]:
    finite = [v for v in values if not math.isnan(v)]
    return (sum(finite) / len(finite), len(finite)) if finite else (math.nan, 0)


def _ordered_methods(records: Sequence[RunRecord], methods: Sequence[str] | None) -> list[str]:
    if methods is not None:
        return list(methods)
    return list(dict.fromkeys(str(r.method) for r in records))


def method_table(
    records: Sequence[RunRecord],
    title: str,
    methods: Sequence[str] | None = None,
    videos: Sequence[str] | None = None,
    groups: Sequence[str] = TABLE_GROUPS,
) -> Table:
    """Per method: each group x AJ, δ_avg, OA, averaged over videos.

    Args:
        records: finished runs (one per method and video).
        title: the table's title.
        methods: the rows, in order (default: methods in the order they appear).
        videos: only these videos (default: all).
        groups: the metric groups, in column order.

    Returns:
        Columns ``method``, ``videos``, then ``<group> <metric>`` for each group and metric.
    """
    chosen = [r for r in records if videos is None or r.sequence in set(videos)]
    columns = ["method", "videos"] + [f"{g} {label}" for g in groups for label, _ in TABLE_METRICS]
    rows, counts_note = [], []
    for method in _ordered_methods(chosen, methods):
        mine = [r for r in chosen if r.method == method]
        row: list[Any] = [method, len({r.sequence for r in mine})]
        for group in groups:
            for label, metric in TABLE_METRICS:
                mean, count = _mean([r.value(group, metric) for r in mine])
                row.append(mean)
                if 0 < count < len(mine):
                    counts_note.append(f"{method} {group} {label}: {count} of {len(mine)} videos")
        rows.append(row)
    table = Table(title, columns, rows, percent_columns=set(range(2, len(columns))))
    protocols = sorted({r.protocol for r in chosen if r.protocol})
    if protocols:
        table.notes.append(
            f"Scoring protocol: {', '.join(protocols)}. Values in %, mean over videos."
        )
    if len(protocols) > 1:
        table.notes.append("Warning: runs were scored under different protocols.")
    if len({row[1] for row in rows}) > 1:
        table.notes.append("Methods were averaged over different numbers of videos.")
    if counts_note:
        table.notes.append(
            "Cells averaged over fewer videos (groups without visible ground "
            "truth): " + "; ".join(counts_note) + "."
        )
    return table


def main_table(records: Sequence[RunRecord], methods: Sequence[str] | None = None) -> Table:
    """Table I: tools / tissue x AJ, δ_avg, OA per method, averaged over all videos."""
    return method_table(records, "Table I: tracking accuracy (tools / tissue)", methods)


def challenging_videos(
    records: Sequence[RunRecord],
    baseline: str = DEFAULT_BASELINE,
    threshold: float = CHALLENGING_THRESHOLD,
    group: str = "tools",
    metric: str = "average_pts_within_thresh",
) -> list[str]:
    """The videos where the baseline's ``metric`` on ``group`` is under ``threshold``.

    Args:
        records: finished runs.
        baseline: the method whose score decides (the paper: chained RAFT flow).
        threshold: a fraction (the paper: 0.75, strict).
        group: the metric group (the paper: tools).
        metric: the metric (the paper: δ_avg).

    Returns:
        Video names, sorted. Videos the baseline has no score for are not challenging.
    """
    chosen = set()
    for record in records:
        if record.method == baseline:
            value = record.value(group, metric)
            if not math.isnan(value) and value < threshold:
                chosen.add(str(record.sequence))
    return sorted(chosen)


def challenging_table(
    records: Sequence[RunRecord],
    methods: Sequence[str] | None = None,
    baseline: str = DEFAULT_BASELINE,
    threshold: float = CHALLENGING_THRESHOLD,
) -> Table:
    """Table II: Table I restricted to the challenging cases (baseline δ_avg tools < 75 %)."""
    videos = challenging_videos(records, baseline, threshold)
    title = (
        f"Table II: challenging cases ({baseline} δ_avg on tools < "
        f"{100 * threshold:g} %: {len(videos)} videos)"
    )
    table = method_table(records, title, methods, videos=videos)
    if not any(r.method == baseline for r in records):
        table.rows = []
        table.notes.insert(
            0,
            f"No run of the baseline {baseline!r}: no challenging cases can "
            "be chosen (add it to --methods or pick --baseline).",
        )
    elif not videos:
        table.rows = []
        table.notes.insert(0, f"No video is challenging for {baseline}.")
    else:
        table.notes.insert(0, "Videos: " + ", ".join(videos) + ".")
    return table


def per_video_table(records: Sequence[RunRecord]) -> Table:
    """Every run: method, video, and each group's AJ, δ_avg, OA (for the appendix)."""
    columns = ["method", "video"] + [
        f"{g} {label}" for g in TABLE_GROUPS for label, _ in TABLE_METRICS
    ]
    rows = [
        [r.method, r.sequence] + [r.value(g, m) for g in TABLE_GROUPS for _, m in TABLE_METRICS]
        for r in sorted(records, key=lambda r: (str(r.sequence), str(r.method)))
    ]
    return Table("Per-video results", columns, rows, percent_columns=set(range(2, len(columns))))


def write_table(table: Table, folder: str | os.PathLike, stem: str) -> list[Path]:
    """Write ``<stem>.md`` and ``<stem>.csv`` (when the table has CSV) atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for suffix, text in ((".md", table.to_markdown()), (".csv", table.to_csv())):
        if not text:
            continue
        path = folder / f"{stem}{suffix}"
        atomic_write_text(path, text)
        written.append(path)
    return written
