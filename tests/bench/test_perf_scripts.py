"""benchmarks/bench_{machine,inference,e2e}.py --quick run and write the JSON they promise.

Never a timed test: each script runs once in a subprocess at its tiny ``--quick`` sizes, and
only the JSON's shape and the positivity of its numbers are checked, never a speed.

The children get ``OMP_NUM_THREADS=1``: on a shared 2-core machine, two-thread OpenMP regions
in tiny ops wait on a descheduled thread, which made these runs several times slower for
no coverage gained (the full benchmarks run at torch's own thread count).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def run_script(name: str, out: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "TAPKIT_DISABLE_PLUGIN_AUTOLOAD": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, str(BENCH / name), "--quick", "--out", str(out), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, f"{name} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    assert out.is_file()
    return done


def positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def check_machine_block(result: dict) -> None:
    machine = result["machine"]
    for key in ("date", "cpu", "cpu_count", "torch", "torch_threads", "git"):
        assert key in machine, key
    assert machine["cpu"]["model"]
    assert positive(machine["torch_threads"])
    assert set(result["load_average"]) >= {"before", "after", "shared", "note"}
    assert result["quick"] is True


def load_common():
    """benchmarks/common.py as a module (registered first: its dataclass needs it)."""
    if "bench_common" in sys.modules:
        return sys.modules["bench_common"]
    spec = importlib.util.spec_from_file_location("bench_common", BENCH / "common.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_common"] = module
    spec.loader.exec_module(module)
    return module


class TestCommon:
    def test_write_json_is_atomic_and_leaves_no_temporary(self, tmp_path):
        common = load_common()
        path = tmp_path / "sub" / "r.json"
        common.write_json(path, {"a": 1, "p": Path("x")})
        common.write_json(path, {"a": 2})
        assert json.loads(path.read_text()) == {"a": 2}
        assert [p.name for p in path.parent.iterdir()] == ["r.json"]

    def test_write_json_failure_keeps_the_old_file(self, tmp_path):
        common = load_common()
        path = tmp_path / "r.json"
        common.write_json(path, {"a": 1})
        with pytest.raises(TypeError):
            common.write_json(path, {"a": object()})
        assert json.loads(path.read_text()) == {"a": 1}
        assert [p.name for p in tmp_path.iterdir()] == ["r.json"]

    def test_measure_counts_calls_and_orders_statistics(self):
        common = load_common()
        calls = []
        timing = common.measure(lambda: calls.append(1), repeats=4, warmup=2)
        assert len(calls) == 6 and timing.repeats == 4 and timing.warmup == 2
        assert 0 <= timing.min <= timing.median
        with pytest.raises(ValueError):
            common.measure(lambda: None, repeats=0)

    def test_load_report_flags_a_busy_machine(self):
        common = load_common()
        cpus = os.cpu_count() or 1
        assert common.load_report([10.0 * cpus, 0, 0], None)["shared"] is True
        assert common.load_report([0.0, 0, 0], None)["shared"] is False
        assert common.load_report(None, None)["shared"] is None

    def test_table_aligns_columns(self):
        common = load_common()
        text = common.table(["a", "bb"], [["x", 1.5], ["yyy", None]])
        lines = text.splitlines()
        assert len(lines) == 4 and len({len(line) for line in lines[:2]}) == 1
        assert lines[-1].endswith("-")


def test_bench_machine_quick(tmp_path):
    out = tmp_path / "machine.json"
    done = run_script("bench_machine.py", out)
    result = json.loads(out.read_text())
    check_machine_block(result)
    assert result["benchmark"] == "machine"
    assert {"cpu_fp32", "cpu_bf16"} <= set(result["matmul"])
    for entry in result["matmul"].values():
        assert positive(entry["gflops"]) and positive(entry["gflops_best"])
        assert positive(entry["seconds"]["median"])
    assert positive(result["torch_threads"])
    assert "GFLOP/s" in done.stdout


def test_bench_inference_quick(tmp_path):
    out = tmp_path / "inference.json"
    done = run_script("bench_inference.py", out)
    result = json.loads(out.read_text())
    check_machine_block(result)
    assert result["benchmark"] == "inference"
    assert set(result["presets"]) == {"fast", "paper"}
    for entry in result["presets"].values():
        assert entry["point_frames"] == entry["queries"] * entry["frames"] > 0
        macs = entry["macs_per_point_frame"]
        assert all(positive(macs[k]) for k in ("reference_rule", "tapkit", "counted"))
        # The Linear-layer count and the flop counter agree to a few percent (the counter
        # also sees the Gabor filters' distance GEMMs).
        assert macs["tapkit"] <= macs["counted"] <= 1.1 * macs["tapkit"]
        assert set(entry["results"]) == {"fp32", "bf16"}
        for timed in entry["results"].values():
            assert "error" not in timed, timed
            for key in ("s_per_point_frame", "floor_s_per_point_frame", "achieved_gflops"):
                assert positive(timed[key]), key
    # The reference's rule at its own sizes (docs/reference.md §8.1/§8.5, 2-layer affine).
    paper = result["presets"]["paper"]
    assert paper["macs_per_sample"]["bijection_reference"] == 1_410_816
    assert paper["macs_per_sample"]["field"] == 794_624
    assert "us/pt-frame" in done.stdout


def test_bench_e2e_quick(tmp_path):
    out = tmp_path / "e2e.json"
    run_script("bench_e2e.py", out)
    result = json.loads(out.read_text())
    check_machine_block(result)
    assert result["benchmark"] == "e2e"
    assert set(result["runs"]) == {"flow_chain", "omnimotion", "surgmotion"}
    for method, run in result["runs"].items():
        assert run["returncode"] == 0 and "error" not in run, method
        for key in ("wall_s", "peak_rss_mib", "cpu_user_s"):
            assert positive(run[key]), (method, key)
        assert positive(run["timing"]["total"]), method
        assert run["wall_s"] >= run["timing"]["total"]
        for group in ("tools", "tissue"):
            assert 0 <= run[group]["average_jaccard"] <= 1, (method, group)
    assert "train" in result["runs"]["omnimotion"]["timing"]
    assert result["runs"]["surgmotion"]["components"]["mask"] == "files"
