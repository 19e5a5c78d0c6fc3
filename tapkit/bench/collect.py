"""Reading finished tapkit runs back: which jobs are done, and their per-video metrics.

A run dir is what ``python -m tapkit`` writes (docs/formats.md, "What a tapkit run writes"):
``metrics.json`` (per group ``tools`` / ``tissue`` / ``all``, plus ``method``, ``sequence``,
``protocol``, ``components``, ``timing``), ``tracks.npz``, ``overlay.mp4`` and ``.hydra/``
with the job's ``overrides.yaml``. A run counts as finished when its ``metrics.json`` exists.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tapkit.bench.suite import Job, job_key

log = logging.getLogger(__name__)

#: The metric groups of metrics.json.
GROUPS = ("tools", "tissue", "all")


@dataclass
class RunRecord:
    """One run dir, as read back.

    Attributes:
        run_dir: the folder.
        overrides: the job's task overrides (``.hydra/overrides.yaml``), as recorded.
        finished: ``metrics.json`` exists and parses.
        method: the method (metrics.json ``method``, else the ``+method`` override).
        sequence: the clip's name (metrics.json ``sequence``).
        metrics: group -> metric name -> fraction (``None`` for a group without points).
        protocol: the scoring protocol's name.
        timing: wall time per stage, seconds.
        mtime: when metrics.json was written (newest wins among duplicates).
    """

    run_dir: Path
    overrides: tuple[str, ...] = ()
    finished: bool = False
    method: str | None = None
    sequence: str | None = None
    metrics: dict[str, dict[str, float] | None] = field(default_factory=dict)
    protocol: str | None = None
    timing: dict[str, Any] = field(default_factory=dict)
    mtime: float = 0.0

    @property
    def key(self) -> frozenset[str] | None:
        """The job identity (see :func:`tapkit.bench.suite.job_key`); None if unreadable."""
        try:
            return job_key(self.overrides)
        except Exception:  # a hand-edited overrides.yaml: the run simply matches no job
            return None

    def value(self, group: str, metric: str) -> float:
        """A metric of a group, NaN where absent."""
        scores = self.metrics.get(group) or {}
        value = scores.get(metric)
        return float(value) if isinstance(value, int | float) else math.nan


def _read_overrides(run_dir: Path) -> tuple[str, ...]:
    path = run_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return ()
    from omegaconf import OmegaConf

    try:
        return tuple(str(o) for o in OmegaConf.load(path))
    except Exception as exc:
        log.warning("cannot read %s: %s", path, exc)
        return ()


def _name_of(value: Any) -> str | None:
    if isinstance(value, dict):
        value = value.get("name")
    return None if value is None else str(value)


def _method_from_overrides(overrides: Sequence[str]) -> str | None:
    for override in overrides:
        key, _, value = override.partition("=")
        if key.lstrip("+") == "method":
            return value
    return None


def read_run(run_dir: str | os.PathLike) -> RunRecord:
    """Read one run dir (finished or not)."""
    run_dir = Path(run_dir)
    record = RunRecord(run_dir=run_dir, overrides=_read_overrides(run_dir))
    record.method = _method_from_overrides(record.overrides)
    path = run_dir / "metrics.json"
    if not path.is_file():
        return record
    try:
        content = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        log.warning("%s is unreadable (%s): the run counts as unfinished", path, exc)
        return record
    record.finished = True
    record.mtime = path.stat().st_mtime
    record.method = _name_of(content.get("method")) or record.method
    record.sequence = _name_of(content.get("sequence"))
    record.protocol = _name_of(content.get("protocol"))
    record.timing = content.get("timing") or {}
    for group in GROUPS:
        scores = content.get(group)
        record.metrics[group] = (
            {k: float(v) for k, v in scores.items() if isinstance(v, int | float)}
            if isinstance(scores, dict)
            else None
        )
    return record


def find_runs(root: str | os.PathLike) -> list[RunRecord]:
    """Every run dir under ``root``: a folder holding ``.hydra/overrides.yaml`` or metrics.json."""
    root = Path(root)
    if not root.is_dir():
        return []
    folders = {p.parent.parent for p in root.rglob(".hydra/overrides.yaml")}
    folders |= {p.parent for p in root.rglob("metrics.json")}
    return [read_run(folder) for folder in sorted(folders)]


def finished_by_key(records: Iterable[RunRecord]) -> dict[frozenset[str], RunRecord]:
    """The newest finished run of each job identity."""
    chosen: dict[frozenset[str], RunRecord] = {}
    for record in records:
        key = record.key
        if not record.finished or key is None:
            continue
        if key not in chosen or record.mtime > chosen[key].mtime:
            chosen[key] = record
    return chosen


def missing_jobs(jobs: Sequence[Job], records: Iterable[RunRecord]) -> list[Job]:
    """The jobs no finished run answers (same overrides, metrics.json present)."""
    done = finished_by_key(records)
    return [job for job in jobs if job.key not in done]


def records_for_jobs(jobs: Sequence[Job], records: Iterable[RunRecord]) -> list[RunRecord]:
    """The newest finished run of each job, in job order (jobs without one are left out).

    A run that does not say which clip it scored (an older metrics.json without ``sequence``)
    gets the case's name.
    """
    done = finished_by_key(records)
    chosen = []
    for job in jobs:
        record = done.get(job.key)
        if record is None:
            continue
        record.method = record.method or job.method
        record.sequence = record.sequence or job.case.name
        chosen.append(record)
    return chosen


def per_video_rows(records: Iterable[RunRecord]) -> list[dict[str, Any]]:
    """One flat row per (run, group) for plots and the per-video CSV.

    Each row: ``method``, ``sequence``, ``group``, ``run_dir``, ``protocol`` and every metric
    of the group (fractions). Groups without points are left out.
    """
    rows = []
    for record in records:
        for group in GROUPS:
            scores = record.metrics.get(group)
            if not scores:
                continue
            rows.append(
                {
                    "method": record.method,
                    "sequence": record.sequence,
                    "group": group,
                    "protocol": record.protocol,
                    "run_dir": str(record.run_dir),
                    **scores,
                }
            )
    return rows


def read_tracks(run_dir: str | os.PathLike):  # -> tuple[Tracks, np.ndarray]
    """A run's ``tracks.npz`` as (Tracks, group int [N]).

    Raises:
        DataError: the file is missing or lacks ``tracks`` / ``occluded``.
    """
    import numpy as np

    from tapkit.errors import DataError
    from tapkit.types import UNKNOWN, Tracks

    path = Path(run_dir) / "tracks.npz"
    if not path.is_file():
        raise DataError(f"{path} does not exist", hint="the run did not finish; rerun the bench")
    with np.load(path, allow_pickle=False) as npz:
        if "tracks" not in npz.files or "occluded" not in npz.files:
            raise DataError(f"{path} has no 'tracks' / 'occluded' arrays (has {npz.files})")
        tracks = Tracks(
            npz["tracks"],
            npz["occluded"],
            npz["occlusion_score"] if "occlusion_score" in npz.files else None,
        )
        group = (
            npz["group"] if "group" in npz.files else np.full(tracks.num_points, UNKNOWN)
        ).astype(np.int64)
    return tracks, group


def read_clip(run_dir: str | os.PathLike):  # -> tapkit.types.Clip
    """The clip a run tracked, in input pixels, loaded again from its ``.hydra/config.yaml``.

    The ``data`` node and ``cache_dir`` are resolved outside Hydra (``${oc.env:...}`` works;
    the demo's scene is read from, or regenerated into, the same cache).

    Raises:
        DataError: no resolved config in the run dir, or the clip cannot be loaded.
    """
    from omegaconf import OmegaConf

    from tapkit.data.load import load_clip
    from tapkit.errors import DataError

    path = Path(run_dir) / ".hydra" / "config.yaml"
    if not path.is_file():
        raise DataError(f"{path} does not exist: cannot tell which clip the run used")
    cfg = OmegaConf.load(path)
    try:
        cache_dir = str(OmegaConf.select(cfg, "cache_dir", throw_on_resolution_failure=True))
    except Exception:  # an interpolation only Hydra resolves: the documented default
        cache_dir = os.environ.get("TAPKIT_CACHE", "~/.cache/tapkit")
    data = OmegaConf.to_container(cfg.data, resolve=True)
    return load_clip(data, Path(cache_dir).expanduser())
