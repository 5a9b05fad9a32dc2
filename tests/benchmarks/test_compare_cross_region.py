"""compare_cross_region: the mean over the seeds both designs have, ratios and relative changes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.benchmarks.loader import load_benchmark

REPO = Path(__file__).resolve().parents[2]


def _cross_region(path: Path, seeds: dict[int, list[float]]) -> Path:
    rmse = {f"CNN-PPO seed {s}": v for s, v in seeds.items()}
    rmse["prior gate"] = [3.0, 6.0, 9.0, 12.0]
    doc = {
        "rotations": [
            {
                "rotation": "holdout-A",
                "n_samples": 10,
                "best_prior_km": [2.0, 4.0, 6.0, 8.0],
                "rmse_km": rmse,
            }
        ]
    }
    path.write_text(json.dumps(doc))
    return path


def test_compares_the_seeds_both_designs_have(tmp_path: Path) -> None:
    before = _cross_region(
        tmp_path / "b.json", {0: [2.0, 4.0, 6.0, 8.0], 3: [2.2, 4.4, 6.6, 8.8], 9: [9.0] * 4}
    )
    after = _cross_region(tmp_path / "a.json", {0: [1.9, 3.8, 5.7, 7.6], 3: [2.0, 4.0, 6.0, 8.0]})
    for tag, ratios in (("before", [1.1, 1.0, 1.0, 1.0]), ("after", [1.0, 0.9, 0.9, 0.9])):
        folder = tmp_path / tag
        folder.mkdir()
        for seed in (0, 3):
            run = {"samples": 10, "ratio_to_best_baseline": ratios, "rmse_km": {}}
            run["rmse_km"]["cnn_ppo (API)"] = [r * 2.0 for r in ratios]
            (folder / f"A_file-s{seed}.json").write_text(json.dumps(run))
        (folder / "A_file-s0-other-arm.json").write_text("{}")  # not a seed run: ignored
    out = tmp_path / "cmp"
    subprocess.run(
        [
            sys.executable,
            str(REPO / "benchmarks" / "compare_cross_region.py"),
            "--before", str(before), "--after", str(after),
            "--judged-before", str(tmp_path / "before"), "--judged-after", str(tmp_path / "after"),
            "--out", str(out), "--title", "T", "--intro", "why",
        ],
        check=True,
        capture_output=True,
    )  # fmt: skip
    doc = json.loads(out.with_suffix(".json").read_text())
    (row,) = doc["rotations"]
    assert row["seeds"] == [0, 3]  # seed 9 is only in the first design
    assert row["before_rmse_km"] == pytest.approx([2.1, 4.2, 6.3, 8.4])
    assert row["after_ratio"] == pytest.approx([0.975, 0.975, 0.975, 0.975])
    assert row["relative_change"] == pytest.approx([1.95 / 2.1 - 1.0] * 4)
    assert doc["mean_relative_change"] == pytest.approx(1.95 / 2.1 - 1.0)
    (judged,) = doc["judged"]
    assert judged["held_out"] == "A_file" and judged["seeds"] == [0, 3]
    assert judged["relative_change"] == pytest.approx([1.0 / 1.1 - 1.0, -0.1, -0.1, -0.1])
    text = out.with_suffix(".md").read_text()
    assert text.startswith("# T\n\nwhy\n") and "holdout-A" in text


def test_the_gate_is_its_mean_over_seeds_even_without_a_seed_0_row(tmp_path: Path) -> None:
    module = load_benchmark("compare_cross_region")
    doc = json.loads(_cross_region(tmp_path / "d.json", {1: [2.0] * 4}).read_text())
    rot = doc["rotations"][0]
    del rot["rmse_km"]["prior gate"]  # fitted at seeds 1, 4, 7: no seed-0 row
    rot["prior_gate"] = {"rmse_km_mean": [5.0, 6.0, 7.0, 8.0]}
    (tmp_path / "d.json").write_text(json.dumps(doc))
    entry = module.load_cross_region([tmp_path / "d.json"])["holdout-A"]
    assert entry["gate"].tolist() == [5.0, 6.0, 7.0, 8.0]
