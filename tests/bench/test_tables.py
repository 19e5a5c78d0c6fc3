"""tapkit.bench: tables from run dirs, challenging cases, skip-finished, multirun commands.

No real tracking runs here: run dirs are written by hand, and the end-to-end tests launch a
stand-in Hydra app (written into tmp_path) that records its invocation and writes metrics.json
and tracks.npz the way ``python -m tapkit`` does.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from tapkit.bench.__main__ import parse_args, run_benchmark
from tapkit.bench.collect import (
    find_runs,
    missing_jobs,
    per_video_rows,
    read_run,
    records_for_jobs,
)
from tapkit.bench.launch import launch
from tapkit.bench.report import comparison_videos
from tapkit.bench.suite import (
    Case,
    LaunchOptions,
    build_jobs,
    canonical_overrides,
    job_key,
    multirun_command,
    product_blocks,
    quote_value,
    surgicalmotion_cases,
    synthetic_cases,
    tapvid_cases,
)
from tapkit.bench.tables import (
    challenging_table,
    challenging_videos,
    main_table,
    per_video_table,
    write_table,
)
from tapkit.config import conf_dir
from tapkit.errors import ConfigError
from tapkit.types import Clip

METRICS = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy")


def _scores(aj: float, delta: float, oa: float) -> dict:
    return {
        "average_jaccard": aj,
        "average_pts_within_thresh": delta,
        "occlusion_accuracy": oa,
        "jaccard_1": aj,
        "pts_within_1": delta,
    }


def write_run(
    folder: Path,
    overrides: list[str],
    method: str | None,
    sequence: str | None,
    tools: dict | None,
    tissue: dict | None,
    finished: bool = True,
    protocol: str = "tapvid_first",
) -> Path:
    """A run dir as ``python -m tapkit`` leaves it (metrics.json only if finished)."""
    (folder / ".hydra").mkdir(parents=True, exist_ok=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if finished:
        content = {
            "method": method,
            "sequence": sequence,
            "tools": tools,
            "tissue": tissue,
            "all": tools or tissue,
            "protocol": {"name": protocol},
            "components": {},
            "timing": {"total": 1.0},
        }
        (folder / "metrics.json").write_text(json.dumps(content))
    return folder


@pytest.fixture
def fake_runs(tmp_path):
    """Two methods on three videos; flow_chain's tools δ_avg is 0.70, 0.75, 0.60."""
    runs = tmp_path / "runs" / "launch-001"
    baseline = {"v1": (0.40, 0.70, 0.80), "v2": (0.60, 0.75, 0.90), "v3": (0.30, 0.60, 0.70)}
    ours = {"v1": (0.70, 0.90, 0.90), "v2": (0.80, 0.95, 1.00), "v3": (0.50, 0.80, 0.85)}
    job = 0
    for method, table in (("flow_chain", baseline), ("surgmotion", ours)):
        for video, (aj, delta, oa) in table.items():
            tissue = _scores(aj / 2, delta / 2, oa) if video != "v3" else None  # v3: no tissue
            write_run(
                runs / str(job),
                [f"+method={method}", f"data.sequence={video}"],
                method,
                video,
                _scores(aj, delta, oa),
                tissue,
            )
            job += 1
    return tmp_path / "runs"


