"""SIGTERM and SIGINT during training: a checkpoint, "interrupted at step N of M; rerun the same
command to resume", exit 143 / 130, and no tracks or metrics; the rerun resumes and finishes
(issue 14). Real signals to a real run."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

STEPS = 30
ARGS = ["+method=omnimotion", "preset=test", "flow=dis", f"train.steps={STEPS}",
        "train.checkpoint_every=4", "output.overlay=false", "progress=false"]


def _command(run_dir: Path, cache: Path) -> list[str]:
    return [sys.executable, "-m", "tapkit", *ARGS, f"hydra.run.dir={run_dir}",
            f"cache_dir={cache}"]


def _env() -> dict:
    return dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", PYTHONUNBUFFERED="1")


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_during_training_checkpoints_and_writes_no_result(tmp_path, signum, status):
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    process = subprocess.Popen(_command(run_dir, cache), stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, env=_env())
    deadline = time.monotonic() + 400
    while not checkpoint.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert process.poll() is None, "the run finished before it could be interrupted"
    os.kill(process.pid, signum)
    output, _ = process.communicate(timeout=300)
    assert process.returncode == status, output[-3000:]
    found = re.search(rf"interrupted at step (\d+) of {STEPS} .*rerun the same command to "
                      "resume", output)
    assert found, output[-3000:]
    assert 0 < int(found.group(1)) < STEPS
    assert "Traceback" not in output, output[-3000:]
    assert checkpoint.exists()
    assert not (run_dir / "tracks.npz").exists() and not (run_dir / "metrics.json").exists()
    assert "stage inference" not in output

    import torch

    saved = torch.load(checkpoint, map_location="cpu", weights_only=True)
    assert saved["global_step"] == int(found.group(1))  # the step it stopped at, not before

    if signum == signal.SIGTERM:  # the rerun resumes from there and finishes
        rerun = subprocess.run(_command(run_dir, cache), capture_output=True, text=True,
                               env=_env(), timeout=600)
        assert rerun.returncode == 0, rerun.stderr[-3000:]
        assert "resuming from" in rerun.stdout + rerun.stderr
        assert (run_dir / "tracks.npz").exists() and (run_dir / "metrics.json").exists()
