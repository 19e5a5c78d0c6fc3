"""Helpers shared by the ``bench_*.py`` scripts: machine description, a repeat timer, atomic
JSON output and plain-text tables.

The scripts run as ``python benchmarks/bench_<name>.py`` (so this folder is on ``sys.path``)
and import these as ``from common import ...``; there is no ``benchmarks`` package.

Every result file carries :func:`machine_info` (CPU model and flags, cores, memory, torch
version and threads, GPU, git commit, date) and the load average before and after the
measurement (:func:`load_report`): on a shared 2-core machine another job's load halves what
a benchmark measures, and the JSON should say so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

#: CPU flags worth recording: they decide what bf16 and fp32 GEMMs can reach.
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


# Machine --------------------------------------------------------------------------------------


def cpu_model() -> dict[str, Any]:
    """The CPU's model name and the GEMM-relevant flags, from ``/proc/cpuinfo`` (Linux),
    read as ``train.precision=auto``'s probe reads them."""
    from tapkit.engine.precision import cpu_model_and_flags

    model, flags = cpu_model_and_flags()
    present = set(flags.split())
    return {"model": model, "flags": [f for f in CPU_FLAGS if f in present]}


def memory_gib() -> float | None:
    """Total memory in GiB (``/proc/meminfo``), or None where it cannot be read."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, or None (not on this OS)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def git_commit() -> dict[str, Any]:
    """HEAD's commit and whether the working tree differs from it (None outside a checkout)."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def machine_info() -> dict[str, Any]:
    """Where and when a benchmark ran: CPU, cores, memory, torch, GPU, commit, date."""
    import torch

    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    gpu = None
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        gpu = {
            "name": props.name,
            "count": torch.cuda.device_count(),
            "memory_gib": round(props.total_memory / 2**30, 1),
            "cuda": torch.version.cuda,
        }
    return {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "memory_gib": memory_gib(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "gpu": gpu,
        "git": git_commit(),
        # What decides bf16's speed on this CPU (train.precision=auto reads the same probe):
        # the ATen code path, oneDNN's native-bf16 answer, and a 256^3 GEMM in both dtypes.
        "cpu_precision": cpu_precision(),
    }


def cpu_precision() -> dict[str, Any]:
    """The CPU's capability and the bf16/fp32 GEMM probe of :mod:`tapkit.engine.precision`
    (measured now, not read from a cache), with the environment overrides in force."""
    from tapkit.engine.precision import choose_precision, gemm_probe

    probe = gemm_probe()
    choice = choose_precision("auto", "cpu", probe=lambda _: probe)
    return {
        "capability": probe.capability,
        "onednn_bf16": probe.onednn_bf16,
        "fp32_gflops_256": round(probe.fp32_gflops, 2),
        "bf16_gflops_256": round(probe.bf16_gflops, 2),
        "auto_precision": choice.precision,
        "ATEN_CPU_CAPABILITY": os.environ.get("ATEN_CPU_CAPABILITY"),
        "ONEDNN_MAX_CPU_ISA": os.environ.get("ONEDNN_MAX_CPU_ISA"),
    }


def load_report(before: list[float] | None, after: list[float] | None) -> dict[str, Any]:
    """Load averages around a measurement, and whether other jobs shared the machine.

    "Shared" means the 1-minute load *before* the benchmark started (its own threads are not
    in it yet) was over half the CPU count: then the numbers are lower bounds on the
    machine's speed, not its speed.
    """
    cpus = os.cpu_count() or 1
    shared = None if before is None else before[0] > 0.5 * cpus
    note = None
    if shared:
        note = (
            f"machine shared with other jobs: 1-min load {before[0]} on {cpus} CPUs before "
            "the run; these numbers understate an idle machine"
        )
    return {"before": before, "after": after, "shared": shared, "note": note}


# Timing ---------------------------------------------------------------------------------------


@dataclass
class Timing:
    """Wall-clock seconds over repeats (after warm-up)."""

    median: float  # median seconds of one call
    min: float  # fastest call
    mean: float
    repeats: int  # calls timed
    warmup: int  # calls run first and not timed

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def measure(
    fn: Callable[[], Any],
    repeats: int = 5,
    warmup: int = 1,
    sync: Callable[[], Any] | None = None,
) -> Timing:
    """Time ``fn()``: ``warmup`` untimed calls, then ``repeats`` timed ones.

    Args:
        fn: the work; its result is discarded.
        repeats: timed calls (>= 1).
        warmup: untimed calls first (allocator, kernels, lazy imports).
        sync: called after each call, inside the timed region (e.g.
            ``torch.cuda.synchronize`` so that asynchronous GPU work is counted).

    Returns:
        :class:`Timing` with the median and minimum (the minimum is the least disturbed by
        other jobs; the median is what a caller should expect).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
        if sync is not None:
            sync()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        if sync is not None:
            sync()
        times.append(time.perf_counter() - started)
    return Timing(
        median=statistics.median(times),
        min=min(times),
        mean=statistics.fmean(times),
        repeats=repeats,
        warmup=warmup,
    )


# Output ---------------------------------------------------------------------------------------


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as indented JSON, atomically: a temporary file in the same folder, then
    ``os.replace``, so a reader never sees half a file and a crash leaves the old one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(data, handle, indent=1, default=_json_default)
            handle.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _json_default(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item"):  # numpy / torch scalars
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain-text table: left-aligned first column, right-aligned others; floats as given
    by :func:`fmt`."""
    cells = [[fmt(c) for c in row] for row in rows]
    widths = [max(len(str(h)), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
    lines = []
    for row in [list(map(str, headers)), *cells]:
        parts = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:])]
        lines.append("  ".join(parts).rstrip())
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def fmt(value: Any) -> str:
    """A number with 3-4 significant digits (or '-' for None)."""
    if value is None:
        return "-"
    if isinstance(value, bool) or not isinstance(value, float):
        return str(value)
    if value == 0:
        return "0"
    magnitude = abs(value)
    if magnitude >= 1000:
        return f"{value:,.0f}"
    if magnitude >= 1:
        return f"{value:.3g}" if magnitude < 100 else f"{value:.0f}"
    return f"{value:.3g}"