class TestTables:
    def test_main_table_averages_over_videos(self, fake_runs):
        table = main_table(find_runs(fake_runs))
        assert table.columns[:2] == ["method", "videos"]
        rows = {row[0]: dict(zip(table.columns, row)) for row in table.rows}
        assert rows["flow_chain"]["videos"] == 3
        assert rows["flow_chain"]["tools AJ"] == pytest.approx((0.40 + 0.60 + 0.30) / 3)
        assert rows["surgmotion"]["tools δ_avg"] == pytest.approx((0.90 + 0.95 + 0.80) / 3)
        assert rows["surgmotion"]["tools OA"] == pytest.approx((0.90 + 1.00 + 0.85) / 3)
        # v3 has no tissue points: the tissue mean is over v1 and v2 only, and says so
        assert rows["flow_chain"]["tissue AJ"] == pytest.approx((0.20 + 0.30) / 2)
        assert any("2 of 3 videos" in note for note in table.notes)
        assert any("tapvid_first" in note for note in table.notes)

    def test_method_order_follows_the_request(self, fake_runs):
        table = main_table(find_runs(fake_runs), methods=["surgmotion", "flow_chain"])
        assert [row[0] for row in table.rows] == ["surgmotion", "flow_chain"]

    def test_challenging_cases_are_baseline_tools_delta_under_75(self, fake_runs):
        records = find_runs(fake_runs)
        # 0.75 exactly is not under 75 %
        assert challenging_videos(records) == ["v1", "v3"]
        assert challenging_videos(records, threshold=0.65) == ["v3"]
        assert challenging_videos(records, baseline="surgmotion") == []
        table = challenging_table(records)
        rows = {row[0]: dict(zip(table.columns, row)) for row in table.rows}
        assert rows["flow_chain"]["videos"] == 2
        assert rows["flow_chain"]["tools δ_avg"] == pytest.approx((0.70 + 0.60) / 2)
        assert rows["surgmotion"]["tools AJ"] == pytest.approx((0.70 + 0.50) / 2)
        assert "v1, v3" in table.notes[0] and "2 videos" in table.title

    def test_challenging_table_without_the_baseline_says_so(self, fake_runs):
        records = [r for r in find_runs(fake_runs) if r.method != "flow_chain"]
        table = challenging_table(records)
        assert table.rows == [] and "flow_chain" in table.notes[0]
        assert "(no runs)" in table.to_markdown()

    def test_markdown_and_csv(self, fake_runs, tmp_path):
        table = main_table(find_runs(fake_runs))
        markdown = table.to_markdown()
        assert markdown.startswith("### Table I")
        assert "| method | videos | tools AJ | tools δ_avg | tools OA |" in markdown
        assert "| flow_chain | 3 | 43.3 | 68.3 | 80.0 |" in markdown
        parsed = list(csv.reader(io.StringIO(table.to_csv())))
        assert parsed[0][2] == "tools AJ (%)" and parsed[1][:3] == ["flow_chain", "3", "43.33"]
        paths = write_table(table, tmp_path / "tables", "table1_main")
        assert sorted(p.name for p in paths) == ["table1_main.csv", "table1_main.md"]
        assert not list((tmp_path / "tables").glob(".*tmp"))

    def test_missing_values_render_as_dashes(self, tmp_path):
        write_run(tmp_path / "r", ["+method=m"], "m", "v", None, None)
        markdown = main_table(find_runs(tmp_path)).to_markdown()
        assert "| m | 1 | – | – | – |" in markdown

    def test_per_video_rows_and_table(self, fake_runs):
        records = find_runs(fake_runs)
        rows = per_video_rows(records)
        assert {(r["group"]) for r in rows} == {"tools", "tissue", "all"}
        assert len([r for r in rows if r["group"] == "tissue"]) == 4  # v3 has no tissue
        table = per_video_table(records)
        assert len(table.rows) == 6 and table.rows[0][:2] == ["flow_chain", "v1"]

    def test_nan_metrics_are_skipped_in_means(self, tmp_path):
        for index, aj in enumerate((0.5, math.nan)):
            write_run(
                tmp_path / str(index),
                ["+method=m", f"data.seed={index}"],
                "m",
                f"v{index}",
                _scores(aj, 0.5, 0.5),
                None,
            )
        row = main_table(find_runs(tmp_path)).rows[0]
        assert row[2] == pytest.approx(0.5)


