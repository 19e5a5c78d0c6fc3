"""benchmarks/bench_preprocess.py --quick runs and writes valid JSON (no timing asserted)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_preprocess.py"


def test_quick_run_writes_json(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_preprocess", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "preprocess.json"
    assert module.main(["--quick", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["quick"] is True
    for size in result["per_pair"].values():
        assert size["flow"]["dis"]["ms_per_pair"] > 0
        assert size["matcher"]["sift"]["ms_per_pair"] > 0
    totals = result["clip"]["totals"]
    assert set(totals) == {"all", "window"} and all(t["extrapolated"] for t in totals.values())
    assert totals["all"]["flow_calls"] > totals["window"]["flow_calls"] > 0
    assert "EXTRAPOLATED" in capsys.readouterr().out
