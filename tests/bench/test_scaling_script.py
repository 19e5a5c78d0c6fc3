"""benchmarks/bench_scaling.py: a --quick sweep writes the JSON, table and plot it promises;
--report merges result files. Never timed: only the shape of what is written is checked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "TAPKIT_DISABLE_PLUGIN_AUTOLOAD": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(BENCH / "bench_scaling.py"), *args],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


def test_a_quick_sweep_records_every_cell_and_the_report_merges(tmp_path):
    out = tmp_path / "a.json"
    done = run("--quick", "--methods", "flow_chain,surgmotion", "--frames", "6,9", "--out",
               str(out))
    result = json.loads(out.read_text())
    assert set(result["runs"]) == {"flow_chain@6", "flow_chain@9", "surgmotion@6",
                                   "surgmotion@9"}
    for key, cell in result["runs"].items():
        assert cell["returncode"] == 0 and "error" not in cell, key
        assert cell["wall_s"] > 0 and cell["peak_rss_mib"] > 0
        assert cell["frames"] == int(key.split("@")[1]) == cell["frames"]
        assert 0 <= cell["tools"]["average_jaccard"] <= 1
    # The TTO method records what it resolved for the length and what it was given.
    surg = result["runs"]["surgmotion@9"]
    assert surg["train_schedule"]["steps"] == 2  # --quick: train.steps=2, explicit
    assert surg["supervision"]["frames"] == 9 and surg["supervision"]["schedule"] == "all"
    assert out.with_suffix(".png").is_file()
    row = next(line for line in done.stdout.splitlines() if line.startswith("| surgmotion | 9 |"))
    assert row.rstrip(" |").endswith(")")  # train.steps=2: a short run, its AJ bracketed
    flow_row = next(line for line in done.stdout.splitlines()
                    if line.startswith("| flow_chain | 9 |"))
    assert not flow_row.rstrip(" |").endswith(")")

    # --resume measures nothing already measured; --report merges (a later file wins).
    done = run("--quick", "--methods", "flow_chain", "--frames", "6", "--out", str(out),
               "--resume")
    assert "already measured" in done.stdout
    other = tmp_path / "b.json"
    other.write_text(json.dumps({"runs": {"mft@6": {**result["runs"]["flow_chain@6"],
                                                    "method": "mft"}}}))
    merged = tmp_path / "merged.json"
    done = run("--report", str(out), str(other), "--out", str(merged))
    assert set(json.loads(merged.read_text())["runs"]) == {*result["runs"], "mft@6"}
    assert "| mft | 6 |" in done.stdout and merged.with_suffix(".png").is_file()