class TestSkipFinished:
    def _jobs(self):
        cases = [
            Case("v1", ("data=demo", "data.sequence=v1")),
            Case("v2", ("data=demo", "data.sequence=v2")),
        ]
        return build_jobs(["flow_chain", "surgmotion"], cases, ["preset=fast"])

    def test_only_unfinished_or_absent_runs_are_missing(self, tmp_path):
        jobs = self._jobs()
        write_run(
            tmp_path / "0", list(jobs[0].overrides), "flow_chain", "v1", _scores(1, 1, 1), None
        )
        write_run(tmp_path / "1", list(jobs[1].overrides), None, None, None, None, finished=False)
        # same job, overrides recorded in another order and quoting: still finished
        reordered = ["preset=fast", "data.sequence='v2'", "+method=surgmotion", "data=demo"]
        write_run(tmp_path / "2", reordered, "surgmotion", "v2", _scores(1, 1, 1), None)
        # a finished run with different overrides answers no job
        write_run(
            tmp_path / "3",
            ["+method=surgmotion", "data=demo", "data.sequence=v1", "preset=paper"],
            "surgmotion",
            "v1",
            _scores(1, 1, 1),
            None,
        )
        missing = missing_jobs(jobs, find_runs(tmp_path))
        assert [(j.method, j.case.name) for j in missing] == [
            ("flow_chain", "v2"),
            ("surgmotion", "v1"),
        ]

    def test_newest_finished_run_of_a_job_wins(self, tmp_path):
        import os

        jobs = self._jobs()[:1]
        old = write_run(
            tmp_path / "a",
            list(jobs[0].overrides),
            "flow_chain",
            "v1",
            _scores(0.1, 0.1, 0.1),
            None,
        )
        new = write_run(
            tmp_path / "b",
            list(jobs[0].overrides),
            "flow_chain",
            "v1",
            _scores(0.9, 0.9, 0.9),
            None,
        )
        os.utime(old / "metrics.json", (1_000, 1_000))
        (record,) = records_for_jobs(jobs, find_runs(tmp_path))
        assert record.run_dir == new and record.value("tools", "average_jaccard") == 0.9

    def test_run_without_sequence_gets_the_case_name(self, tmp_path):
        jobs = self._jobs()[:1]
        write_run(tmp_path / "0", list(jobs[0].overrides), None, None, _scores(1, 1, 1), None)
        (record,) = records_for_jobs(jobs, find_runs(tmp_path))
        assert (record.method, record.sequence) == ("flow_chain", "v1")

    def test_unreadable_metrics_count_as_unfinished(self, tmp_path):
        folder = write_run(tmp_path / "0", ["+method=m"], "m", "v", None, None)
        (folder / "metrics.json").write_text("{not json")
        assert not read_run(folder).finished

    def test_canonical_overrides(self):
        assert canonical_overrides(["data.root='/a b'", 'data.sequence="x"', "+method=m"]) == (
            "data.root='/a b'",
            "data.sequence='x'",
            "+method='m'",
        )
        assert job_key(["data.video='0'"]) != job_key(["data.video=0"])
        assert job_key(["a=1", "b=2"]) == job_key(["b=2", "a=1"])
        with pytest.raises(ConfigError, match="sweep"):
            canonical_overrides(["data.seed=0,1"])


