"""A preprocessing process killed with SIGKILL mid-flow resumes without recomputing a pair.

The in-process interrupt tests (test_cache.py) raise an exception; here a real child process
running DIS is killed by the kernel, with no ``finally`` or ``except`` getting a chance to run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tapkit.builtin.config import DISConfig
from tapkit.builtin.flow_opencv import DISFlow
from tapkit.preprocess import PreprocessConfig, preprocess
from tapkit.preprocess.pairs import flow_schedule
from tapkit.types import Clip

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

OPTIONS = {"batch_pairs": 2}  # one unordered pair (two files) per supervisor call
#: The child sleeps this long after writing each pair file, so that the test can kill it
#: between files; the sleep changes no stored value.
SLEEP_PER_FILE_S = 0.05
#: Kill once this many direct-flow files exist and the count is odd: one pair then has only
#: one of its two directions on disk, the hardest case for resuming.
KILL_AFTER_FILES = 11

CHILD = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path

    import numpy as np

    from tapkit.builtin.config import DISConfig
    from tapkit.builtin.flow_opencv import DISFlow
    from tapkit.preprocess import PreprocessConfig, preprocess
    from tapkit.preprocess import cache
    from tapkit.types import Clip

    frames_path, cache_root, options, sleep_s = sys.argv[1:5]
    write_direct = cache.FlowCache.write_direct

    def slow_write_direct(self, i, j, pair):
        write_direct(self, i, j, pair)
        time.sleep(float(sleep_s))

    cache.FlowCache.write_direct = slow_write_direct
    clip = Clip(name="killed", frames=np.load(frames_path))
    config = PreprocessConfig(**json.loads(options))
    preprocess(clip, DISFlow(DISConfig()), None, None, config, Path(cache_root), progress=False)
    """
)


def direct_files(root: Path) -> list[Path]:
    return sorted(root.glob("*/flow-*/direct/*.npz"))


def identity(path: Path) -> tuple[int, int, int]:
    stat = path.stat()
    return stat.st_ino, stat.st_mtime_ns, stat.st_size


def kill_partway(frames_path: Path, cache_root: Path, timeout_s: float = 60.0) -> None:
    repo = Path(__file__).resolve().parents[2]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(repo), os.environ.get("PYTHONPATH", "")]),
    }
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            CHILD,
            str(frames_path),
            str(cache_root),
            json.dumps(OPTIONS),
            str(SLEEP_PER_FILE_S),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            count = len(direct_files(cache_root))
            if count >= KILL_AFTER_FILES and count % 2 == 1:
                child.send_signal(signal.SIGKILL)
                break
            if child.poll() is not None:
                _, err = child.communicate()
                pytest.fail(f"the child ended (rc {child.returncode}) before the kill:\n{err}")
            if time.monotonic() > deadline:
                pytest.fail(f"no {KILL_AFTER_FILES} pair files after {timeout_s} s")
            time.sleep(0.005)
    finally:
        if child.poll() is None:
            child.kill()
        child.communicate()
    assert child.returncode == -signal.SIGKILL


def stored_arrays(flow_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    """Every array of a flow folder (npz members and .npy), by relative path."""
    arrays = {}
    for path in sorted(flow_dir.rglob("*.np[yz]")):
        name = str(path.relative_to(flow_dir))
        if path.suffix == ".npy":
            arrays[name] = {"": np.load(path)}
        else:
            with np.load(path) as data:
                arrays[name] = {key: data[key] for key in data.files}
    return arrays


def test_sigkilled_run_resumes_and_matches_an_uninterrupted_one(frames, tmp_path):
    frames_path = tmp_path / "frames.npy"
    np.save(frames_path, frames)
    config = PreprocessConfig(**OPTIONS)
    total = flow_schedule(len(frames), config).flow_calls  # 56 ordered pairs (8 frames)

    kill_partway(frames_path, tmp_path / "killed")
    survivors = {path: identity(path) for path in direct_files(tmp_path / "killed")}
    assert KILL_AFTER_FILES <= len(survivors) < total
    assert len(survivors) % 2 == 1  # one pair was cut between its two directions
    (flow_dir,) = (tmp_path / "killed").glob("*/flow-*")
    assert not (flow_dir / "counts.npz").exists()  # killed before the later stages
    assert json.loads((flow_dir / "manifest.json").read_text())["complete"] is False

    clip = Clip(name="killed", frames=frames)
    resumed = preprocess(
        clip, DISFlow(DISConfig()), None, None, config, tmp_path / "killed", progress=False
    )
    assert resumed.cache_dir == flow_dir
    assert resumed.computed["flow_pairs"] == total - len(survivors)
    # No finished pair was computed again: each file is the one the killed run wrote.
    assert {path: identity(path) for path in survivors} == survivors
    assert len(direct_files(tmp_path / "killed")) == total
    assert not list(flow_dir.rglob("*.tmp"))  # the kill fell between files

    fresh = preprocess(
        clip, DISFlow(DISConfig()), None, None, config, tmp_path / "fresh", progress=False
    )
    assert fresh.cache_dir.name == resumed.cache_dir.name  # the same key
    got, expected = stored_arrays(resumed.cache_dir), stored_arrays(fresh.cache_dir)
    assert got.keys() == expected.keys()
    for name, members in expected.items():
        assert got[name].keys() == members.keys(), name
        for key, array in members.items():
            assert got[name][key].dtype == array.dtype, (name, key)
            assert np.array_equal(got[name][key], array), (name, key)
