"""load_clip for every data option, the data configs, and the conf/data YAML files."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf

from tapkit.data import (
    DATA_CONFIGS,
    VideoDataConfig,
    data_config_from,
    load_clip,
    resolve_path,
    working_resolution,
)
from tapkit.errors import ConfigError, DataError

CONF_DATA = Path(__file__).resolve().parents[2] / "conf" / "data"


class TestLoadClip:
    def test_demo_uses_the_surgicalmotion_reader(self, tmp_path):
        cfg = {"kind": "demo", "num_frames": 5, "width": 64, "height": 48, "seed": 2}
        clip = load_clip(cfg, tmp_path / "cache")
        assert clip.frames.shape == (5, 48, 64, 3) and clip.masks.shape == (5, 48, 64)
        assert clip.truth is not None and clip.queries is clip.truth.queries
        assert clip.source.startswith("synthetic:")
        assert (tmp_path / "cache" / "demo" / "Anotation").is_dir()
        # The second call reads the cached scene.
        again = load_clip(cfg, tmp_path / "cache")
        np.testing.assert_array_equal(again.frames, clip.frames)

    def test_surgicalmotion_relative_root(self, tmp_path, helpers, monkeypatch):
        helpers.make_surgicalmotion(tmp_path / "ds")
        monkeypatch.chdir(tmp_path)
        clip = load_clip({"kind": "surgicalmotion", "root": "ds", "sequence": "seq01"}, "cache")
        assert clip.truth is not None and clip.source == str(tmp_path / "ds" / "data" / "seq01")

    def test_video_folder_with_grid_and_masks(self, tmp_path, helpers):
        helpers.write_frame_folder(tmp_path / "f", helpers.random_frames(4, 32, 48))
        masks = np.zeros((4, 32, 48), bool)
        masks[:, :, :24] = True
        helpers.write_masks(tmp_path / "m", masks)
        clip = load_clip(
            {
                "kind": "video",
                "path": str(tmp_path / "f"),
                "masks": str(tmp_path / "m"),
                "grid_step": 8,
            },
            tmp_path,
        )
        assert clip.name == "f" and clip.masks.shape == (4, 32, 48) and clip.truth is None
        np.testing.assert_array_equal(clip.queries.group == 1, clip.queries.xy[:, 0] < 24)

    def test_video_file_with_query_file(self, tmp_path):
        path = tmp_path / "clip.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (32, 24))
        for i in range(6):
            writer.write(np.full((24, 32, 3), 30 * i, np.uint8))
        writer.release()
        np.save(tmp_path / "q.npy", np.array([[0, 5, 6], [2, 10, 20]], np.float32))
        clip = load_clip(
            VideoDataConfig(path=str(path), queries=str(tmp_path / "q.npy"), stride=2), tmp_path
        )
        assert clip.name == "clip" and clip.num_frames == 3 and clip.fps == pytest.approx(5.0)
        assert clip.queries.xy.tolist() == [[6.0, 5.0], [20.0, 10.0]]
        np.save(tmp_path / "q.npy", np.array([[3, 5, 6]], np.float32))
        with pytest.raises(DataError, match="query 0 is at frame t=3, outside \\[0, 3\\)"):
            load_clip(
                VideoDataConfig(path=str(path), queries=str(tmp_path / "q.npy"), stride=2), tmp_path
            )

    def test_tapvid(self, tmp_path):
        rng = np.random.default_rng(0)
        entry = {
            "video": rng.integers(0, 256, (4, 8, 8, 3), dtype=np.uint8),
            "points": rng.uniform(0.1, 0.9, (2, 4, 2)),
            "occluded": np.zeros((2, 4), bool),
        }
        (tmp_path / "d.pkl").write_bytes(pickle.dumps({"v": entry}))
        clip = load_clip({"kind": "tapvid", "path": str(tmp_path / "d.pkl")}, tmp_path)
        assert clip.name == "v" and len(clip.truth.queries) == 2

    def test_sparse_real(self, real_data):
        clip = load_clip(
            {"kind": "sparse", "path": str(real_data / "horsejump-high"), "max_frames": 11},
            "/tmp",
        )
        assert clip.num_frames == 11 and clip.truth.labelled.any()

    def test_working_resolution(self, tmp_path, helpers):
        helpers.write_frame_folder(tmp_path / "f", helpers.random_frames(2, 40, 60))
        cfg = {"kind": "video", "path": str(tmp_path / "f"), "resolution": [30, -1]}
        clip = load_clip(cfg, tmp_path)
        res = working_resolution(cfg, clip)
        assert res.input_size == (60, 40) and res.work_size == (30, 20)


class TestDataConfig:
    def test_unknown_kind(self):
        with pytest.raises(ConfigError, match="data.kind is 'webcam'"):
            data_config_from({"kind": "webcam"})
        with pytest.raises(ConfigError, match="data.kind is None"):
            data_config_from({})

    def test_unknown_key_names_it(self):
        with pytest.raises(ConfigError, match="data.pth") as info:
            data_config_from({"kind": "video", "path": "x", "pth": "y"})
        assert "grid_step" in str(info.value)  # the hint lists the valid keys

    def test_required_field(self):
        with pytest.raises(ConfigError, match="data.path is required"):
            data_config_from({"kind": "video"})
        with pytest.raises(ConfigError, match="data.root is required"):
            load_clip(OmegaConf.create({"kind": "surgicalmotion", "root": "???"}), "/tmp")

    def test_wrong_type(self):
        with pytest.raises(ConfigError, match="grid_step"):
            data_config_from({"kind": "video", "path": "x", "grid_step": "wide"})

    def test_resolve_path_relative_to_cwd(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        assert resolve_path("a/b.mp4") == tmp_path / "a" / "b.mp4"
        assert resolve_path("~/x") == Path.home() / "x"


class TestYamlOptions:
    FILL = {"path": "x", "root": "x", "sequence": "x"}

    @pytest.mark.parametrize("name", ["demo", "surgicalmotion", "video", "tapvid", "davis_sparse"])
    def test_option_matches_its_dataclass(self, name):
        path = CONF_DATA / f"{name}.yaml"
        text = path.read_text()
        assert text.splitlines()[0] == "# @package data"
        assert "python -m tapkit" in text.split("\nkind:")[0]  # how to run it, up front
        node = OmegaConf.load(path)
        schema = DATA_CONFIGS[node.kind]
        assert set(node) == set(OmegaConf.structured(schema)), "YAML and dataclass out of sync"
        for key in self.FILL:
            if key in node.keys() and OmegaConf.is_missing(node, key):
                node[key] = self.FILL[key]
        assert isinstance(data_config_from(node), schema)

    def test_every_kind_has_an_option(self):
        kinds = {OmegaConf.load(p).kind for p in CONF_DATA.glob("*.yaml")}
        assert kinds == set(DATA_CONFIGS)

    def test_composes_as_hydra_group(self):
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(str(CONF_DATA.parent), version_base=None):
            cfg = compose(overrides=["+data=video", "data.path=clip.mp4"])
        assert cfg.data.kind == "video" and cfg.data.path == "clip.mp4"
        assert data_config_from(cfg.data).grid_step == 16


def test_resolve_path_under_hydra_uses_the_original_directory(tmp_path, monkeypatch):
    """With Hydra initialised (and its job dir as cwd), paths resolve from where the user
    started (hydra.runtime.cwd)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig

    started, job = tmp_path / "started", tmp_path / "job"
    started.mkdir()
    job.mkdir()
    with initialize_config_dir(str(CONF_DATA.parent), version_base=None):
        cfg = compose(overrides=["+data=demo"], return_hydra_config=True)
    cfg.hydra.runtime.cwd = str(started)
    HydraConfig.instance().set_config(cfg)
    try:
        monkeypatch.chdir(job)
        assert resolve_path("clip.mp4") == started / "clip.mp4"
    finally:
        HydraConfig.instance().cfg = None
    assert resolve_path("clip.mp4") == job / "clip.mp4"