class TestMultirunCommand:
    def test_joblib_command_string(self):
        jobs = build_jobs(
            ["flow_chain", "omnimotion", "surgmotion"],
            synthetic_cases([0, 1, 2], ["easy", "medium", "hard"]),
            ["preset=fast"],
        )
        (block,) = product_blocks(jobs)
        argv = multirun_command(
            block,
            "/out/runs/launch-001",
            LaunchOptions(launcher="joblib", jobs=2, program=["python", "-m", "tapkit"]),
        )
        assert " ".join(argv) == (
            "python -m tapkit -m +method=flow_chain,omnimotion,surgmotion data=demo "
            "data.seed=0,1,2 data.difficulty=easy,medium,hard preset=fast "
            "hydra.sweep.dir=/out/runs/launch-001 hydra/launcher=joblib hydra.launcher.n_jobs=2"
        )

    def test_basic_and_submitit_launchers(self):
        block = {"+method": ["m"], "data": ["demo"]}
        basic = multirun_command(block, "/o", LaunchOptions(launcher="basic", program=["t"]))
        assert basic == ["t", "-m", "+method=m", "data=demo", "hydra.sweep.dir=/o"]
        slurm = multirun_command(
            block,
            "/o",
            LaunchOptions(
                launcher="submitit_slurm",
                jobs=4,
                program=["t"],
                hydra_overrides=["hydra.launcher.partition=gpu"],
            ),
        )
        assert slurm[-2:] == ["hydra/launcher=submitit_slurm", "hydra.launcher.partition=gpu"]
        assert not any("n_jobs" in a for a in slurm)
        with pytest.raises(ConfigError, match="launcher"):
            multirun_command(block, "/o", LaunchOptions(launcher="dask"))  # ray is known now

    def test_values_that_need_quotes_are_quoted(self):
        assert quote_value("seq_01") == "seq_01"
        assert quote_value("/data/My Data") == "'/data/My Data'"
        assert quote_value("a,b") == "'a,b'"
        assert quote_value("it's") == "'it\\'s'"
        for text in (
            "/x y,z",
            "it's",
            "a\\b",
            "end\\",
            "q\\'",
            "seq_01",
            "0",
            "01",
            "true",
            "1e3",
            "null",
        ):
            (parsed,) = canonical_overrides([f"data.root={quote_value(text)}"])
            assert parsed == f"data.root={text!r}"

    def test_missing_jobs_are_split_into_exact_product_blocks(self):
        jobs = build_jobs(["a", "b"], synthetic_cases([0, 1], ["easy", "hard"]))
        all_keys = {j.key for j in jobs}
        assert len(product_blocks(jobs)) == 1
        # one method done everywhere, plus one clip of the other: two blocks, each a product
        missing = [j for j in jobs if j.method == "b" and j.case.name != "synthetic_seed0_easy"]
        blocks = product_blocks(missing)
        covered = []
        for block in blocks:
            combos = [[]]
            for key, values in block.items():
                combos = [c + [f"{key}={v}"] for c in combos for v in values]
            covered += [job_key(c) for c in combos]
        assert sorted(map(sorted, covered)) == sorted(map(sorted, (j.key for j in missing)))
        assert len(covered) == len(set(covered)) and set(covered) <= all_keys

    def test_dataset_suites_list_every_clip(self, tmp_path):
        import pickle

        for name in ("seq_b", "7", "no_frames"):
            (tmp_path / "sm" / "data" / name / ("color" if name != "no_frames" else "x")).mkdir(
                parents=True
            )
        cases = surgicalmotion_cases(tmp_path / "sm")
        assert [c.name for c in cases] == ["7", "seq_b"]
        assert cases[0].overrides[2] == "data.sequence='7'"  # stays a string for Hydra
        with pytest.raises(ConfigError, match="nope"):
            surgicalmotion_cases(tmp_path / "sm", ["nope"])
        entry = {
            "video": np.zeros((2, 8, 8, 3), np.uint8),
            "points": np.zeros((1, 2, 2)),
            "occluded": np.zeros((1, 2), bool),
        }
        with open(tmp_path / "davis.pkl", "wb") as handle:
            pickle.dump({"bear": entry, "12": entry}, handle)
        cases = tapvid_cases(tmp_path / "davis.pkl")
        assert [c.name for c in cases] == ["bear", "12"]
        assert [c.overrides[2] for c in cases] == ["data.video='bear'", "data.video='12'"]

    def test_dry_run_numbers_launch_dirs_apart(self, tmp_path):
        jobs = build_jobs(["a"], synthetic_cases([0, 1], ["easy"]))
        missing = [jobs[0]] + [build_jobs(["b"], synthetic_cases([1], ["hard"]))[0]]
        (tmp_path / "launch-004").mkdir()
        commands = launch(missing, tmp_path, LaunchOptions(program=["t"]), dry_run=True)
        dirs = [a for argv in commands for a in argv if a.startswith("hydra.sweep.dir=")]
        assert dirs == [
            f"hydra.sweep.dir={tmp_path}/launch-005",
            f"hydra.sweep.dir={tmp_path}/launch-006",
        ]


# --- end to end, with a stand-in for `python -m tapkit` ---------------------------------------

