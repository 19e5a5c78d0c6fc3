"""Time the public SurgMotion code's training step: run by ``bench_reference.py`` with the
reference's Python, inside a prepared copy of its checkout (``reference_seq.prepare_checkout``).

It builds the data loader and trainer the way the reference's ``train.py`` does (its own
config parser on ``configs/default.txt``: 8 pairs x 256 points x 32 samples, its networks,
count-map sampling) and runs ``W + N`` iterations of ``train.py``'s loop body, timing
``trainer.train_one_step(step, batch)`` alone. Differences from ``train.py``, none of which
changes what a step computes:

* ``trainer.log(writer, step)`` is not called (it prints and writes scalars every 100 steps,
  renders images every 500, saves checkpoints and videos every 20k); no SummaryWriter;
* the DataLoader has 0 workers (``train.py``: 4), so loading is timed apart from the step and
  does not compete with it for the cores;
* the working directory is a fresh temporary folder, so no error-map cache or checkpoint of
  an earlier run is picked up (as at the start of a real run).

Prints one JSON line on stdout (progress on stderr): the step seconds, the user and system
CPU seconds and minor page faults of each timed step, and the 2048^2 fp32 GEMM rate measured
in the same process just before.

Usage (from the prepared checkout)::

    python reference_driver.py --data SEQ --tapkit-root ROOT [--steps 4] [--warmup 3] [--threads 2]
        [--allocator system|tuned]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, help="the synthetic sequence folder")
    parser.add_argument("--steps", type=int, default=4, help="timed steps")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--allocator", choices=("system", "tuned"), default="system",
                        help="tuned: tapkit's host allocator setting (tapkit.engine.allocator)")
    parser.add_argument("--tapkit-root", required=True,
                        help="tapkit's checkout: its allocator setting and GEMM timer")
    args = parser.parse_args()
    # Appended, not prepended: the reference's own modules (config, train, ...) come first.
    sys.path.append(str(Path(args.tapkit_root) / "benchmarks"))

    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[name] = str(args.threads)
    allocator = "system (as the reference ships)"
    if args.allocator == "tuned":
        sys.path.append(str(args.tapkit_root))
        from tapkit.engine.allocator import tune_host_allocator  # stdlib-only module

        allocator = tune_host_allocator("tuned")

    import torch

    torch.set_num_threads(args.threads)
    checkout = Path(__file__).resolve().parent
    data = Path(args.data).resolve()
    sys.path.insert(0, str(checkout))
    scratch = tempfile.mkdtemp(prefix="tapkit_reference_")
    os.chdir(scratch)
    try:
        sys.argv = ["train.py", "--config", str(checkout / "configs" / "default.txt"),
                    "--data_dir", str(data)]
        import train as reference_train  # seeds torch as train.py does
        from config import config_parser
        from loaders.create_training_dataset import get_training_dataset
        from trainer import BaseTrainer

        config = config_parser()
        generator = torch.Generator()
        generator.manual_seed(config.loader_seed)
        dataset, sampler = get_training_dataset(config, max_interval=config.start_interval)
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=config.num_pairs, worker_init_fn=reference_train.seed_worker,
            generator=generator, num_workers=0, sampler=sampler,
            shuffle=sampler is None, pin_memory=False)
        with contextlib.redirect_stdout(sys.stderr):  # it prints "No ckpts found ..."
            trainer = BaseTrainer(config)
        from bench_machine import gemm_rate  # stdlib + torch, like this driver

        gemm = gemm_rate(2048, "fp32", "cpu", repeats=5, warmup=2)["gflops"]
        batches = iter(loader)
        step = trainer.step + 1
        steps, loads, user, system, faults = [], [], [], [], []
        for k in range(args.warmup + args.steps):
            started = time.perf_counter()
            batch = next(batches)
            loaded = time.perf_counter()
            before = resource.getrusage(resource.RUSAGE_SELF)
            trainer.train_one_step(step, batch)
            done = time.perf_counter()
            after = resource.getrusage(resource.RUSAGE_SELF)
            step += 1
            dataset.set_max_interval(config.start_interval + step // 2000)
            timed = k >= args.warmup
            if timed:
                steps.append(done - loaded)
                loads.append(loaded - started)
                user.append(after.ru_utime - before.ru_utime)
                system.append(after.ru_stime - before.ru_stime)
                faults.append(after.ru_minflt - before.ru_minflt)
            print(f"# step {step - 1} ({'timed' if timed else 'warm-up'}): load "
                  f"{loaded - started:.3f} s, step {done - loaded:.3f} s", file=sys.stderr,
                  flush=True)
        result = {
            "torch": torch.__version__, "threads": args.threads, "allocator": allocator,
            "seconds": steps, "median": statistics.median(steps), "min": min(steps),
            "warmup": args.warmup, "load_seconds": loads, "user_seconds": user,
            "system_seconds": system, "minor_faults": faults, "gemm_gflops_fp32": gemm,
            "sizes": {"pairs": config.num_pairs, "points": config.num_pts,
                      "samples": config.num_samples_ray, "affine": bool(config.use_affine),
                      "frames": trainer.num_imgs, "height": trainer.h, "width": trainer.w},
        }
    finally:
        os.chdir(checkout)
        shutil.rmtree(scratch, ignore_errors=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
