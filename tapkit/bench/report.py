"""A benchmark's outputs from its finished runs: tables, plots, side-by-side videos, one page.

:func:`write_outputs` writes ``OUT/tables/`` (Tables I-III and per-video results),
``OUT/plots/``, ``OUT/compare/<clip>.mp4`` and ``OUT/benchmark.md``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tapkit.bench.ablation import ablation_table
from tapkit.bench.collect import RunRecord, per_video_rows, read_clip, read_tracks
from tapkit.bench.tables import (
    Table,
    challenging_table,
    main_table,
    per_video_table,
    write_table,
)
from tapkit.data.atomic import atomic_write_text
from tapkit.errors import TapkitError

__all__ = ["PLOTTED_METRICS", "comparison_videos", "write_outputs"]

log = logging.getLogger("tapkit.bench")

#: Metrics plotted per video.
PLOTTED_METRICS = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy")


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
    atomic_write_text(out / "benchmark.md", "\n".join(lines) + "\n")
    return tables
