"""``train.precision: auto``: the training precision this machine runs fastest.

bf16 autocast halves a step where the hardware multiplies bf16 natively (AVX-512 BF16 / AMX
on the CPU, any GPU since Ampere) and is ruinous where it does not: on an AVX2-only CPU
(an AMD EPYC of this project's CI kind) oneDNN has no bf16 kernel, a bf16 matmul falls back
to a scalar loop at about 1 GFLOP/s against 140 in fp32, and the README demo's 800 steps took
4 h 50 min instead of 27 min. So ``auto`` picks:

- CUDA: ``bf16-mixed`` where ``torch.cuda.is_bf16_supported()`` (TF32 matmuls are enabled
  separately by ``train.tf32``), else ``32-true``.
- CPU: ``bf16-mixed`` only where oneDNN reports native bf16 support *and* a short GEMM probe
  confirms bf16 is at least as fast as fp32 (:data:`BF16_FASTER`); else ``32-true``.

The probe (:func:`gemm_probe`: a 256 x 256 x 256 matmul in both dtypes, best of a few tries,
well under a second even where bf16 is slow) is measured once per machine and cached in
``<cache_dir>/machine/precision_probe.json``, keyed by the CPU model, its flags, the torch
version, the thread count and the ``ATEN_CPU_CAPABILITY`` / ``ONEDNN_MAX_CPU_ISA`` overrides
(so an AVX2 emulation on an AMX host is probed on its own). An explicit precision is honoured;
when the probe measured it at more than :data:`SLOW_FACTOR` x slower than fp32, one warning
says so. What ran and why goes into ``metrics.json`` (``runtime.precision``) and the closing
table.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: Precisions ``train.precision`` accepts (Lightning's names, plus ``auto``).
PRECISIONS = ("auto", "32-true", "32", "64-true", "64", "bf16-mixed", "bf16", "16-mixed", "16",
              "bf16-true", "16-true")
#: An explicit precision measured this many times slower than fp32 gets a warning.
SLOW_FACTOR = 3.0
#: ``auto`` takes bf16 on the CPU only when bf16 GEMMs reach this share of fp32's rate
#: (natively supported bf16 runs at 2-8x fp32; emulated at 1/100).
BF16_FASTER = 1.0
#: Bumped when the probe's method changes, so old cached answers are not reused.
PROBE_VERSION = 1


@dataclass
class ProbeResult:
    """One machine's GEMM probe: GFLOP/s of a 256^3 matmul in fp32 and bf16."""

    fp32_gflops: float
    bf16_gflops: float
    onednn_bf16: bool  # torch.ops.mkldnn._is_mkldnn_bf16_supported()
    capability: str  # torch.backends.cpu.get_cpu_capability(): "AVX2", "AVX512", ...
    key: str = ""

    @property
    def bf16_speedup(self) -> float:
        """bf16 rate / fp32 rate (>1: bf16 is faster)."""
        return self.bf16_gflops / max(self.fp32_gflops, 1e-9)


@dataclass
class PrecisionChoice:
    """The precision that trains, and why (written into metrics.json)."""

    requested: str
    precision: str
    reason: str
    probe: dict[str, Any] | None = None


def cpu_model_and_flags() -> tuple[str, str]:
    """(model name, flags as one space-separated string) of the first processor in
    /proc/cpuinfo (the platform's processor name and no flags elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return platform.processor() or platform.machine(), ""
    model = flags = ""
    for line in text.splitlines():
        name, _, value = line.partition(":")
        name = name.strip()
        if name == "model name" and not model:
            model = value.strip()
        elif name in ("flags", "Features") and not flags:
            flags = value.strip()
    return model or platform.machine(), flags


def machine_key() -> str:
    """What the probe's answer depends on, hashed: CPU model and flags, torch, threads, and
    the environment overrides of the CPU code path."""
    import torch

    from tapkit.hashing import digest

    model, flags = cpu_model_and_flags()
    parts = {
        "probe": PROBE_VERSION,
        "cpu": model,
        "flags": digest(flags, length=12),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "aten": os.environ.get("ATEN_CPU_CAPABILITY", ""),
        "onednn": os.environ.get("ONEDNN_MAX_CPU_ISA", ""),
    }
    return digest(parts)


def gemm_probe(size: int = 256, repeats: int = 3, budget_s: float = 2.0) -> ProbeResult:
    """Time a ``size``^3 matmul in fp32 and bf16 on the CPU (best of ``repeats``; a dtype
    whose first call alone takes longer than ``budget_s`` is not repeated)."""
    import torch

    def rate(dtype: torch.dtype) -> float:
        g = torch.Generator().manual_seed(0)
        a = torch.randn(size, size, generator=g).to(dtype)
        b = torch.randn(size, size, generator=g).to(dtype)
        torch.mm(a, b)  # warm-up: kernel selection, page faults
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - start)
            if best > budget_s:
                break
        return 2.0 * size**3 / max(best, 1e-9) / 1e9

    return ProbeResult(
        fp32_gflops=rate(torch.float32),
        bf16_gflops=rate(torch.bfloat16),
        onednn_bf16=onednn_bf16_supported(),
        capability=cpu_capability(),
    )


def onednn_bf16_supported() -> bool:
    """oneDNN's own answer: does this CPU have native bf16 instructions?"""
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


