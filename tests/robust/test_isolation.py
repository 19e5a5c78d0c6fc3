"""Issue 14: a plugin that exits at import is isolated; a run dir that cannot be created is a
clear error; non-finite tracks are never written; inconsistent ground truth is excluded with a
warning, never a silent zero."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tapkit import plugins
from tapkit.data.truth import scorable, truth_from_arrays
from tapkit.engine.finite import NonFiniteTracks, check_finite_tracks


def _tapkit(*args, env=None, timeout=300):
    full = dict(os.environ, TAPKIT_DISABLE_PLUGIN_AUTOLOAD="1", PYTHONUNBUFFERED="1", **(env or {}))
    return subprocess.run([sys.executable, "-m", "tapkit", *args], capture_output=True,
                          text=True, env=full, timeout=timeout)


# Plugins ------------------------------------------------------------------------------------

EXITS = "import sys\nsys.exit('this plugin refuses to load')\n"
REGISTER_EXITS = """
from tapkit.hookspecs import hookimpl

@hookimpl
def tapkit_register_components(registry):
    raise SystemExit(3)
"""
SEARCHPATH_EXITS = """
from tapkit.hookspecs import hookimpl

@hookimpl
def tapkit_config_searchpath():
    raise SystemExit("no paths")
"""


@pytest.mark.parametrize("body", [EXITS, REGISTER_EXITS, SEARCHPATH_EXITS],
                         ids=["import", "register", "searchpath"])
def test_a_plugin_calling_sys_exit_is_listed_as_failed(tmp_path, monkeypatch, body):
    (tmp_path / "fake_exits.py").write_text(textwrap.dedent(body))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "fake_exits", raising=False)
    host = plugins.create_host(autoload=False, extra=("fake_exits",))
    host.searchpaths()
    assert [f.name for f in host.failures] == ["fake_exits"]
    assert "SystemExit" in host.failures[0].error
    assert "dis" in host.registry.names("flow")  # everything else works
    assert "fake_exits" not in [p.name for p in host.plugins]


def test_a_plugin_that_raises_keyboard_interrupt_is_not_swallowed(tmp_path, monkeypatch):
    (tmp_path / "fake_ctrl_c.py").write_text("raise KeyboardInterrupt\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "fake_ctrl_c", raising=False)
    with pytest.raises(KeyboardInterrupt):
        plugins.create_host(autoload=False, extra=("fake_ctrl_c",))


def test_the_command_line_works_with_a_plugin_that_exits(tmp_path):
    (tmp_path / "fake_exits_cli.py").write_text(EXITS)
    result = _tapkit("plugins", env={"TAPKIT_PLUGINS": "fake_exits_cli",
                                     "PYTHONPATH": f"{tmp_path}{os.pathsep}"
                                     f"{os.environ.get('PYTHONPATH', '')}"})
    assert result.returncode == 0, result.stderr
    assert "failed to load" in result.stdout and "fake_exits_cli" in result.stdout
    assert "flow: dis" in result.stdout


# The run dir --------------------------------------------------------------------------------

def test_a_run_dir_below_a_regular_file_is_one_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = _tapkit("+method=flow_chain", f"hydra.run.dir={blocker / 'run'}",
                     f"cache_dir={tmp_path / 'cache'}")
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert "Traceback" not in output and "cannot create the run dir" in output, output
    assert "hydra.run.dir" in output


def test_make_run_dir_names_the_dir(tmp_path):
    from tapkit.errors import ConfigError
    from tapkit.pipeline import make_run_dir

    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="cannot create the run dir .*file/run"):
        make_run_dir(tmp_path / "file" / "run")


def test_bad_settings_stop_the_command_before_the_clip_is_read(tmp_path):
    result = _tapkit("+method=surgmotion", "preset=test", "flow=dis", "matcher=sift",
                     "mask=files", "train.steps=-3", f"hydra.run.dir={tmp_path / 'run'}",
                     f"cache_dir={tmp_path / 'cache'}")
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert "train.steps=-3 is not allowed: it must be an integer >= 1" in output
    assert "Traceback" not in output and "clip " not in output
    assert not (tmp_path / "cache").exists()


def test_an_unknown_key_lists_the_valid_ones_on_the_command_line(tmp_path):
    result = _tapkit("+method=flow_chain", "train.bogus=1", f"hydra.run.dir={tmp_path / 'r'}")
    output = result.stdout + result.stderr
    assert result.returncode == 2 and "Traceback" not in output, output
    assert "valid keys" in output and "steps" in output and "lr_code" in output, output


# Non-finite tracks ----------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_tracks_are_an_error_naming_the_step_and_a_hint(bad):
    xy = np.zeros((3, 4, 2), np.float32)
    xy[1, 2, 0] = bad
    with pytest.raises(NonFiniteTracks) as caught:
        check_finite_tracks(xy, np.zeros((3, 4)), step=20, steps=20, precision="bf16-mixed")
    text = str(caught.value)
    assert "step 20 of 20" in text and "train.lr_" in text and "precision" in text
    with pytest.raises(NonFiniteTracks, match="tracker=flow_chain"):
        check_finite_tracks(xy, tracker="flow_chain")
    score = np.zeros((3, 4))
    score[0, 0] = bad
    with pytest.raises(NonFiniteTracks):
        check_finite_tracks(np.zeros((3, 4, 2)), score, step=1, steps=2)
    check_finite_tracks(np.zeros((3, 4, 2)), np.zeros((3, 4)), step=1, steps=2)


PATCH_INFINITE = """
import numpy as np
import tapkit.trackers.tto as tracker
original = tracker.TTOTracker._infer
def _infer(self, *args, **kwargs):
    xy, score = original(self, *args, **kwargs)
    xy[0, 1] = np.inf  # what a diverged model answers
    return xy, score
