"""``python -m tapkit.bench`` with the real ``python -m tapkit`` (test preset): Tables I-III,
the per-run overlays and the comparison video, from scratch, in one command."""

from __future__ import annotations

import json
import subprocess
import sys

import yaml


def test_one_command_builds_all_three_tables(tmp_path):
    out = tmp_path / "bench"
    argv = [
        sys.executable, "-m", "tapkit.bench", "--methods", "flow_chain,surgmotion",
        "--ablations", "none,all", "--suite", "synthetic", "--seeds", "0",
        "--difficulties", "easy", "--preset", "test", "--launcher", "basic", "--out", str(out),
        "flow=dis", "matcher=sift", "mask=files", "progress=false",
    ]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    runs = sorted(p.parent for p in (out / "runs").rglob("metrics.json"))
    # flow_chain, surgmotion (= the "all" row) and the "none" row: three runs, not four
    overrides = [yaml.safe_load((r / ".hydra" / "overrides.yaml").read_text()) for r in runs]
    assert sorted(o[0] for o in overrides) == ["+method=flow_chain"] + ["+method=surgmotion"] * 2
    assert sum("+experiment/ablation=none" in o for o in overrides) == 1
    for run in runs:
        assert (run / "overlay.mp4").stat().st_size > 0
    none_row = next(r for r, o in zip(runs, overrides) if "+experiment/ablation=none" in o)
    components = json.loads((none_row / "metrics.json").read_text())["components"]
    assert components["tracker"]["mask_occlusion"] == "tissue"
    tables = out / "tables"
    table1 = (tables / "table1_main.md").read_text()
    assert "| flow_chain | 1 |" in table1 and "| surgmotion | 1 |" in table1
    assert "Table II" in (tables / "table2_challenging.md").read_text()
    table3 = (tables / "table3_ablation.md").read_text().splitlines()
    rows = [line.split("|")[1:5] for line in table3 if line.startswith(("| –", "| ✓"))]
    assert rows == [[" – ", " – ", " – ", " 1 "], [" ✓ ", " ✓ ", " ✓ ", " 1 "]]
    assert (out / "compare" / "synthetic_seed0_easy.mp4").stat().st_size > 0
    assert (out / "plots" / "per_video_average_jaccard.png").is_file()
    # The same command again launches nothing.
    again = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "0 to run" in again.stderr