_FAKE_APP = """
import json, os
from pathlib import Path
import hydra, numpy as np
from hydra.core.hydra_config import HydraConfig

SCORES = {"flow_chain": 0.6, "omnimotion": 0.7, "surgmotion": 0.9}

@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg):
    out = Path(HydraConfig.get().runtime.output_dir)
    method = HydraConfig.get().runtime.choices["method"]
    # Each tool term switched off (an ablation row) costs 0.05.
    off = sum(cfg.loss[t].value == 0 for t in ("mask", "rigidity", "long_term")) if "loss" in cfg else 0
    with open(os.environ["FAKE_TAPKIT_LOG"], "a") as log:
        log.write(f"{method} {cfg.data.seed} {cfg.data.difficulty} off={off}\\n")
    base = SCORES[method] - 0.1 * cfg.data.seed - 0.05 * off
    group = {k: base for k in ("average_jaccard", "average_pts_within_thresh",
                               "occlusion_accuracy")}
    name = f"synthetic_seed{cfg.data.seed}_{cfg.data.difficulty}"
    if cfg.get("fail_on") == f"{method}_{cfg.data.seed}":
        return None
    np.savez(out / "tracks.npz", tracks=np.zeros((2, 3, 2), np.float32),
             occluded=np.zeros((2, 3), bool), group=np.array([1, 0]))
    (out / "metrics.json").write_text(json.dumps({
        "method": method, "sequence": name, "tools": group, "tissue": group, "all": group,
        "protocol": {"name": "tapvid_first"}, "components": {}, "timing": {"total": 0.1}}))

main()
"""


@pytest.fixture
def fake_tapkit(tmp_path, monkeypatch):
    """A Hydra app with tapkit's run contract, and the file each job appends its name to."""
    app = tmp_path / "app"
    (app / "conf" / "data").mkdir(parents=True)
    (app / "conf" / "method").mkdir()
    (app / "fake_tapkit.py").write_text(_FAKE_APP)
    (app / "conf" / "config.yaml").write_text(
        textwrap.dedent("""\
        defaults:
          - _self_
          - data: demo
        preset: fast
        hydra:
          sweep:
            subdir: ${hydra.job.num}
          job:
            chdir: false
        """)
    )
    (app / "conf" / "data" / "demo.yaml").write_text("kind: demo\nseed: 0\ndifficulty: medium\n")
    for method in ("flow_chain", "omnimotion"):
        (app / "conf" / "method" / f"{method}.yaml").write_text(
            f"# @package _global_\ntracker: {method}\n"
        )
    # SurgMotion as Table III reads a run: a TTO tracker, its components and term weights;
    # the ablation rows are tapkit's own files.
    (app / "conf" / "method" / "surgmotion.yaml").write_text(
        textwrap.dedent("""\
        # @package _global_
        tracker: {name: tto}
        mask: {name: files}
        rigidity: {name: kmeans_arap}
        matcher: {name: sift}
        loss: {mask: {value: 100.0}, rigidity: {value: 100.0}, long_term: {value: 0.3}}
        """)
    )
    shutil.copytree(conf_dir() / "experiment" / "ablation", app / "conf" / "experiment" / "ablation")
    calls = tmp_path / "calls.txt"
    calls.touch()
    monkeypatch.setenv("FAKE_TAPKIT_LOG", str(calls))
    return [sys.executable, str(app / "fake_tapkit.py")], calls


def _bench(out: Path, methods: str, *extra: str) -> list[str]:
    return [
        "--methods",
        methods,
        "--suite",
        "synthetic",
        "--seeds",
        "0,1",
        "--difficulties",
        "easy",
        "--out",
        str(out),
        "--no-videos",
        *extra,
    ]


