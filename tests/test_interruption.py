"""kill -9 in the middle of training, rerun the same command: it resumes from the cache and
the last checkpoint, and the tracks equal an uninterrupted run's (same seed, CPU). Also: the
same seed and config give identical tracks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

STEPS = 60
ARGS = ["+method=omnimotion", "preset=test", "flow=dis", f"train.steps={STEPS}",
        "train.checkpoint_every=5", "output.overlay=false", "progress=false"]


def command(run_dir: Path, cache: Path) -> list[str]:
    return [sys.executable, "-m", "tapkit", *ARGS, f"hydra.run.dir={run_dir}",
            f"cache_dir={cache}"]


def env() -> dict:
    return dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", PYTHONUNBUFFERED="1")


def run(run_dir: Path, cache: Path) -> subprocess.CompletedProcess:
    result = subprocess.run(command(run_dir, cache), capture_output=True, text=True, env=env(),
                            timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def tracks(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "tracks.npz") as data:
        return {k: data[k] for k in data.files}


def test_kill_9_during_training_then_rerun_resumes_to_the_same_tracks(tmp_path):
    reference = tmp_path / "reference"
    run(reference, tmp_path / "cache-reference")

    run_dir, cache = tmp_path / "killed", tmp_path / "cache"
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    process = subprocess.Popen(command(run_dir, cache), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, env=env())
    deadline = time.monotonic() + 300
    while not checkpoint.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert process.poll() is None, "the run finished before it could be killed"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert checkpoint.exists() and not (run_dir / "tracks.npz").exists()

    rerun = run(run_dir, cache)
    assert "resuming from" in rerun.stderr
    resumed, expected = tracks(run_dir), tracks(reference)
    for key in expected:
        np.testing.assert_array_equal(resumed[key], expected[key], err_msg=key)


def test_same_seed_same_tracks(tmp_path):
    run(tmp_path / "a", tmp_path / "cache-a")
    run(tmp_path / "b", tmp_path / "cache-b")
    first, second = tracks(tmp_path / "a"), tracks(tmp_path / "b")
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
