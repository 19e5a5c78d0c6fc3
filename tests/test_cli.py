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
        # Without ground truth metrics.json still records the run (docs/formats.md): which
        # components ran and how long each stage took, but no metric group and no protocol.
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert not {"tools", "tissue", "all", "protocol", "counts"} & set(metrics)
        assert metrics["components"]["flow"]["name"] == "dis"
        assert metrics["components"]["tracker"]["name"] == "flow_chain"
        assert metrics["queries"] == 2 and {"load", "track", "total"} <= set(metrics["timing"])
        assert "no ground truth" in result.stdout

    def test_tapvid_strided_queries_are_scored_with_the_strided_rule(self, tmp_path):
        """data.query_mode=strided: every frame but each query's is scored, as the official
        compute_tapvid_metrics(..., query_mode='strided') does on the same arrays."""
        import pickle

        import cv2

        from tapkit.data.tapvid import read_tapvid
        from tapkit.eval import compute_tapvid_metrics
        from tapkit.eval.protocol import scale_to_scored_frame

        t_len, height, width = 8, 48, 64
        rng = np.random.default_rng(1)
        texture = cv2.GaussianBlur(rng.random((height, width + t_len, 3)).astype(np.float32),
                                   (0, 0), 1.5)
        texture = (255 * (texture - texture.min()) / np.ptp(texture)).astype(np.uint8)
        video = np.stack([texture[:, t_len - t : t_len - t + width] for t in range(t_len)])
        start = np.array([[12.0, 10.0], [20.0, 30.0], [30.0, 20.0], [40.0, 36.0]])
        xy = start[:, None] + np.stack([np.arange(t_len), np.zeros(t_len)], -1)  # 1 px/frame
        occluded = np.zeros((4, t_len), bool)
        occluded[0, :3] = True  # hidden at the start: its first query is at frame 4
        occluded[2, 5] = True
        path = tmp_path / "tiny_tapvid.pkl"
        path.write_bytes(pickle.dumps({"slide": {
            "video": video,
            "points": ((xy + 0.5) / [width, height]).astype(np.float32),
            "occluded": occluded,
        }}))
        run_dir = tmp_path / "run"
        result = tapkit("+method=flow_chain", "data=tapvid", f"data.path={path}",
                        "data.query_mode=strided", "data.query_stride=2", "output.overlay=false",
                        f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'cache'}")
        assert result.returncode == 0, result.stderr
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert metrics["protocol"]["name"] == "tapvid_strided"
        assert metrics["protocol"]["query_mode"] == "strided"
        assert metrics["protocol"]["requested"] == "tapvid_first"

        tracks = np.load(run_dir / "tracks.npz")
        truth = read_tapvid(path, query_mode="strided", query_stride=2).truth
        query_points = truth.queries.to_tyx()
        assert (query_points[:, 0] > 0).any()  # frames before a query exist to be scored
        np.testing.assert_allclose(tracks["query_points"], query_points, atol=1e-4)
        args = (
            query_points[None],
            truth.tracks.occluded[None],
            scale_to_scored_frame(truth.tracks.xy, (width, height))[None],
            tracks["occluded"][None],
            scale_to_scored_frame(tracks["tracks"], (width, height))[None],
        )
        official = compute_tapvid_metrics(*args, query_mode="strided")
        for name, value in official.items():
            assert metrics["all"][name] == pytest.approx(float(value[0]), abs=1e-12), name
        evaluated = len(query_points) * (t_len - 1)
        assert metrics["counts"]["all"]["evaluated"] == evaluated
        first = compute_tapvid_metrics(*args, query_mode="first")
        assert any(first[name][0] != official[name][0] for name in official)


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


# Missing weights, a full disk, devices, _target_, config errors, plugin failures ------------

TESTS_DIR = Path(__file__).resolve().parent

#: Runs the command line with a patch applied first: argv[1] is Python code run before main.
PATCHED_MAIN = (
    "import sys; exec(sys.argv[1]); from tapkit.__main__ import main; "
    "sys.exit(main(sys.argv[2:]))"
)


def tapkit_patched(patch: str, *args: str, env: dict | None = None, timeout: int = 300):
    full_env = dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", PYTHONUNBUFFERED="1")
    full_env.update(env or {})
    return subprocess.run([sys.executable, "-c", PATCHED_MAIN, patch, *args],
                          capture_output=True, text=True, env=full_env, timeout=timeout)


def _needs_raft():
    import importlib.util

    if importlib.util.find_spec("tapkit_raft") is None:
        pytest.skip("tapkit-raft is not installed")


class TestMissingWeights:
    def test_an_explicit_missing_checkpoint_is_one_error(self, tmp_path):
        _needs_raft()
        missing = "/nonexistent/weights/raft-things.pth"
        run_dir = tmp_path / "r"
        result = tapkit("+method=flow_chain", "flow=raft", f"flow.checkpoint={missing}",
                        *SMALL_DEMO, f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'c'}",
                        env={"TAPKIT_PLUGINS": "tapkit_raft.plugin"})
        assert_clean_error(result, missing, "download it from", "flow.checkpoint")
        assert "instead" not in result.stderr  # no substitution for a path the user gave
        assert not (run_dir / "tracks.npz").exists()

    def test_a_missing_auto_checkpoint_falls_back_with_the_hint(self, tmp_path):
        _needs_raft()
        run_dir = tmp_path / "r"
        result = tapkit("+method=flow_chain", "flow=raft", "output.overlay=false", *SMALL_DEMO,
                        f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'c'}",
                        env={"TAPKIT_PLUGINS": "tapkit_raft.plugin",
                             "TORCH_HOME": str(tmp_path / "torch")})
        assert result.returncode == 0, result.stderr
        cache_file = tmp_path / "torch" / "hub" / "checkpoints"
        assert "flow=raft: flow=raft" not in result.stderr
        assert "running flow=dis instead" in result.stderr
        assert f"put it at {cache_file}" in result.stderr and "download it from" in result.stderr
        flow = json.loads((run_dir / "metrics.json").read_text())["components"]["flow"]
        assert flow["name"] == "dis" and flow["checkpoint"] == "none"
        assert flow["requested"] == "raft" and str(cache_file) in flow["reason"]


