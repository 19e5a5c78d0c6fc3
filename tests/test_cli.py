"""The command line as a user meets it: the run contract, and one clear error for bad input
(non-zero exit, no traceback)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SMALL_DEMO = ["data.num_frames=8", "data.width=96", "data.height=80"]


def tapkit(*args: str, cwd: Path | None = None, env: dict | None = None, timeout: int = 300):
    full_env = dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", PYTHONUNBUFFERED="1")
    full_env.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "tapkit", *args], capture_output=True, text=True,
        cwd=cwd, env=full_env, timeout=timeout,
    )


def assert_clean_error(result, *fragments: str) -> None:
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert "Traceback" not in output, output
    for fragment in fragments:
        assert fragment in output, output


class TestRunContract:
    def test_flow_chain_on_the_demo_writes_the_three_outputs(self, tmp_path):
        run_dir = tmp_path / "run"
        result = tapkit("+method=flow_chain", *SMALL_DEMO, f"hydra.run.dir={run_dir}",
                        f"cache_dir={tmp_path / 'cache'}")
        assert result.returncode == 0, result.stderr
        tracks = np.load(run_dir / "tracks.npz")
        n = tracks["tracks"].shape[0]
        assert tracks["tracks"].shape == (n, 8, 2) and tracks["tracks"].dtype == np.float32
        assert tracks["occluded"].shape == (n, 8) and tracks["occluded"].dtype == bool
        assert tracks["occlusion_score"].shape == (n, 8)
        assert tracks["query_points"].shape == (n, 3)
        assert set(np.unique(tracks["group"])) <= {0, 1}
        metrics = json.loads((run_dir / "metrics.json").read_text())
        for group in ("tools", "tissue", "all"):
            assert 0.0 <= metrics[group]["average_jaccard"] <= 1.0
        assert metrics["protocol"]["name"] == "tapvid_first"
        assert metrics["components"]["flow"]["name"] == "dis"
        assert {"load", "track", "total"} <= set(metrics["timing"])
        assert (run_dir / "overlay.mp4").stat().st_size > 0
        assert "AJ" in result.stdout and "tools" in result.stdout

    def test_a_frame_folder_with_a_query_file(self, tmp_path):
        import cv2

        frames = tmp_path / "frames"
        frames.mkdir()
        rng = np.random.default_rng(0)
        texture = cv2.GaussianBlur(rng.random((90, 120, 3)).astype(np.float32), (0, 0), 2)
        texture = (255 * (texture - texture.min()) / np.ptp(texture)).astype(np.uint8)
        for t in range(5):
            cv2.imwrite(str(frames / f"{t:03d}.png"), np.roll(texture, 2 * t, axis=1)[10:70, 10:100])
        queries = tmp_path / "queries.npy"
        np.save(queries, np.array([[0, 30.0, 40.0], [2, 20.0, 50.0]], np.float32))
        run_dir = tmp_path / "run"
        result = tapkit("+method=flow_chain", "data=video", f"data.path={frames}",
                        f"data.queries={queries}", f"hydra.run.dir={run_dir}")
        assert result.returncode == 0, result.stderr
        tracks = np.load(run_dir / "tracks.npz")
        assert tracks["tracks"].shape == (2, 5, 2)
        # The texture moves 2 px right per frame.
        np.testing.assert_allclose(tracks["tracks"][0, :, 0], 40 + 2 * np.arange(5), atol=0.6)
        assert not (run_dir / "metrics.json").exists() or "tools" not in json.loads(
            (run_dir / "metrics.json").read_text())


class TestCleanErrors:
    def test_no_method(self):
        assert_clean_error(tapkit(), "no method chosen", "+method=")

    def test_missing_video_path(self, tmp_path):
        missing = tmp_path / "nowhere.mp4"
        assert_clean_error(tapkit("+method=flow_chain", "data=video", f"data.path={missing}",
                                  f"hydra.run.dir={tmp_path / 'r'}"), str(missing))

    def test_unknown_component(self, tmp_path):
        assert_clean_error(tapkit("+method=flow_chain", "flow=nope",
                                  f"hydra.run.dir={tmp_path / 'r'}"), "dis")

    def test_cuda_asked_for_but_absent(self, tmp_path):
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has CUDA")
        assert_clean_error(tapkit("+method=flow_chain", "device=cuda", *SMALL_DEMO,
                                  f"hydra.run.dir={tmp_path / 'r'}",
                                  f"cache_dir={tmp_path / 'cache'}"), "CUDA")

    def test_debug_flag_shows_the_traceback(self, tmp_path):
        result = tapkit("+method=flow_chain", "data=video", f"data.path={tmp_path / 'x.mp4'}",
                        f"hydra.run.dir={tmp_path / 'r'}", env={"TAPKIT_DEBUG": "1"})
        assert result.returncode != 0 and "Traceback" in result.stderr

    def test_plugins_listing(self):
        result = tapkit("plugins")
        assert result.returncode == 0 and "flow: dis" in result.stdout


def test_dense_grid_and_contact_sheet_outputs(tmp_path):
    run_dir = tmp_path / "run"
    result = tapkit("+method=flow_chain", *SMALL_DEMO, "output.dense_grid=16",
                    "output.contact_sheet=true", "output.overlay=false",
                    f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'cache'}")
    assert result.returncode == 0, result.stderr
    from tapkit.data.queries import grid_queries

    dense = np.load(run_dir / "dense_tracks.npz")
    grid = grid_queries((96, 80), step=16, t=0)
    assert dense["tracks"].shape == (len(grid), 8, 2)
    np.testing.assert_allclose(dense["query_points"], grid.to_tyx())
    np.testing.assert_allclose(dense["tracks"][:, 0], grid.xy, atol=1e-4)
    sparse = np.load(run_dir / "tracks.npz")
    assert sparse["tracks"].shape[0] == sparse["query_points"].shape[0] == 25
    assert (run_dir / "sheet.png").stat().st_size > 0
    assert not (run_dir / "overlay.mp4").exists()
