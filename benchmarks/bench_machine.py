"""The machine's measured matmul rate, for reading every other benchmark in context.

Usage::

    python benchmarks/bench_machine.py                    # ~10 s on 2 CPU cores
    python benchmarks/bench_machine.py --quick --out /tmp/m.json   # 512^2, a second (tests)
    python benchmarks/bench_machine.py --size 4096 --repeats 9

What it measures: one square GEMM ``a @ b`` (2048 x 2048 by default, 2 n^3 FLOP) with torch,
median and minimum over ``--repeats`` calls after ``--warmup`` calls, as GFLOP/s:

- CPU: fp32 and bf16 (bf16 runs on AVX512_BF16 or AMX where the CPU has them, far slower
  emulation elsewhere: the JSON records the CPU flags), at ``torch.get_num_threads()``
  threads.
- CUDA, when available: fp32 with TF32 off (``torch.backends.cuda.matmul.allow_tf32 =
  False``, torch's default), fp32 with TF32 on (what ``train.tf32`` and the reference's
  torch 1.10 use), bf16 and fp16. Each call is synchronised.

The JSON (``--out``, default ``benchmarks/results/machine.json``) holds the machine
description, the load average before and after, and one entry per device and dtype.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # noqa: E402
    base_parser,
    load_average,
    load_report,
    machine_info,
    measure,
    print_header,
    table,
    write_json,
)


def gemm_rate(
    size: int, dtype_name: str, device: str, repeats: int, warmup: int, tf32: bool | None = None
) -> dict[str, Any]:
    """GFLOP/s of one ``size`` x ``size`` matmul in ``dtype_name`` on ``device``.

    Args:
        size: n of the n x n operands.
        dtype_name: "fp32", "bf16" or "fp16".
        device: "cpu" or "cuda".
        repeats: timed calls.
        warmup: untimed calls first.
        tf32: CUDA fp32 only: allow TF32 tensor cores (restored afterwards).

    Returns:
        gflops (from the median), gflops_best (from the minimum) and the timing.
    """
    import torch

    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[dtype_name]
    generator = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(size, size, generator=generator).to(device=device, dtype=dtype)
    b = torch.randn(size, size, generator=generator).to(device=device, dtype=dtype)
    out = torch.empty(size, size, device=device, dtype=dtype)
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    previous = torch.backends.cuda.matmul.allow_tf32
    if tf32 is not None:
        torch.backends.cuda.matmul.allow_tf32 = tf32
    try:
        timing = measure(lambda: torch.matmul(a, b, out=out), repeats, warmup, sync)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous
    flop = 2.0 * size**3
    return {
        "device": device,
        "dtype": dtype_name,
        "tf32": tf32,
        "size": size,
        "gflops": flop / timing.median / 1e9,
        "gflops_best": flop / timing.min / 1e9,
        "seconds": timing.as_dict(),
    }


def cases(cuda: bool) -> list[tuple[str, str, str, bool | None]]:
    """(name, device, dtype, tf32) of every measurement on this machine."""
    out: list[tuple[str, str, str, bool | None]] = [
        ("cpu_fp32", "cpu", "fp32", None),
        ("cpu_bf16", "cpu", "bf16", None),
    ]
    if cuda:
        out += [
            ("cuda_fp32", "cuda", "fp32", False),
            ("cuda_fp32_tf32", "cuda", "fp32", True),
            ("cuda_bf16", "cuda", "bf16", None),
            ("cuda_fp16", "cuda", "fp16", None),
        ]
    return out


def matmul_rates(
    size: int, repeats: int, warmup: int, cuda: bool | None = None
) -> dict[str, dict[str, Any]]:
    """Every case of :func:`cases`, by name (``cuda=None``: CUDA when available)."""
    import torch

    if cuda is None:
        cuda = torch.cuda.is_available()
    return {
        name: gemm_rate(size, dtype, device, repeats, warmup, tf32)
        for name, device, dtype, tf32 in cases(cuda)
    }


def main(argv: list[str] | None = None) -> int:
    parser = base_parser(__doc__.split("\n")[0], "machine.json")
    parser.add_argument("--size", type=int, default=None, help="n of the n x n GEMM (2048)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls (7)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls first")
    parser.add_argument("--no-cuda", action="store_true", help="CPU only, even with a GPU")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args(argv)
    size = args.size or (512 if args.quick else 2048)
    repeats = args.repeats or (3 if args.quick else 7)
    warmup = 1 if args.quick else args.warmup

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    before = load_average()
    rates = matmul_rates(size, repeats, warmup, cuda=None if not args.no_cuda else False)
    load = load_report(before, load_average())
    result = {
        "benchmark": "machine",
        "quick": args.quick,
        "machine": machine_info(),
        "load_average": load,
        "gemm": {"size": size, "repeats": repeats, "warmup": warmup},
        "torch_threads": torch.get_num_threads(),
        "matmul": rates,
    }
    write_json(args.out, result)
    print_header("matmul rate", result["machine"], load)
    rows = [
        [
            name,
            r["dtype"] + (" (TF32)" if r["tf32"] else ""),
            r["gflops"],
            r["gflops_best"],
            1e3 * r["seconds"]["median"],
        ]
        for name, r in rates.items()
    ]
    print(f"\n{size}x{size} GEMM, median of {repeats} after {warmup} warm-up")
    print(table(["case", "dtype", "GFLOP/s", "best GFLOP/s", "ms/call"], rows))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