class TestDiskFull:
    def test_a_full_disk_anywhere_in_the_run_is_one_error(self, tmp_path):
        """A library's own write (here the overlay video's) failing with ENOSPC."""
        patch = ("import errno, tapkit.viz\n"
                 "def write_overlay(path, *a, **k):\n"
                 "    raise OSError(errno.ENOSPC, 'No space left on device', str(path))\n"
                 "tapkit.viz.write_overlay = write_overlay")
        run_dir = tmp_path / "r"
        result = tapkit_patched(patch, "+method=flow_chain", *SMALL_DEMO,
                                f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'c'}")
        assert_clean_error(result, f"could not write {run_dir / 'overlay.mp4'}",
                           "the disk may be full", "free space")
        assert result.returncode == 2

    def test_hydras_config_save_is_atomic(self, tmp_path):
        """The first write of a run is Hydra's <run dir>/.hydra/config.yaml: a full disk there
        is the same clear error and leaves no empty config.yaml."""
        patch = ("import errno, os\n"
                 "def fsync(fd):\n"
                 "    raise OSError(errno.ENOSPC, 'No space left on device')\n"
                 "os.fsync = fsync")
        run_dir = tmp_path / "r"
        result = tapkit_patched(patch, "+method=flow_chain", *SMALL_DEMO,
                                f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'c'}")
        assert_clean_error(result, str(run_dir / ".hydra" / "config.yaml"),
                           "the disk may be full")
        assert list((run_dir / ".hydra").iterdir()) == []


class TestDevices:
    def test_an_unknown_device(self, tmp_path):
        assert_clean_error(tapkit("+method=flow_chain", "device=tpu", *SMALL_DEMO,
                                  f"hydra.run.dir={tmp_path / 'r'}",
                                  f"cache_dir={tmp_path / 'cache'}"),
                           "device=tpu is not a device", "device=auto")

    @pytest.mark.parametrize("trainer", ["gpu", "ddp"])
    def test_a_gpu_trainer_without_cuda_stops_before_preprocessing(self, tmp_path, trainer):
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has CUDA")
        cache = tmp_path / "cache"
        result = tapkit("+method=omnimotion", f"trainer={trainer}", "preset=test", *SMALL_DEMO,
                        f"hydra.run.dir={tmp_path / 'r'}", f"cache_dir={cache}")
        assert_clean_error(result, "accelerator=gpu", "CUDA is not available", "trainer=cpu")
        assert "MisconfigurationException" not in result.stderr
        assert not cache.exists()  # nothing read, generated or preprocessed


class TestCustomTargets:
    def test_a_target_outside_the_registry_is_refused(self, tmp_path):
        run_dir = tmp_path / "r"
        result = tapkit("+method=flow_chain", "+flow._target_=os.system", *SMALL_DEMO,
                        f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'c'}")
        assert_clean_error(result, "flow._target_ is set", "registered components")
        assert not (run_dir / "tracks.npz").exists()

    def test_allow_custom_targets_builds_the_users_class(self, tmp_path):
        run_dir = tmp_path / "r"
        result = tapkit("+method=flow_chain", "allow_custom_targets=true",
                        "+flow._target_=custom_components.ConstantFlow", "+flow.dx=2",
                        "output.overlay=false", *SMALL_DEMO, f"hydra.run.dir={run_dir}",
                        f"cache_dir={tmp_path / 'c'}", env={"PYTHONPATH": str(TESTS_DIR)})
        assert result.returncode == 0, result.stderr
        assert "building custom target custom_components.ConstantFlow" in result.stderr
        flow = json.loads((run_dir / "metrics.json").read_text())["components"]["flow"]
        assert flow == {"name": "constant", "dx": 2.0, "checkpoint": "none",
                        "target": "custom_components.ConstantFlow"}


class TestReporting:
    def test_an_unknown_option_exits_2_without_a_traceback(self, tmp_path):
        result = tapkit("+method=flow_chain", "no_such_option=1",
                        f"hydra.run.dir={tmp_path / 'r'}")
        assert_clean_error(result, "no_such_option")
        assert result.returncode == 2

    def test_a_plugin_that_fails_to_import_is_reported_once(self, tmp_path):
        result = tapkit("+method=flow_chain", "no_such_option=1",
                        f"hydra.run.dir={tmp_path / 'r'}",
                        env={"TAPKIT_PLUGINS": "tapkit_no_such_plugin"})
        assert result.stderr.count("failed to load") == 1, result.stderr
        assert "tapkit_no_such_plugin" in result.stderr


def test_user_error_turns_a_full_disk_into_a_data_error(tmp_path):
    import errno

    from tapkit.__main__ import user_error
    from tapkit.errors import DataError, TapkitError

    quota = user_error(OSError(errno.EDQUOT, "Disk quota exceeded", str(tmp_path / "x.npz")))
    assert isinstance(quota, DataError) and str(tmp_path / "x.npz") in quota.message
    assert "disk may be full" in quota.message
    nameless = user_error(OSError(errno.ENOSPC, "No space left on device"))
    assert isinstance(nameless, DataError) and "hydra.run.dir" in nameless.hint
    mine = TapkitError("x")
    assert user_error(mine) is mine
    assert user_error(OSError(errno.EACCES, "Permission denied")) is None  # not ours to hide
    assert user_error(ValueError("a bug")) is None
