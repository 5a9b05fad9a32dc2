"""bench_learning_curve: `vts train` at several fit-window caps, each read back from its own log."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.benchmarks.loader import load_benchmark
from tests.training.cnn_ppo_data import build_dataset

REPO = Path(__file__).resolve().parents[2]


def test_the_curve_trains_at_each_cap_and_reports_what_each_run_used(tmp_path: Path) -> None:
    ds = build_dataset(tmp_path)
    out = tmp_path / "report"
    proc = subprocess.run(
        [
            sys.executable, str(REPO / "benchmarks" / "bench_learning_curve.py"), "--data",
            str(ds.root), "--sizes", "40,0", "--seeds", "2", "--work", str(tmp_path / "work"),
            "--out", str(out), "--train-args", "--preset smoke --ensemble 1 --threads 1",
        ],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.with_suffix(".json").read_text())
    capped, whole = doc["runs"]
    assert (capped["size"], whole["size"]) == (40, 0)
    assert capped["fit_windows"] == [40]  # the cap, as the run's own log states it
    assert whole["fit_windows"][0] > 40  # no cap: every fit window the preset allows
    for run in (capped, whole):
        log = json.loads((tmp_path / "work" / f"n{run['size']}-s2" / "train_log.json").read_text())
        assert run["ratio"] == [
            round(float(x), 4) for x in log["test"]["cnn_ppo_over_best_baseline"]
        ]
    assert [row["seeds"] for row in doc["summary"]] == [1, 1]
    assert f"| 40 | {capped['fit_voyages']} | 40 |" in out.with_suffix(".md").read_text()


def test_the_curve_by_voyages_trains_on_that_many_voyages(tmp_path: Path) -> None:
    ds = build_dataset(tmp_path)
    out = tmp_path / "report"
    proc = subprocess.run(
        [
            sys.executable, str(REPO / "benchmarks" / "bench_learning_curve.py"), "--data",
            str(ds.root), "--by", "voyages", "--sizes", "6", "--seeds", "2", "--work",
            str(tmp_path / "work"), "--out", str(out), "--train-args",
            "--preset smoke --ensemble 1 --threads 1",
        ],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run,) = json.loads(out.with_suffix(".json").read_text())["runs"]
    assert run["fit_voyages"] == 6 and "--max-fit-voyages 6" in proc.stderr
    assert "`--max-fit-voyages`" in out.with_suffix(".md").read_text()


def test_the_summary_averages_seeds_and_keeps_failed_sizes_visible() -> None:
    bench = load_benchmark("bench_learning_curve")
    runs = [
        {"size": 10, "seed": s, "returncode": 0, "fit_windows": [10], "training_time_s": 2.0,
         "rmse_km": [1.0 + s, 2.0, 3.0, 4.0], "ratio": [0.5, 0.6, 0.7, 0.8]}
        for s in (0, 2)
    ] + [{"size": 20, "seed": 0, "returncode": 1, "stderr_tail": []}]  # fmt: skip
    ten, twenty = bench.summarise(runs, [10, 20])
    assert ten["seeds"] == 2 and ten["rmse_km_mean"][0] == 2.0
    assert abs(ten["rmse_km_sd"][0] - 1.414) < 1e-3
    assert twenty == {"size": 20, "seeds": 0}