def print_header(title: str, machine: dict[str, Any], load: dict[str, Any] | None = None) -> None:
    """One line naming the benchmark and the machine, and the shared-machine note if any."""
    gpu = machine.get("gpu")
    print(
        f"{title}: {machine['cpu']['model']}, {machine['cpus_usable']} CPUs, torch "
        f"{machine['torch']} ({machine['torch_threads']} threads)"
        + (f", {gpu['name']}" if gpu else "")
        + f", {machine['date']}"
    )
    cpu = machine.get("cpu_precision")
    if cpu:
        print(f"CPU {cpu['capability']}, oneDNN bf16 {'yes' if cpu['onednn_bf16'] else 'no'}, "
              f"GEMM 256^3 fp32 {cpu['fp32_gflops_256']} / bf16 {cpu['bf16_gflops_256']} "
              f"GFLOP/s -> precision=auto trains in {cpu['auto_precision']}")
    if load is not None:
        print(f"load average before {load['before']}, after {load['after']}")
        if load.get("note"):
            print(f"NOTE: {load['note']}")


def base_parser(description: str, default_out: str) -> argparse.ArgumentParser:
    """The options every script has: ``--out`` and ``--quick``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--out", type=Path, default=RESULTS / default_out, help=f"JSON (default {default_out})"
    )
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes, seconds: checks the script runs"
    )
    return parser


def split_overrides(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """The script's own arguments, and the tapkit overrides after a ``--`` (passed to every
    run unchanged)."""
    argv = list(argv)
    if "--" not in argv:
        return argv, []
    cut = argv.index("--")
    return argv[:cut], argv[cut + 1:]
