"""SurgicalMotion writer: layout, pkl contents, atomicity, and the demo cache."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from tapkit.synthetic import SceneConfig, ensure_demo, generate_scene, write_surgicalmotion
from tapkit.synthetic import writer as writer_module

SMALL = dict(num_frames=6, width=96, height=80)


@pytest.fixture(scope="module")
def scene():
    return generate_scene(SceneConfig(seed=1, **SMALL))


@pytest.fixture(scope="module")
def written(scene, tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("surgicalmotion")
    return root, write_surgicalmotion(scene, root, write_flow=True)


def load_pkl(root: Path, name: str) -> dict:
    with open(root / "Anotation" / f"{name}.pkl", "rb") as f:
        return pickle.load(f)


class TestLayout:
    def test_folders_and_files(self, scene, written):
        root, seq = written
        assert seq == root / "data" / scene.name
        frames = sorted(p.name for p in (seq / "color").iterdir())
        masks = sorted(p.name for p in (seq / "mask").iterdir())
        assert frames == [f"{t:05d}.jpg" for t in range(6)]
        assert masks == [f"{t:05d}.png" for t in range(6)]
        assert (root / "Anotation" / f"{scene.name}.pkl").is_file()
        assert (root / "flow_gt" / scene.name / "forward.npz").is_file()

    def test_no_temporary_files_left(self, written):
        root, _ = written
        leftovers = [p for p in root.rglob("*") if p.name.startswith(".") or p.suffix == ".tmp"]
        assert leftovers == []

    def test_frames_are_high_quality_jpeg(self, scene, written):
        _, seq = written
        image = cv2.cvtColor(cv2.imread(str(seq / "color" / "00003.jpg")), cv2.COLOR_BGR2RGB)
        assert image.shape == scene.frames[3].shape
        assert np.abs(image.astype(float) - scene.frames[3]).mean() < 4.0

    def test_masks_are_0_or_255(self, scene, written):
        _, seq = written
        for t in range(scene.num_frames):
            mask = cv2.imread(str(seq / "mask" / f"{t:05d}.png"), cv2.IMREAD_UNCHANGED)
            assert mask.dtype == np.uint8 and mask.ndim == 2
            assert set(np.unique(mask)) <= {0, 255}
            np.testing.assert_array_equal(mask == 255, scene.tool_masks[t])

    def test_manifest(self, scene, written):
        _, seq = written
        info = json.loads((seq / "synthetic.json").read_text())
        assert info["config_hash"] == writer_module.config_hash(scene.config)
        assert info["num_frames"] == 6 and info["name"] == scene.name


class TestAnnotation:
    def test_keys_shapes_dtypes(self, scene, written):
        root, _ = written
        ann = load_pkl(root, scene.name)
        assert set(ann) == {"video", "tools", "tissue"}
        t, h, w = 6, 80, 96
        assert ann["video"].shape == (1, t, h, w, 3) and ann["video"].dtype == np.uint8
        for group, n in (("tools", 10), ("tissue", 15)):
            part = ann[group]
            assert set(part) == {"query_points", "target_points", "occluded", "trackgroup"}
            assert part["query_points"].shape == (1, n, 3)
            assert part["target_points"].shape == (1, n, t, 2)
            assert part["occluded"].shape == (1, n, t) and part["occluded"].dtype == bool
            assert part["trackgroup"].shape == (1, n)
            assert np.issubdtype(part["trackgroup"].dtype, np.integer)
            assert np.issubdtype(part["query_points"].dtype, np.floating)

    def test_values_match_scene(self, scene, written):
        root, _ = written
        ann = load_pkl(root, scene.name)
        tools, tissue = scene.group == 1, scene.group == 0
        np.testing.assert_array_equal(ann["video"][0], scene.frames)
        np.testing.assert_array_equal(ann["tools"]["occluded"][0], scene.occluded[tools])
        np.testing.assert_array_equal(ann["tissue"]["query_points"][0], scene.query_points[tissue])
        visible = scene.in_view[tissue]
        np.testing.assert_array_equal(
            ann["tissue"]["target_points"][0][visible], scene.points_xy[tissue][visible]
        )

    def test_out_of_view_is_minus_one(self, scene, written):
        root, _ = written
        ann = load_pkl(root, scene.name)
        for group, select in (("tools", scene.group == 1), ("tissue", scene.group == 0)):
            xy = ann[group]["target_points"][0]
            out = ~scene.in_view[select]
            assert (xy[out] == -1).all()
            assert ann[group]["occluded"][0][out].all()
            assert (xy[~out] >= -0.5).all()
        assert (~scene.in_view[scene.group == 1]).any()  # the check above was not vacuous

    def test_query_is_first_visible_frame(self, scene, written):
        root, _ = written
        ann = load_pkl(root, scene.name)
        part = ann["tools"]
        for n in range(part["query_points"].shape[1]):
            t, y, x = part["query_points"][0, n]
            assert not part["occluded"][0, n, int(t)]
            np.testing.assert_allclose(part["target_points"][0, n, int(t)], (x, y))

    def test_pickle_protocol_4(self, scene, written):
        root, _ = written
        data = (root / "Anotation" / f"{scene.name}.pkl").read_bytes()
        assert data[:2] == b"\x80\x04"

    def test_flows_npz(self, scene, written):
        root, _ = written
        with np.load(root / "flow_gt" / scene.name / "forward.npz") as npz:
            flow, valid = npz["flow"], npz["valid"]
        assert flow.shape == (5, 80, 96, 2) and flow.dtype == np.float32
        assert valid.shape == (5, 80, 96) and valid.dtype == bool
        np.testing.assert_array_equal(flow[2], scene.flow(2, 3)[0])


class TestAtomicity:
    def test_failed_replace_leaves_old_file_and_no_temp(self, tmp_path, monkeypatch):
        target = tmp_path / "a.bin"
        target.write_bytes(b"old")

        def broken_replace(src, dst):
            raise OSError("disk full")

        # The writer writes through tapkit.data.atomic (a failure there is a DataError).
        import tapkit.data.atomic as atomic_module
        from tapkit.errors import DataError

        monkeypatch.setattr(atomic_module.os, "replace", broken_replace)
        with pytest.raises(DataError, match="disk full"):
            writer_module.atomic_write_bytes(target, b"new")
        assert target.read_bytes() == b"old"
        assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]

    def test_rewrite_shorter_sequence_removes_stale_frames(self, tmp_path):
        long = generate_scene(SceneConfig(seed=2, **SMALL))
        seq = write_surgicalmotion(long, tmp_path)
        short = generate_scene(SceneConfig(seed=2, num_frames=3, width=96, height=80))
        assert write_surgicalmotion(short, tmp_path) == seq
        assert len(list((seq / "color").iterdir())) == 3
        assert len(list((seq / "mask").iterdir())) == 3


class TestEnsureDemo:
    def test_writes_once_then_reuses(self, tmp_path):
        cfg = SceneConfig(seed=3, **SMALL)
        seq = ensure_demo(tmp_path, cfg)
        assert (seq / "color" / "00005.jpg").is_file()
        stamp = os.stat(seq / "synthetic.json").st_mtime_ns
        pkl_stamp = os.stat(tmp_path / "Anotation" / f"{cfg.name}.pkl").st_mtime_ns
        assert ensure_demo(tmp_path, cfg) == seq
        assert os.stat(seq / "synthetic.json").st_mtime_ns == stamp
        assert os.stat(tmp_path / "Anotation" / f"{cfg.name}.pkl").st_mtime_ns == pkl_stamp

    def test_changed_config_regenerates(self, tmp_path):
        cfg = SceneConfig(seed=3, **SMALL)
        seq = ensure_demo(tmp_path, cfg)
        first = cv2.imread(str(seq / "color" / "00000.jpg"))
        changed = SceneConfig(seed=3, noise=0.0, **SMALL)  # same name, other content
        assert ensure_demo(tmp_path, changed) == seq
        info = json.loads((seq / "synthetic.json").read_text())
        assert info["config_hash"] == writer_module.config_hash(changed)
        assert not np.array_equal(cv2.imread(str(seq / "color" / "00000.jpg")), first)

    def test_crossing_knob_keeps_the_cache_key_of_scenes_without_it(self):
        """Adding ``instrument_crossing`` left easy / medium scenes as they were, so their cache
        key is the one computed before the knob existed; 'hard' (crossing on) gets a new one."""
        import dataclasses
        import hashlib

        def key_without_the_knob(cfg: SceneConfig) -> str:
            config = dataclasses.asdict(cfg)
            del config["instrument_crossing"]
            payload = json.dumps(
                {"config": config, "version": writer_module.GENERATOR_VERSION}, sort_keys=True
            )
            return hashlib.sha256(payload.encode()).hexdigest()[:16]

        from tapkit.synthetic import difficulty_preset

        for level in ("easy", "medium"):
            cfg = difficulty_preset(level, seed=0)
            assert writer_module.config_hash(cfg) == key_without_the_knob(cfg)
        hard = difficulty_preset("hard", seed=0)
        assert writer_module.config_hash(hard) != key_without_the_knob(hard)
        one_tool = difficulty_preset("hard", seed=0, num_instruments=1)  # nothing to cross
        assert writer_module.config_hash(one_tool) == key_without_the_knob(one_tool)

    def test_incomplete_sequence_regenerates(self, tmp_path):
        cfg = SceneConfig(seed=3, **SMALL)
        seq = ensure_demo(tmp_path, cfg)
        (tmp_path / "Anotation" / f"{cfg.name}.pkl").unlink()
        ensure_demo(tmp_path, cfg)
        assert (tmp_path / "Anotation" / f"{cfg.name}.pkl").is_file()
        assert seq.is_dir()

    def test_default_config(self, tmp_path, monkeypatch):
        calls = []
        monkeypatch.setattr(
            writer_module,
            "generate_scene",
            lambda cfg: calls.append(cfg) or generate_scene(SceneConfig(seed=0, **SMALL)),
        )
        ensure_demo(tmp_path)
        assert calls == [SceneConfig()]