class TestEndToEnd:
    def test_runs_then_skips_finished_and_builds_tables(self, tmp_path, fake_tapkit, capsys):
        program, calls = fake_tapkit
        out = tmp_path / "bench"
        args = parse_args(_bench(out, "flow_chain,surgmotion", "--launcher", "basic"))
        assert run_benchmark(args, program=program) == 0
        assert sorted(calls.read_text().split("\n")[:-1]) == [
            "flow_chain 0 easy off=0",
            "flow_chain 1 easy off=0",
            "surgmotion 0 easy off=0",
            "surgmotion 1 easy off=0",
        ]
        job_dirs = sorted(p.parent for p in (out / "runs").rglob("metrics.json"))
        assert [p.relative_to(out / "runs").as_posix() for p in job_dirs] == [
            "launch-001/0",
            "launch-001/1",
            "launch-001/2",
            "launch-001/3",
        ]
        assert (job_dirs[0] / ".hydra" / "overrides.yaml").is_file()
        table1 = (out / "tables" / "table1_main.md").read_text()
        assert "| flow_chain | 2 | 55.0 | 55.0 | 55.0 |" in table1  # (0.6 + 0.5) / 2
        table2 = (out / "tables" / "table2_challenging.md").read_text()
        assert "synthetic_seed0_easy, synthetic_seed1_easy" in table2  # 0.6, 0.5 < 0.75
        for name in ("per_video.csv", "table1_main.csv", "table2_challenging.csv"):
            assert (out / "tables" / name).is_file()
        assert (out / "plots" / "per_video_average_jaccard.png").is_file()
        assert "Table I" in (out / "benchmark.md").read_text()
        assert "Table I" in capsys.readouterr().out

        # the same command again launches nothing; one more method launches only its runs
        assert run_benchmark(args, program=program) == 0
        assert len(calls.read_text().splitlines()) == 4
        more = parse_args(_bench(out, "flow_chain,omnimotion,surgmotion", "--launcher", "basic"))
        assert run_benchmark(more, program=program) == 0
        assert sorted(calls.read_text().splitlines()[4:]) == [
            "omnimotion 0 easy off=0",
            "omnimotion 1 easy off=0",
        ]
        assert (out / "runs" / "launch-002" / "1" / "metrics.json").is_file()
        # an interrupted run (no metrics.json) is the only one relaunched
        (out / "runs" / "launch-001" / "2" / "metrics.json").unlink()
        assert run_benchmark(more, program=program) == 0
        assert calls.read_text().splitlines()[6:] == ["surgmotion 0 easy off=0"]
        plan = json.loads((out / "bench.json").read_text())
        assert plan["unfinished"] == [] and len(plan["launched"]) == 1

    def test_ablations_add_table3_and_reuse_the_method_run(self, tmp_path, fake_tapkit):
        program, calls = fake_tapkit
        out = tmp_path / "bench"
        args = parse_args(
            _bench(out, "flow_chain,surgmotion", "--ablations", "--launcher", "basic", "--seeds", "0")
        )
        assert run_benchmark(args, program=program) == 0
        # flow_chain, surgmotion (= row "all") and the five other rows: seven runs, not eight
        assert sorted(calls.read_text().splitlines()) == sorted(
            ["flow_chain 0 easy off=0", "surgmotion 0 easy off=0"]
            + [f"surgmotion 0 easy off={n}" for n in (3, 2, 1, 1, 1)]
        )
        table3 = (out / "tables" / "table3_ablation.md").read_text().splitlines()
        rows = [line for line in table3 if line.startswith("| ✓") or line.startswith("| –")]
        # the paper's order; each row is one run; tools AJ = 90 - 5 per term off
        assert [r.split("|")[1:5] for r in rows] == [
            [" – ", " – ", " – ", " 1 "],
            [" ✓ ", " – ", " – ", " 1 "],
            [" ✓ ", " ✓ ", " – ", " 1 "],
            [" ✓ ", " – ", " ✓ ", " 1 "],
            [" – ", " ✓ ", " ✓ ", " 1 "],
            [" ✓ ", " ✓ ", " ✓ ", " 1 "],
        ]
        assert [float(r.split("|")[5]) for r in rows] == [75.0, 80.0, 85.0, 85.0, 85.0, 90.0]
        assert (out / "tables" / "table3_ablation.csv").is_file()
        # Table I keeps the methods' own runs only
        table1 = (out / "tables" / "table1_main.md").read_text()
        assert "| surgmotion | 1 | 90.0 |" in table1
        # rerunning (or asking for a subset of rows) launches nothing
        assert run_benchmark(args, program=program) == 0
        fewer = parse_args(_bench(out, "flow_chain", "--ablations", "none,all", "--seeds", "0",
                                  "--launcher", "basic"))
        assert run_benchmark(fewer, program=program) == 0
        assert len(calls.read_text().splitlines()) == 7

    def test_unknown_ablation_row_is_a_clear_error(self, tmp_path):
        args = parse_args(_bench(tmp_path / "b", "surgmotion", "--ablations", "mask,nope"))
        with pytest.raises(ConfigError, match="(?s)nope.*choose from none, mask"):
            run_benchmark(args)

    def test_joblib_launcher_runs_the_sweep(self, tmp_path, fake_tapkit):
        program, calls = fake_tapkit
        out = tmp_path / "bench"
        args = parse_args(
            _bench(out, "flow_chain,surgmotion", "--launcher", "joblib", "--jobs", "2")
        )
        assert run_benchmark(args, program=program) == 0
        assert len(calls.read_text().splitlines()) == 4
        assert len(list((out / "runs" / "launch-001").glob("*/metrics.json"))) == 4

    def test_failed_runs_are_listed_and_give_status_1(self, tmp_path, fake_tapkit):
        program, calls = fake_tapkit
        out = tmp_path / "bench"
        # the stand-in, like tapkit on a TapkitError, ends this job without metrics.json
        args = parse_args(
            _bench(out, "flow_chain,omnimotion", "--launcher", "basic", "+fail_on=omnimotion_1")
        )
        assert run_benchmark(args, program=program) == 1
        # the runs that did finish are still tabulated; the other one is listed as unfinished
        table1 = (out / "tables" / "table1_main.md").read_text()
        assert "| flow_chain | 2 |" in table1 and "| omnimotion | 1 |" in table1
        plan = json.loads((out / "bench.json").read_text())
        assert [job[:3] for job in plan["unfinished"]] == [
            ["+method=omnimotion", "data=demo", "data.seed=1"]
        ]

    def test_unknown_method_fails_the_launch_with_status_1(self, tmp_path, fake_tapkit):
        program, calls = fake_tapkit
        out = tmp_path / "bench"
        args = parse_args(_bench(out, "flow_chain,nope", "--launcher", "basic"))
        # Hydra composes every job of a sweep before running any: nothing runs
        assert run_benchmark(args, program=program) == 1
        assert calls.read_text() == ""
        assert len(json.loads((out / "bench.json").read_text())["unfinished"]) == 4

    def test_dry_run_prints_and_launches_nothing(self, tmp_path, fake_tapkit, capsys):
        program, calls = fake_tapkit
        args = parse_args(
            _bench(
                tmp_path / "bench",
                "flow_chain",
                "--dry-run",
                "trainer=cpu",
                "hydra.launcher.n_jobs=1",
            )
        )
        assert run_benchmark(args, program=program) == 0
        printed = capsys.readouterr().out
        assert "data.seed=0,1 data.difficulty=easy trainer=cpu hydra.sweep.dir=" in printed
        assert printed.rstrip().endswith("hydra/launcher=joblib hydra.launcher.n_jobs=1")
        assert calls.read_text() == "" and not (tmp_path / "bench" / "runs").exists()


def test_comparison_videos_put_methods_side_by_side(fake_runs, tmp_path):
    records = find_runs(fake_runs)
    frames = np.zeros((3, 32, 48, 3), np.uint8)
    for record in records:
        np.savez(
            record.run_dir / "tracks.npz",
            tracks=np.full((2, 3, 2), 10.0, np.float32),
            occluded=np.zeros((2, 3), bool),
            group=np.array([1, 0]),
        )
    written = comparison_videos(
        records,
        tmp_path / "compare",
        codec="mp4v",
        load_clip=lambda run_dir: Clip("v", frames, fps=5.0),
    )
    assert sorted(written) == ["v1", "v2", "v3"]
    assert written["v1"]["width"] == 2 * 48 and written["v1"]["frames"] == 3
    assert (tmp_path / "compare" / "v1.mp4").is_file()
