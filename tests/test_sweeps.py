"""A whole dataset as one sweep (``data.sequence=all``), through Hydra's launchers, and one
table over it with ``python -m tapkit.bench collect``."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tapkit.errors import ConfigError, DataError
from tapkit.sweep import expand_all
from tests.test_cli import assert_clean_error, tapkit

SEEDS = (1, 2)


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


@pytest.fixture
def dataset(tmp_path) -> Path:
    """A tiny on-disk SurgicalMotion layout: ROOT/data/<seq>/{color,mask}, ROOT/Anotation."""
    from tapkit.synthetic import SceneConfig
    from tapkit.synthetic.scene import generate_scene
    from tapkit.synthetic.writer import write_surgicalmotion

    root = tmp_path / "SurgicalMotion"
    for seed in SEEDS:
        scene = generate_scene(SceneConfig(seed=seed, num_frames=6, width=96, height=80))
        write_surgicalmotion(scene, root)
    (root / "data" / "not_a_sequence").mkdir()  # no color/: not listed
    return root


def _names(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "data").iterdir() if (p / "color").is_dir())


class TestExpandAll:
    def test_all_becomes_every_sequence(self, dataset):
        argv = ["-m", "+method=flow_chain", "data=surgicalmotion", f"data.root={dataset}",
                "data.sequence=all"]
        expanded = expand_all(argv)
        assert expanded[:4] == argv[:4]
        assert expanded[4] == "data.sequence=" + ",".join(_names(dataset))
        assert len(_names(dataset)) == len(SEEDS)

    def test_names_hydra_would_misread_are_quoted(self, tmp_path):
        for name in ("7", "a b"):  # 7 would read as an int
            (tmp_path / "data" / name / "color").mkdir(parents=True)
        expanded = expand_all(["-m", f"data.root={tmp_path}", "data.sequence=all"])
        assert expanded[-1] == "data.sequence='7','a b'"

    def test_other_values_are_left_alone(self, dataset):
        argv = ["-m", f"data.root={dataset}", "data.sequence=seq_all"]
        assert expand_all(argv) == argv

    def test_all_without_multirun(self, dataset):
        with pytest.raises(ConfigError, match="add -m"):
            expand_all([f"data.root={dataset}", "data.sequence=all"])

    def test_all_without_the_root(self):
        with pytest.raises(ConfigError, match=r"data\.root"):
            expand_all(["-m", "data=surgicalmotion", "data.sequence=all"])

    def test_a_missing_root(self, tmp_path):
        with pytest.raises(DataError, match="missing"):
            expand_all(["-m", f"data.root={tmp_path / 'missing'}", "data.sequence=all"])


def test_the_cli_says_all_is_a_sweep(dataset):
    result = tapkit("+method=flow_chain", "data=surgicalmotion", f"data.root={dataset}",
                    "data.sequence=all")
    assert result.returncode == 2
    assert_clean_error(result, "add -m")


def _sweep_then_collect(tmp_path: Path, dataset: Path, launcher: list[str]) -> None:
    sweep = tmp_path / "sweep"
    result = tapkit("-m", "+method=flow_chain", "preset=test", "output.overlay=false",
                    "data=surgicalmotion", f"data.root={dataset}", "data.sequence=all",
                    *launcher, f"hydra.sweep.dir={sweep}", f"cache_dir={tmp_path / 'cache'}",
                    cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    sequences = set()
    for job in ("0", "1"):
        metrics = json.loads((sweep / job / "metrics.json").read_text())
        sequences.add(metrics["sequence"])
        assert 0.0 <= metrics["all"]["average_jaccard"] <= 1.0
        assert (sweep / job / "tracks.csv").is_file()
    assert sequences == set(_names(dataset))
    assert not (sweep / "2").exists()
    table = subprocess.run(
        [sys.executable, "-m", "tapkit.bench", "collect", str(sweep), "--out",
         str(tmp_path / "tables")], capture_output=True, text=True, timeout=120)
    assert table.returncode == 0, table.stdout + table.stderr
    for name in _names(dataset):
        assert name in table.stdout
    assert "| flow_chain preset=test output.overlay=False | 2 |" in table.stdout
    assert (tmp_path / "tables" / "mean.csv").is_file()


@pytest.mark.skipif(not _has("hydra_plugins.hydra_submitit_launcher"),
                    reason="hydra-submitit-launcher is not installed (pip install tapkit[slurm])")
def test_a_two_job_sweep_with_submitit_local(tmp_path, dataset):
    _sweep_then_collect(tmp_path, dataset, ["hydra/launcher=submitit_local"])
    assert any((tmp_path / "sweep" / ".submitit").iterdir())  # submitit ran the jobs


@pytest.mark.skipif(not _has("hydra_plugins.hydra_ray_launcher"),
                    reason="hydra-ray-launcher is not installed (pip install tapkit[ray])")
def test_a_two_job_sweep_with_ray_on_this_machine(tmp_path, dataset):
    _sweep_then_collect(tmp_path, dataset, ["hydra/launcher=ray",
                                            "++hydra.launcher.ray.init.num_cpus=2"])


@pytest.mark.skipif(not _has("hydra_plugins.hydra_submitit_launcher"),
                    reason="hydra-submitit-launcher is not installed (pip install tapkit[slurm])")
def test_the_slurm_gpu_config_composes():
    result = tapkit("+method=flow_chain", "hydra/launcher=slurm_gpu",
                    "hydra.launcher.partition=gpu", "--cfg", "hydra", "-p", "hydra.launcher")
    assert result.returncode == 0, result.stderr
    for line in ("partition: gpu", "gpus_per_task: 1", "timeout_min: 240",
                 "array_parallelism: 32", "SlurmLauncher"):
        assert line in result.stdout


def test_collect_a_missing_folder(tmp_path):
    result = subprocess.run([sys.executable, "-m", "tapkit.bench", "collect",
                             str(tmp_path / "nope")], capture_output=True, text=True)
    assert result.returncode == 2
    assert_clean_error(result, "does not exist")
