"""tapkit.track / evaluate / load: the same run as the command line, from Python."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import tapkit
from tapkit.errors import ConfigError, DataError

FAST = ["preset=test", "output.overlay=false"]


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TAPKIT_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)


def _frames(t=6, h=64, w=80, seed=0):
    return (np.random.default_rng(seed).random((t, h, w, 3)) * 255).astype(np.uint8)


def test_import_tapkit_is_light():
    code = ("import sys, tapkit; heavy = [m for m in ('torch', 'lightning', 'hydra') "
            "if m in sys.modules]; print(heavy); assert not heavy")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert callable(tapkit.track) and callable(tapkit.load) and callable(tapkit.evaluate)


def test_track_the_demo_matches_its_run_dir_and_scores(tmp_path):
    result = tapkit.track(method="flow_chain", overrides=FAST, run_dir=tmp_path / "run")
    n = result.tracks.shape[0]
    assert result.tracks.shape == (n, 8, 2) and result.tracks.dtype == np.float32
    assert result.occluded.shape == (n, 8) and result.occluded.dtype == bool
    assert result.occlusion_score.shape == (n, 8)
    assert result.query_points.shape == (n, 3) and result.group.shape == (n,)
    assert result.components["tracker"]["name"] == "flow_chain"
    assert result.components["flow"]["name"] == "dis"
    assert result.info["method"] == "flow_chain"
    assert 0.0 <= result.metrics["all"]["average_jaccard"] <= 1.0
    # What the function returns is what the run dir holds.
    saved = np.load(tmp_path / "run" / "tracks.npz")
    np.testing.assert_array_equal(saved["tracks"], result.tracks)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["all"] == result.metrics["all"]
    from tapkit.data.export import read_tracks_csv

    from_csv, _ = read_tracks_csv(tmp_path / "run" / "tracks.csv")  # every run writes it
    np.testing.assert_allclose(from_csv.xy, result.tracks, atol=1e-4)
    again = tapkit.load(tmp_path / "run")
    np.testing.assert_array_equal(again.query_points, result.query_points)
    # evaluate() reproduces the run's own scores from the same ground truth ...
    from tapkit.api import compose_config
    from tapkit.data import load_clip

    cfg = compose_config("flow_chain", FAST)
    clip = load_clip(cfg.data, tmp_path / "cache")
    scores = tapkit.evaluate(again, clip)
    assert scores["all"]["average_jaccard"] == pytest.approx(result.metrics["all"]
                                                             ["average_jaccard"])
    # ... and tracks scored against themselves are perfect.
    assert tapkit.evaluate(again, result)["all"]["average_jaccard"] == pytest.approx(1.0)


def test_the_cli_and_the_api_write_the_same_tracks(tmp_path):
    from tests.test_cli import tapkit as cli

    done = cli("+method=flow_chain", *FAST, f"hydra.run.dir={tmp_path / 'cli'}",
               f"cache_dir={tmp_path / 'cache'}", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    result = tapkit.track(method="flow_chain", overrides=FAST, run_dir=tmp_path / "api")
    np.testing.assert_allclose(np.load(tmp_path / "cli" / "tracks.npz")["tracks"], result.tracks)


def test_an_array_with_tyx_queries(tmp_path):
    frames = _frames()
    queries = np.array([[0, 10, 20], [2, 30, 40]], dtype=np.float32)  # (t, y, x)
    result = tapkit.track(frames, queries=queries, method="flow_chain",
                          overrides=["output.overlay=false"], run_dir=tmp_path / "run")
    assert result.tracks.shape == (2, 6, 2)
    np.testing.assert_array_equal(result.query_points, queries)
    # At its own query frame a point is where it was asked for, in (x, y).
    np.testing.assert_allclose(result.tracks[0, 0], [20, 10], atol=1e-4)
    np.testing.assert_allclose(result.tracks[1, 2], [40, 30], atol=1e-4)
    assert result.metrics is None


def test_a_torch_tensor_with_a_grid_step_and_masks(tmp_path):
    torch = pytest.importorskip("torch")
    frames = _frames()
    masks = np.zeros((6, 64, 80), dtype=bool)
    masks[:, :, :40] = True
    result = tapkit.track(torch.from_numpy(frames), queries=16, masks=masks, method="flow_chain",
                          overrides=["output.overlay=false", "mask=files"],
                          run_dir=tmp_path / "run")
    assert result.tracks.shape[1] == 6
    assert np.all(result.query_points[:, 0] == 0)
    left = result.query_points[:, 2] < 40
    assert np.all(result.group[left] == 1) and np.all(result.group[~left] == 0)


def test_a_frame_folder_path(tmp_path):
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(_frames(t=5)):
        cv2.imwrite(str(folder / f"{i:05d}.png"), frame[..., ::-1])
    result = tapkit.track(folder, queries=np.array([[1, 20, 30]]), method="flow_chain",
                          overrides=["output.overlay=false"], run_dir=tmp_path / "run")
    assert result.tracks.shape == (1, 5, 2)
    assert result.info["sequence"] == "frames"


@pytest.mark.parametrize(
    ("kwargs", "error", "fragment"),
    [
        (dict(video="missing.mp4"), DataError, "missing.mp4"),
        (dict(video=np.zeros((4, 8, 8), np.uint8)), DataError, "[T, H, W, 3]"),
        (dict(video=np.zeros((4, 8, 8, 3), np.float32)), DataError, "uint8"),
        (dict(video=np.zeros((4, 8, 8, 3), np.uint8), queries=np.array([[9, 1, 1]])),
         DataError, "t=9"),
        (dict(overrides=["flow=nope"]), ConfigError, "flow/nope"),
        (dict(method="nope"), ConfigError, "method/nope"),
        (dict(masks="masks/"), ConfigError, "not a path"),
    ],
)
def test_bad_input_raises_the_clis_errors(tmp_path, kwargs, error, fragment):
    kwargs = {"method": "flow_chain", "run_dir": tmp_path / "run", **kwargs}
    with pytest.raises(error) as caught:
        tapkit.track(**kwargs)
    assert fragment in str(caught.value)


def test_load_a_missing_run_dir(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        tapkit.load(tmp_path / "nope")


@pytest.mark.slow
def test_surgmotion_on_the_demo_with_the_test_preset(tmp_path):
    seen: dict[str, list[tuple[int, int, float | None]]] = {}

    def progress(stage, done, total, eta):
        seen.setdefault(stage, []).append((done, total, eta))

    result = tapkit.track(method="surgmotion",
                          overrides=[*FAST, "flow=dis", "matcher=sift", "mask=files"],
                          run_dir=tmp_path / "run", progress=progress)
    # Every long stage reports, up to its total: preprocessing pairs, steps, query points.
    assert {"flow", "train", "track"} <= set(seen)
    assert seen["train"][-1][:2] == (20, 20)  # preset=test: 20 steps
    assert seen["track"][-1][:2] == (len(result.tracks),) * 2
    assert any(eta is not None for _, _, eta in seen["train"])
    assert result.components["tracker"]["name"] == "tto"
    assert result.info["method"] == "surgmotion"
    assert np.isfinite(result.tracks).all()
    assert 0.0 <= result.metrics["tools"]["average_jaccard"] <= 1.0


def test_composing_inside_an_initialised_hydra_keeps_the_callers(tmp_path):
    from hydra import compose, initialize_config_dir

    from tapkit.api import compose_config

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "app.yaml").write_text("x: 1\n")
    with initialize_config_dir(config_dir=str(tmp_path / "mine"), version_base="1.3"):
        assert compose_config("flow_chain", ["preset=test"]).tracker.name == "flow_chain"
        assert compose("app").x == 1  # the caller's Hydra is back