tracker.TTOTracker._infer = _infer
"""


@pytest.mark.slow
def test_a_diverged_model_writes_no_tracks_and_keeps_its_checkpoint(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(PATCH_INFINITE)
    run_dir = tmp_path / "run"
    result = _tapkit("+method=omnimotion", "preset=test", "flow=dis", "train.steps=4",
                     "train.checkpoint_every=2", "output.overlay=false", "progress=false",
                     f"hydra.run.dir={run_dir}", f"cache_dir={tmp_path / 'cache'}",
                     env={"PYTHONPATH": f"{tmp_path}{os.pathsep}"
                          f"{os.environ.get('PYTHONPATH', '')}"})
    output = result.stdout + result.stderr
    assert result.returncode == 2, output[-3000:]
    assert "step 4 of 4" in output and "non-finite" in output and "train.lr_" in output
    assert not (run_dir / "tracks.npz").exists() and not (run_dir / "metrics.json").exists()
    assert (run_dir / "checkpoints" / "last.ckpt").exists()


# Ground truth ---------------------------------------------------------------------------------

def _truth(xy, occluded):
    n, t = occluded.shape
    query = np.stack([np.zeros(n), xy[:, 0, 1], xy[:, 0, 0]], axis=1)
    return truth_from_arrays(query, xy, occluded, group=np.ones(n, np.int64))


def test_a_visible_ground_truth_entry_without_a_position_is_excluded_with_a_warning(caplog):
    xy = np.full((3, 5, 2), 10.0, np.float32)
    occluded = np.zeros((3, 5), bool)
    xy[1, 3] = np.nan  # "visible" but no position: inconsistent
    xy[2, 4] = np.nan
    occluded[2, 4] = True  # hidden without a position: normal
    with caplog.at_level(logging.WARNING):
        keep = scorable(_truth(xy, occluded), "clip.pkl")
    assert "clip.pkl" in caplog.text and "1 ground-truth entries of 1 points (1)" in caplog.text
    expected = np.ones((3, 5), bool)
    expected[1, 3] = False
    assert np.array_equal(keep, expected)


def test_the_run_scores_inconsistent_truth_as_excluded_not_as_hidden():
    """The pipeline's score equals the official metric on the valid entries alone."""
    from types import SimpleNamespace

    from tapkit.config import EvalConfig
    from tapkit.eval import score_tracks
    from tapkit.pipeline.stages import score
    from tapkit.types import Tracks

    rng = np.random.default_rng(0)
    xy = rng.uniform(10, 80, (6, 8, 2)).astype(np.float32)
    occluded = rng.random((6, 8)) < 0.2
    occluded[:, 0] = False
    truth_xy = xy.copy()
    truth_xy[2, 5] = np.nan
    occluded[2, 5] = False
    truth = _truth(truth_xy, occluded)
    clip = SimpleNamespace(truth=truth, width=96, height=96, name="clip")
    eval_config = EvalConfig(protocol="tapvid_first", oob_rule="fixed",
                             temporal_coherence=False)
    predicted = Tracks(xy + 0.5, occluded.copy())
    scores = score(clip, predicted, eval_config, SimpleNamespace(kind="demo"))
    valid = np.ones((6, 8), bool)
    valid[2, 5] = False
    official = score_tracks(xy + 0.5, occluded, np.nan_to_num(truth_xy), occluded,
                            truth.queries.to_tyx(), (96, 96), group=truth.queries.group,
                            labelled=valid, include_temporal_coherence=False)
    for group in ("all", "tools"):
        assert scores[group] == official[group]
    assert scores["all"]["occlusion_accuracy"] == 1.0  # not a "hidden" miss
