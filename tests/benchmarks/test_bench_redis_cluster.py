"""bench_redis_cluster on one round: both setups measured, every figure written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.bench_redis_cluster import FIGURES

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.redis
def test_measures_a_plain_redis_and_a_cluster(tmp_path: Path) -> None:
    small = ["--rounds", "1", "--repeats", "1", "--out", str(tmp_path)]
    run = subprocess.run(
        [sys.executable, "benchmarks/bench_redis_cluster.py", *small],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads((tmp_path / "bench-redis-cluster.json").read_text())
    assert set(result["runs"]) == {"plain Redis", "Redis Cluster, 3 nodes"}
    for (figures,) in result["runs"].values():
        assert set(figures) == {key for key, _, _ in FIGURES}
        assert all(value > 0 for value in figures.values()), figures
    text = (tmp_path / "bench-redis-cluster.md").read_text()
    assert all(what in text for _, what, _ in FIGURES)
