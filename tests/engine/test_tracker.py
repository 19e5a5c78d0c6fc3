"""The TTO tracker end to end on a tiny synthetic clip: tracks, checkpoints, logs, resume
(tapkit.trackers.tto, tapkit.engine.fit, tapkit.engine.checkpoint)."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
from omegaconf import OmegaConf

from tapkit.engine.checkpoint import find_resume_checkpoint
from tapkit.engine.config import TrainConfig
from tapkit.engine.fit import trainer_options
from tapkit.errors import ConfigError
from tapkit.trackers.tto import TTOTracker
from tapkit.types import Queries


class _Killed(RuntimeError):
    pass


class _KillAt(L.Callback):
    """Stops the process-to-be at a step, after the checkpoint of an earlier one."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        if trainer.global_step == self.step:
            raise _Killed(f"killed at step {self.step}")


def _queries(scene) -> Queries:
    return Queries.from_tyx(scene.query_points, scene.group)


def _track(run, scene, callbacks=()):
    tracker = run.tracker
    tracker.callbacks = list(callbacks)
    return tracker, tracker.track(run.inputs, _queries(scene))


def test_tracks_checkpoints_and_logs(make_run, tiny_scene, tmp_path):
    run_dir = tmp_path / "run"
    run = make_run(run_dir)
    tracker, tracks = _track(run, tiny_scene)
    assert isinstance(tracker, TTOTracker)
    n, t = len(tiny_scene.query_points), tiny_scene.num_frames
    assert tracks.xy.shape == (n, t, 2) and np.isfinite(tracks.xy).all()
    assert np.array_equal(tracks.occluded,
                          tracks.occlusion_score > tracker.config.occlusion_threshold)
    # The query frame maps to the query itself.
    q = _queries(tiny_scene)
    assert np.allclose(tracks.xy[np.arange(n), q.t], q.xy, atol=1e-4)
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    assert (run_dir / "logs" / "csv" / "version_0" / "metrics.csv").is_file()
    assert {"deformation", "rigidity", "tracker"} <= set(run.builder.record.ran)
    assert run.builder.record.ran["deformation"]["parameters"] > 0
    assert {"preprocess", "train", "inference"} <= set(run.timer.seconds)
    assert tracker.module.trainer.global_step == 10


# The reference mask loss: cv2.distanceTransform(DIST_MASK_PRECISE), behind the distance
# field of the default mask loss, is not bit-reproducible from call to call on small frames
# (differences of ~4e-6 px), which is not what this test is about.
BIT_EXACT = {"loss.mask.form": "reference"}


def test_resume_continues_and_equals_an_uninterrupted_run(make_run, tiny_scene, tmp_path):
    _, whole = _track(make_run(tmp_path / "whole", **BIT_EXACT), tiny_scene)

    run_dir = tmp_path / "killed"
    with pytest.raises(_Killed):
        _track(make_run(run_dir, **BIT_EXACT), tiny_scene, callbacks=[_KillAt(7)])
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()  # from step 5

    tracker, resumed = _track(make_run(run_dir, **BIT_EXACT), tiny_scene)
    assert tracker.module.trainer.global_step == 10
    assert np.array_equal(resumed.xy, whole.xy)
    assert np.array_equal(resumed.occlusion_score, whole.occlusion_score)

    # A finished run resumed is not trained again, and gives the same tracks.
    tracker, again = _track(make_run(run_dir, **BIT_EXACT), tiny_scene)
    assert np.array_equal(again.xy, whole.xy)


def test_resume_refuses_another_configuration(make_run, tiny_scene, tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(_Killed):
        _track(make_run(run_dir), tiny_scene, callbacks=[_KillAt(6)])
    with pytest.raises(ConfigError, match="different configuration"):
        _track(make_run(run_dir, **{"loss.flow.value": 2.0}), tiny_scene)
    # ... unless asked to start afresh.
    tracker, _ = _track(make_run(run_dir, **{"loss.flow.value": 2.0, "train.resume": False}),
                        tiny_scene)
    assert tracker.module.trainer.global_step == 10


def test_find_resume_checkpoint(tmp_path):
    train = TrainConfig()
    assert find_resume_checkpoint(tmp_path, train) is None
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"")
    assert find_resume_checkpoint(tmp_path, train) == tmp_path / "checkpoints" / "last.ckpt"
    train.resume = False
    assert find_resume_checkpoint(tmp_path, train) is None
    train.resume_from = str(tmp_path)
    assert find_resume_checkpoint(tmp_path / "elsewhere", train).name == "last.ckpt"
    train.resume_from = str(tmp_path / "missing.ckpt")
    with pytest.raises(ConfigError, match="no checkpoint"):
        find_resume_checkpoint(tmp_path, train)


