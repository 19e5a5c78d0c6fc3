"""The host (CPU) memory allocator: keep a training step's large buffers in the heap.

Why this exists: at the paper's sizes one training step allocates and frees hundreds of
activation and gradient buffers of 8-64 MiB (65,536 ray samples x 256 channels x 4 bytes is
64 MiB). glibc's malloc serves every request above its mmap threshold (adaptive, at most
32 MiB on 64-bit Linux) with a fresh ``mmap`` and returns it to the kernel on ``free``, so
every step touches that memory again page by page: measured on the 2-core CPU machine, a
third of the paper step was kernel time (98 million minor page faults over 12 steps) and the
step took 24-32 s; with the buffers kept in the heap, 15-17 s in the same sessions (the
allocator does not touch the arithmetic: same losses). The heap must not be trimmed either:
the paper step peaks at 13 GB and frees most of it at the end of the backward pass, so any
finite trim threshold hands gigabytes back to the kernel every step, to be faulted in again
by the next (a 1 GiB threshold still cost 0.8-1.1 million faults, 3.9-7.5 s of kernel time
and 2-5 s of wall time per paper step in two interleaved rounds; docs/results.md). The public
reference code pays the same cost (its step: 34 s on the same host, a third of it kernel
time). On a virtual
machine whose kernel reclaims idle pages (DAMON, as on the project's machines) some faults
come back, so the gain there varies with the host's memory pressure.

What :func:`tune_host_allocator` does, once per process, on Linux with glibc only:
``mallopt(M_MMAP_MAX, 0)`` (large requests come from the heap, whose freed chunks are reused)
and ``M_TRIM_THRESHOLD=-1`` / a 64 MiB ``M_TOP_PAD`` (the heap is never shrunk, so it is not
regrown every step; -1 is mallopt's documented "never trim"). The cost: memory freed in a run
is not handed back to the system until the process ends, so the resident size stays at its
peak, which a training loop reaches again every step anyway. ``train.host_allocator: system``
leaves malloc alone; so does an allocator preloaded by the user (jemalloc, tcmalloc, mimalloc
in ``LD_PRELOAD``) or glibc tunables set in ``GLIBC_TUNABLES``, which take precedence.
GPU memory is not affected (PyTorch's CUDA caching allocator already reuses blocks).
"""

from __future__ import annotations

import ctypes
import logging
import os
import platform
import sys

log = logging.getLogger(__name__)

#: The ``train.host_allocator`` modes.
MODES = ("tuned", "system")

# glibc's mallopt parameter numbers (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_MAX = -4

_TRIM_THRESHOLD = -1  # never trim (mallopt(3))
_TOP_PAD = 64 << 20
_PRELOADED = ("jemalloc", "tcmalloc", "mimalloc")

#: What the last call did (the record a run writes), ``None`` before the first call.
_state: str | None = None


def tune_host_allocator(mode: str = "tuned") -> str:
    """Apply ``mode`` to this process's malloc, once; returns what was done, in words.

    Args:
        mode: ``"tuned"`` (keep large buffers in the heap, where the platform allows it) or
            ``"system"`` (leave malloc as it is).

    Returns:
        A one-line description for the run's record, e.g. ``"glibc malloc tuned (...)"`` or
        ``"system (not glibc: ...)"``. Calling again returns the first call's result: the
        setting is process-wide and is not undone.

    Raises:
        ValueError: ``mode`` is not one of :data:`MODES`.
    """
    global _state
    if mode not in MODES:
        raise ValueError(f"train.host_allocator={mode!r} is not a mode: choose one of "
                         f"{', '.join(MODES)}")
    if _state is not None:
        return _state
    if mode == "system":
        _state = "system (train.host_allocator=system)"
        return _state
    reason = _why_not_tunable()
    if reason is not None:
        _state = f"system ({reason})"
        return _state
    libc = ctypes.CDLL(None)
    ok = (libc.mallopt(_M_MMAP_MAX, 0) == 1
          and libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
          and libc.mallopt(_M_TOP_PAD, _TOP_PAD) == 1)
    if not ok:  # mallopt returns 0 on a refused value: say so, never pretend
        _state = "system (glibc refused mallopt)"
        log.warning("host allocator: glibc refused mallopt; large buffers stay mmap-backed")
        return _state
    _state = ("glibc malloc tuned (large buffers from the heap: M_MMAP_MAX=0, "
              "M_TRIM_THRESHOLD=-1 (never trim), M_TOP_PAD=64 MiB)")
    log.info("host allocator: %s", _state)
    return _state


def _why_not_tunable() -> str | None:
    """Why malloc is left alone on this platform, or ``None`` when it can be tuned."""
    if not sys.platform.startswith("linux"):
        return f"not Linux: {sys.platform}"
    libc_name, _ = platform.libc_ver()
    if libc_name != "glibc":
        return f"not glibc: {libc_name or 'unknown libc'}"
    preload = os.environ.get("LD_PRELOAD", "")
    for name in _PRELOADED:
        if name in preload:
            return f"{name} preloaded"
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES sets malloc"
    return None
