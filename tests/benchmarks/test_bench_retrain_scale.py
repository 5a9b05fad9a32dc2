"""bench_retrain_scale: the README's retraining commands on a repeated real week, end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.benchmarks.loader import load_benchmark

REPO = Path(__file__).resolve().parents[2]


def test_the_season_repeats_the_week_in_time_and_mmsis_thinned_to_the_interval() -> None:
    bench = load_benchmark("bench_retrain_scale")
    one = bench.season(1, 1, 180)
    two = bench.season(2, 3, 180)
    assert two.get_column("mmsi").n_unique() == 3 * one.get_column("mmsi").n_unique()
    assert two.height == 6 * one.height  # every copy thinned the same way
    slots = one.with_columns(slot=one.get_column("t_s") // 180)
    assert slots.select(["mmsi", "slot"]).is_duplicated().sum() == 0  # one report per 180 s


def test_the_benchmark_runs_prepare_train_export_and_writes_its_report(tmp_path: Path) -> None:
    out = tmp_path / "report"
    proc = subprocess.run(
        [
            sys.executable, str(REPO / "benchmarks" / "bench_retrain_scale.py"), "--weeks", "1",
            "--fleets", "1", "--work", str(tmp_path / "work"), "--out", str(out),
            "--train-args", "--preset smoke --ensemble 1", "--no-evaluate",
        ],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.with_suffix(".json").read_text())
    assert set(doc["stages"]) == {"prepare", "train", "export"}
    assert all(s["returncode"] == 0 and s["peak_rss_gib"] > 0 for s in doc["stages"].values())
    assert doc["train_log"]["split"]["kind"] == "time"
    assert "Time and memory only, not accuracy" in out.with_suffix(".md").read_text()
