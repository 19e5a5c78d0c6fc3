"""benchmarks/bench_reference.py and its helpers: the synthetic clip in the reference's on-disk
format, the prepared copy of a checkout, and the timing driver end to end.

The public SurgMotion code is not in this repository or on CI, so the driver runs against a
stand-in checkout (tests/bench below): modules with the reference's names and the entry points
the driver calls (``config_parser``, ``get_training_dataset``, ``BaseTrainer.train_one_step``,
``train.seed_worker``), doing a little real work. What is checked is the plumbing and the
JSON, never a speed. bench_train.py's ``--quick`` run reads the result for its "vs ref"
column.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

from reference_seq import (  # noqa: E402
    REQUIRED,
    ReferenceCheckoutError,
    prepare_checkout,
    write_reference_sequence,
)

STAND_IN = {
    "config.py": """
        import argparse
        def config_parser():
            p = argparse.ArgumentParser()
            p.add_argument('--config'); p.add_argument('--data_dir')
            a = p.parse_args()
            a.loader_seed, a.start_interval = 12, 20
            a.num_pairs, a.num_pts, a.num_samples_ray, a.use_affine = 2, 16, 4, True
            return a
    """,
    "train.py": "def seed_worker(worker_id):\n    pass\n",
    "trainer.py": """
        import torch
        class BaseTrainer:
            def __init__(self, args, device='cuda'):
                assert device == 'cpu', device  # the prepared copy must say cpu
                self.step, self.num_imgs, self.h, self.w = 0, 12, 64, 80
                self.w1 = torch.nn.Parameter(torch.randn(8, 8))
                print('No ckpts found, from scratch...')
            def train_one_step(self, step, batch):
                loss = (batch @ self.w1).square().mean()
                loss.backward()
    """,
    "loaders/create_training_dataset.py": """
        import torch
        class Pairs(torch.utils.data.Dataset):
            def __len__(self): return 100
            def __getitem__(self, i): return torch.randn(4, 8)
            def set_max_interval(self, value): self.max_interval = value
        def get_training_dataset(args, max_interval):
            return Pairs(), None
    """,
    "networks/nvp_simplified.py": "import torch\nSIGMA = torch.zeros(3, device='cuda')\n",
    "networks/pe_relu.py": 'def mlp(device="cuda"):\n    return device\n',
}


@pytest.fixture
def checkout(tmp_path) -> Path:
    root = tmp_path / "SurgicalMotion"
    for name in REQUIRED:
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(STAND_IN.get(name, "")))
    (root / ".git").mkdir()
    (root / ".git" / "HEAD").write_text("ref: refs/heads/main\n")
    return root


class TestSequence:
    def test_every_file_the_loader_reads_in_its_format(self, tmp_path):
        import cv2

        out = write_reference_sequence(tmp_path / "seq", frames=3, height=32, width=40)
        names = [f"{i:05d}.png" for i in range(3)]
        assert sorted(p.name for p in (out / "color").iterdir()) == names
        pairs = [(a, b) for a in names for b in names if a != b]
        for a, b in pairs:
            flow = np.load(out / "raft_exhaustive" / f"{a}_{b}.npy")
            assert flow.shape == (32, 40, 2) and flow.dtype == np.float32
            # The loader appends ".png" to "<a>_<b>": the names end in .png.png.
            masks = cv2.imread(str(out / "raft_masks" / f"{a}_{b}.png"), cv2.IMREAD_UNCHANGED)
            assert masks.shape == (32, 40, 3) and masks.dtype == np.uint8
            assert set(np.unique(masks)) <= {0, 255}
            assert not masks[..., 0].any()  # OpenCV's BGR: the unused channel 2 is blue
            with np.load(out / "LoFTR_exhaustive" / f"{a}_{b}.npz") as matches:
                assert matches["mkpts0"].shape == matches["mkpts1"].shape
                assert matches["mkpts0"].shape[1] == 2 and matches["mconf"].ndim == 1
                assert matches["mkpts0"].dtype == np.float32
        stats = json.loads((out / "flow_stats.json").read_text())
        assert set(stats) == set(names) and all(len(v) == 2 for v in stats.values())
        for name in names:
            count = cv2.imread(str(out / "count_maps" / name), cv2.IMREAD_UNCHANGED)
            assert count.dtype == np.uint16 and count.shape == (32, 40)
            assert int(count.sum()) == sum(stats[name].values())  # the same valid pixels
            mask = cv2.imread(str(out / "mask" / name), cv2.IMREAD_GRAYSCALE)
            assert set(np.unique(mask)) == {0, 255}  # a tool in view in every frame

    def test_the_flows_are_the_known_motion(self, tmp_path):
        import cv2
        from reference_seq import TISSUE_VELOCITY, TOOL_VELOCITY

        out = write_reference_sequence(tmp_path / "seq", frames=3)
        flow = np.load(out / "raft_exhaustive" / "00000.png_00002.png.npy")
        tool = cv2.imread(str(out / "mask" / "00000.png"), cv2.IMREAD_GRAYSCALE) > 0
        np.testing.assert_allclose(flow[tool], np.broadcast_to(2 * TOOL_VELOCITY, (tool.sum(), 2)))
        np.testing.assert_allclose(flow[~tool][0], 2 * TISSUE_VELOCITY, rtol=1e-6)


class TestCheckout:
    def test_cuda_defaults_become_cpu_and_nothing_else_changes(self, checkout, tmp_path):
        work = tmp_path / "work"
        changed = prepare_checkout(checkout, work, cuda=False)
        assert changed == {"trainer.py": 1, "networks/nvp_simplified.py": 1,
                           "networks/pe_relu.py": 1}
        assert "device='cpu'" in (work / "networks" / "nvp_simplified.py").read_text()
        assert "cuda" not in (work / "networks" / "pe_relu.py").read_text()
        assert (work / "config.py").read_text() == (checkout / "config.py").read_text()
        assert not (work / ".git").exists()
        assert (work / "loaders" / "__init__.py").is_file()  # the index drops empty files
        assert "device='cuda'" in (checkout / "trainer.py").read_text()  # the original is kept

    def test_with_cuda_the_copy_is_unchanged(self, checkout, tmp_path):
        assert prepare_checkout(checkout, tmp_path / "work", cuda=True) == {}

    def test_a_folder_that_is_not_a_checkout_names_what_is_missing(self, tmp_path):
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "train.py").write_text("")
        with pytest.raises(ReferenceCheckoutError) as caught:
            prepare_checkout(tmp_path / "other", tmp_path / "work", cuda=False)
        message = str(caught.value)
        assert "trainer.py" in message and "configs/default.txt" in message
        assert "git clone https://github.com/zhanbh1019/SurgicalMotion" in message


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TAPKIT_DISABLE_PLUGIN_AUTOLOAD": "1"}
    env.pop("TAPKIT_REFERENCE_REPO", None)
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env,
                          timeout=300)


class TestBenchReference:
    def test_without_a_checkout_it_says_how_to_get_one_and_exits_0(self, tmp_path):
        out = tmp_path / "r.json"
        done = _run(str(BENCH / "bench_reference.py"), "--out", str(out))
        assert done.returncode == 0, done.stderr
        assert "skipped" in done.stdout and "--repo" in done.stdout
        assert "zhanbh1019/SurgicalMotion" in json.loads(out.read_text())["skipped"]

    def test_a_bad_checkout_is_one_clear_error(self, tmp_path):
        (tmp_path / "empty").mkdir()
        done = _run(str(BENCH / "bench_reference.py"), "--repo", str(tmp_path / "empty"),
                    "--out", str(tmp_path / "r.json"))
        assert done.returncode == 2
        assert "is not a SurgicalMotion checkout" in done.stderr
        assert "Traceback" not in done.stderr

    def test_a_reference_that_fails_to_run_is_reported_with_its_error(self, checkout,
                                                                        tmp_path):
        (checkout / "trainer.py").write_text("import sklearn_is_not_installed_here\n")
        done = _run(str(BENCH / "bench_reference.py"), "--repo", str(checkout), "--quick",
                    "--out", str(tmp_path / "r.json"))
        assert done.returncode == 2
        assert "the reference's step failed" in done.stderr
        assert "may lack a package" in done.stderr
        assert "sklearn_is_not_installed_here" in done.stderr  # its own message, streamed
        assert not (tmp_path / "r.json").exists()

    def test_times_the_stand_in_and_feeds_bench_train(self, checkout, tmp_path):
        out = tmp_path / "reference.json"
        done = _run(str(BENCH / "bench_reference.py"), "--repo", str(checkout), "--quick",
                    "--allocators", "system,tuned", "--out", str(out))
        assert done.returncode == 0, done.stderr
        result = json.loads(out.read_text())
        assert set(result["runs"]) == {"system", "tuned"}
        for run in result["runs"].values():
            assert len(run["seconds"]) == 1 and run["median"] > 0
            assert run["gemm_gflops_fp32"] > 0 and run["minor_faults"][0] >= 0
            assert run["sizes"] == {"pairs": 2, "points": 16, "samples": 4, "affine": True,
                                    "frames": 12, "height": 64, "width": 80}
            assert run["patched"]["trainer.py"] == 1  # the stand-in refuses 'cuda'
        assert result["runs"]["system"]["allocator"] == "system (as the reference ships)"
        assert result["runs"]["tuned"]["allocator"].startswith(("glibc malloc tuned", "system ("))

        train = tmp_path / "train.json"
        done = _run(str(BENCH / "bench_train.py"), "--quick", "--presets", "test",
                    "--reference-result", str(out), "--out", str(train))
        assert done.returncode == 0, done.stderr
        measured = json.loads(train.read_text())
        assert measured["reference_step"]["seconds"] == result["runs"]["system"]["median"]
        assert measured["reference_step"]["source"] == str(out)
        assert measured["host_allocator"].startswith(("glibc malloc tuned", "system ("))
        assert all(case["seconds"]["median"] > 0 for case in measured["cases"])

    def test_bench_train_refuses_a_result_that_is_not_one(self, tmp_path):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({"benchmark": "reference", "skipped": "no checkout"}))
        done = _run(str(BENCH / "bench_train.py"), "--quick", "--reference-result", str(bad),
                    "--out", str(tmp_path / "t.json"))
        assert done.returncode != 0
        assert "not a bench_reference.py result" in done.stderr
        assert "Traceback" not in done.stderr
