"""bench_cold_batch on one round of one batch: a real server answers, every figure is written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.bench_cold_batch import FIGURES

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.redis
def test_measures_the_cold_batch_through_a_server_and_the_writer(tmp_path: Path) -> None:
    small = ["--rounds", "1", "--repeats", "1", "--labels", "this", "--out", str(tmp_path)]
    run = subprocess.run(
        [sys.executable, "benchmarks/bench_cold_batch.py", *small],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads((tmp_path / "bench-cold-batch.json").read_text())
    (figures,) = result["runs"]["this"]
    assert set(figures) == {key for key, _, _ in FIGURES}
    assert all(value > 0 for value in figures.values()), figures
    assert figures["warm_ms"] < figures["alone_ms"]  # every warm answer comes from the cache
    text = (tmp_path / "bench-cold-batch.md").read_text()
    assert all(what in text for _, what, _ in FIGURES)