def test_trainer_options():
    train = TrainConfig(precision="bf16-mixed")
    cfg = OmegaConf.create({"trainer": {"accelerator": "cpu", "devices": 1}})
    options = trainer_options(dict(cfg.trainer), "cpu", train)
    assert options["accelerator"] == "cpu" and options["precision"] == "bf16-mixed"
    auto = trainer_options({}, "cuda:1", train)
    assert auto["accelerator"] == "gpu" and auto["devices"] == [1]
    with pytest.raises(ConfigError, match="no option"):
        trainer_options({"gpus": 2}, "cpu", train)


def test_unreadable_checkpoint_is_a_clear_error(make_run, tiny_scene, tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "last.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="cannot read the checkpoint"):
        _track(make_run(run_dir), tiny_scene)


def test_layered_lift_labels_queries_by_the_masks():
    from tapkit.engine.config import RenderConfig
    from tapkit.trackers.config import TTOConfig

    masks = np.zeros((3, 8, 10), bool)
    masks[1, 2:5, 3:6] = True
    queries = Queries(xy=np.array([[4.0, 3.0], [4.0, 3.0], [9.0, 7.0]], np.float32),
                      t=np.array([1, 0, 1]), group=np.zeros(3, np.int64))
    supervision = type("S", (), {"masks": masks})()
    render = RenderConfig(min_depth=0.0, max_depth=2.0)
    tracker = TTOTracker(TTOConfig(layered_lift=True))
    layer, split = tracker._query_layers(queries, supervision, render)
    assert layer.tolist() == [1, -1, -1] and split == 1.0  # the middle of the range
    split_render = RenderConfig(min_depth=0.0, max_depth=2.0, layer_split=0.7)
    _, split = tracker._query_layers(queries, supervision, split_render)
    assert split == 0.7
    assert TTOTracker(TTOConfig())._query_layers(queries, supervision, render) is None
    with pytest.raises(ConfigError, match="layered_lift"):
        tracker._query_layers(queries, type("S", (), {"masks": None})(), render)


class _SeeCheckpointIO(L.Callback):
    """Records the class of the CheckpointIO the Trainer saves through."""

    def __init__(self) -> None:
        self.names: list[str] = []

    def on_train_start(self, trainer, module):
        self.names.append(type(trainer.strategy.checkpoint_io).__name__)


def test_resume_refuses_a_checkpoint_trained_on_other_frames(make_run, tiny_scene,
                                                             tmp_path):
    """Frames replaced in place (same count and size) are another clip: the checkpoint of the
    old frames is refused like one of another configuration (docs/robustness.md)."""
    import dataclasses

    run_dir = tmp_path / "run"
    seen = _SeeCheckpointIO()
    with pytest.raises(_Killed):
        _track(make_run(run_dir), tiny_scene, callbacks=[_KillAt(6), seen])
    assert seen.names == ["AtomicCheckpointIO"]
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()

    from tapkit.types import Clip

    clip = Clip(name=tiny_scene.name, frames=tiny_scene.frames, masks=tiny_scene.tool_masks)
    frames = clip.frames.copy()
    frames[..., 0] = 255 - frames[..., 0]
    run = make_run(run_dir, clip=dataclasses.replace(clip, frames=frames))
    with pytest.raises(ConfigError, match="different configuration or from other frames"):
        _track(run, tiny_scene)


class TestAtomicCheckpointIO:
    def test_a_save_failing_midway_keeps_the_previous_checkpoint(self, tmp_path, monkeypatch):
        import errno

        import torch

        from tapkit.engine.checkpoint import atomic_checkpoint_io
        from tapkit.errors import DataError

        io = atomic_checkpoint_io()
        path = tmp_path / "checkpoints" / "last.ckpt"
        io.save_checkpoint({"step": 5}, path)

        def disk_fills_halfway(obj, handle, *args, **kwargs):
            handle.write(b"PK\x03\x04" + bytes(4096))  # the first part of a zip checkpoint
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(torch, "save", disk_fills_halfway)
        with pytest.raises(DataError, match="last.ckpt.*disk may be full"):
            io.save_checkpoint({"step": 10}, path)
        monkeypatch.undo()
        assert torch.load(path, weights_only=True) == {"step": 5}
        assert [p.name for p in path.parent.iterdir()] == ["last.ckpt"]  # no partial file

    def test_the_temporary_file_is_renamed_from_the_checkpoint_folder(self, tmp_path,
                                                                     monkeypatch):
        import os

        import torch

        from tapkit.engine.checkpoint import atomic_checkpoint_io

        renames = []
        real_replace = os.replace

        def replace(src, dst):
            renames.append((os.path.dirname(src), os.fspath(dst)))
            real_replace(src, dst)

        monkeypatch.setattr(os, "replace", replace)
        path = tmp_path / "checkpoints" / "last.ckpt"
        atomic_checkpoint_io().save_checkpoint({"step": 1}, path)
        assert renames == [(str(path.parent), str(path))]
        assert torch.load(path, weights_only=True) == {"step": 1}


def test_windowed_fit_trains_each_window_stitches_and_resumes(make_run, tiny_scene, tmp_path):
    # The 6-frame scene as windows of 4 frames overlapping by 2: (0, 4) and (2, 6).
    run_dir = tmp_path / "windows"
    options = {"tracker.window": 4, "tracker.window_overlap": 2, **BIT_EXACT}
    run = make_run(run_dir, **options)
    tracker, tracks = _track(run, tiny_scene)
    n, t = len(tiny_scene.query_points), tiny_scene.num_frames
    assert tracks.xy.shape == (n, t, 2) and np.isfinite(tracks.xy).all()
    q = _queries(tiny_scene)
    assert np.allclose(tracks.xy[np.arange(n), q.t], q.xy, atol=1e-4)
    record = run.inputs.runtime["windows"]
    assert [fit["frames"] for fit in record["fits"]] == [[0, 4], [2, 6]]
    assert all(fit["steps"] == 10 for fit in record["fits"]) and record["seams"] == [3]
    assert run.inputs.runtime["supervision"]["frames"] == t
    for name in ("00000-00004", "00002-00006"):
        assert (run_dir / "windows" / name / "checkpoints" / "last.ckpt").is_file()
    assert not (run_dir / "checkpoints").exists()
    # Each window's model is a model of its own frames.
    assert tracker.module.model.num_frames == 4
    # The earlier windows' samplers (and their preloaded flows) are gone, not left to the
    # collector: only the last window's is alive.
    import gc

    from tapkit.engine.sampling import PairSampler

    assert sum(isinstance(o, PairSampler) for o in gc.get_objects()) == 1
    # Run again: the finished windows are not trained again, and the tracks are the same.
    again_run = make_run(run_dir, **options)
    _, again = _track(again_run, tiny_scene)
    assert np.array_equal(again.xy, tracks.xy)
    assert np.array_equal(again.occlusion_score, tracks.occlusion_score)


def test_a_window_too_small_for_its_overlap_is_a_config_error():
    from tapkit.trackers.config import TTOConfig

    with pytest.raises(ConfigError, match="window_overlap"):
        TTOTracker(TTOConfig(window=10, window_overlap=9))
    TTOTracker(TTOConfig(window=10, window_overlap=8))


@pytest.mark.parametrize(("rule", "steps"), [("owned", [6, 6]), ("window", [8, 8])])
def test_steps_null_per_window_follow_the_window_steps_rule(make_run, tiny_scene, tmp_path,
                                                           rule, steps):
    # Windows (0, 4) and (2, 6), seam 3: each owns 3 frames; at 2 steps per frame "owned"
    # gives 6 steps each (the whole clip's 12 shared out), "window" 4 frames' worth, 8.
    run = make_run(tmp_path / rule, **{"tracker.window": 4, "tracker.window_overlap": 2,
                                        "tracker.window_steps": rule, "train.steps": "null",
                                        "train.steps_per_frame": 2})
    _track(run, tiny_scene)
    record = run.inputs.runtime["windows"]
    assert [fit["steps"] for fit in record["fits"]] == steps
    assert record["steps_rule"].startswith(rule)


def test_a_point_predicted_outside_the_frame_is_occluded():
    from tapkit.trackers.config import TTOConfig

    supervision = type("S", (), {"width": 10, "height": 8})()
    xy = np.array([[[0.0, 0.0], [-0.6, 3.0], [9.4, 7.4], [9.6, 2.0], [4.0, 7.6]]], np.float32)
    score = np.full((1, 5), 0.1, np.float32)
    out = TTOTracker(TTOConfig())._out_of_frame(xy, score, supervision)
    assert out.tolist() == [[pytest.approx(0.1), 2.0, pytest.approx(0.1), 2.0, 2.0]]
    assert out.dtype == np.float32
    # The reference's behaviour: depth order alone.
    off = TTOTracker(TTOConfig(out_of_frame=False))._out_of_frame(xy, score, supervision)
    assert np.array_equal(off, score)
