"""kill -9 in the middle of training, rerun the same command: it resumes from the cache and
the last checkpoint, and the tracks equal an uninterrupted run's (same seed, CPU). Also: the
same seed and config give identical tracks, for omnimotion and for surgmotion with its tool
terms."""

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


#: SurgMotion with every tool term on (mask, K-means ARAP, layers, long-term matches): the
#: mask loss's distance field is what once made two runs of one seed part (issue 14).
SURGMOTION = ["+method=surgmotion", "preset=test", "flow=dis", "matcher=sift", "mask=files",
              f"train.steps={STEPS}", "output.overlay=false", "progress=false"]


def command(run_dir: Path, cache: Path, args: list[str] = ARGS) -> list[str]:
    return [sys.executable, "-m", "tapkit", *args, f"hydra.run.dir={run_dir}",
            f"cache_dir={cache}"]


def env() -> dict:
    return dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", PYTHONUNBUFFERED="1")


def run(run_dir: Path, cache: Path, args: list[str] = ARGS) -> subprocess.CompletedProcess:
    result = subprocess.run(command(run_dir, cache, args), capture_output=True, text=True,
                            env=env(), timeout=600)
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


def test_same_seed_same_tracks_for_surgmotion(tmp_path):
    # Three processes: the distance field's last bit used to differ in about one process in
    # three, so two runs alone would often have agreed by chance.
    runs = [tmp_path / name for name in "abc"]
    for run_dir in runs:
        run(run_dir, tmp_path / f"cache-{run_dir.name}", SURGMOTION)
    first = tracks(runs[0])
    for other in runs[1:]:
        for key, value in tracks(other).items():
            np.testing.assert_array_equal(first[key], value, err_msg=f"{other.name}: {key}")