def cpu_capability() -> str:
    """ATen's CPU code path ("AVX2", "AVX512", "DEFAULT", ...)."""
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except AttributeError:
        return "unknown"


def cached_probe(cache_dir: Path | None) -> ProbeResult:
    """This machine's probe: read from ``<cache_dir>/machine/precision_probe.json`` when an
    entry for :func:`machine_key` is there, else measured and stored (atomically; a cache
    that cannot be written or read is only a slower start, never an error)."""
    key = machine_key()
    path = None if cache_dir is None else Path(cache_dir) / "machine" / "precision_probe.json"
    entries: dict[str, Any] = {}
    if path is not None and path.is_file():
        try:
            entries = json.loads(path.read_text())
            found = entries.get(key)
            if isinstance(found, dict):
                return ProbeResult(**found)
        except (OSError, ValueError, TypeError):
            entries = {}  # damaged: measured again and rewritten below
    result = gemm_probe()
    result.key = key
    if path is not None:
        try:
            from tapkit.data.atomic import atomic_write_text

            path.parent.mkdir(parents=True, exist_ok=True)
            entries = entries if isinstance(entries, dict) else {}
            entries[key] = asdict(result)
            atomic_write_text(path, json.dumps(entries, indent=1, sort_keys=True))
        except Exception as error:  # noqa: BLE001 - a cache is an optimisation
            log.debug("precision probe not cached at %s: %s", path, error)
    return result


def _probe_summary(result: ProbeResult) -> dict[str, Any]:
    return {"capability": result.capability, "onednn_bf16": result.onednn_bf16,
            "fp32_gflops": round(result.fp32_gflops, 2),
            "bf16_gflops": round(result.bf16_gflops, 2),
            "bf16_speedup": round(result.bf16_speedup, 3)}


def choose_precision(requested: str, accelerator: str, device: str = "cpu",
                     cache_dir: Path | None = None, probe: Any = None) -> PrecisionChoice:
    """Resolve ``train.precision``.

    Args:
        requested: ``train.precision`` (one of :data:`PRECISIONS`).
        accelerator: Lightning's accelerator, "cpu" or "gpu"/"cuda".
        device: the run's device ("cpu", "cuda:0", ...).
        cache_dir: where the CPU probe is cached (None: measured, not stored).
        probe: a function ``cache_dir -> ProbeResult`` (tests patch it); default
            :func:`cached_probe`.

    Raises:
        ConfigError: an unknown precision.
    """
    from tapkit.errors import ConfigError

    requested = str(requested)
    if requested not in PRECISIONS:
        raise ConfigError(f"train.precision={requested!r} is not a precision",
                          hint=f"choose one of {', '.join(PRECISIONS)}")
    if accelerator in ("gpu", "cuda") or device.startswith("cuda"):
        return _choose_cuda(requested, device)
    result = (probe or cached_probe)(cache_dir)
    summary = _probe_summary(result)
    fp32_note = (f"bf16 GEMM {result.bf16_gflops:.1f} GFLOP/s vs fp32 "
                 f"{result.fp32_gflops:.1f} on this CPU ({result.capability})")
    if requested == "auto":
        if result.onednn_bf16 and result.bf16_speedup >= BF16_FASTER:
            return PrecisionChoice(requested, "bf16-mixed",
                                   f"auto: native bf16 ({fp32_note})", summary)
        why = "no native bf16 (oneDNN)" if not result.onednn_bf16 else "bf16 is slower"
        return PrecisionChoice(requested, "32-true", f"auto: {why}; {fp32_note}", summary)
    if requested.startswith(("bf16", "16")) and result.bf16_speedup < 1.0 / SLOW_FACTOR:
        log.warning(
            "train.precision=%s: the probe measured bf16 matmuls %.0fx slower than fp32 on "
            "this CPU (%s); training will be that much slower (train.precision=auto picks "
            "32-true here)", requested, 1.0 / max(result.bf16_speedup, 1e-9), fp32_note,
        )
    return PrecisionChoice(requested, requested, f"explicit ({fp32_note})", summary)


def _choose_cuda(requested: str, device: str) -> PrecisionChoice:
    import torch

    index = int(device.split(":")[1]) if ":" in device else None
    try:
        supported = bool(torch.cuda.is_bf16_supported())
        name = torch.cuda.get_device_name(index)
    except (RuntimeError, AssertionError):  # no usable CUDA after all
        supported, name = False, "no CUDA device"
    if requested != "auto":
        if requested.startswith("bf16") and not supported:
            log.warning("train.precision=%s: %s has no native bf16; expect it to be slow or to "
                        "fail (train.precision=auto picks 32-true here)", requested, name)
        return PrecisionChoice(requested, requested, f"explicit ({name})",
                               {"gpu": name, "bf16_supported": supported})
    precision = "bf16-mixed" if supported else "32-true"
    why = "native bf16" if supported else "no native bf16"
    return PrecisionChoice(requested, precision, f"auto: {why} on {name}",
                           {"gpu": name, "bf16_supported": supported})
