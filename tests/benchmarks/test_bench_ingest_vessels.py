"""The ingest benchmark by vessels per batch runs end to end on real Redis and reports its table."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent.parent


@pytest.mark.redis
def test_two_labelled_runs_of_one_tree_and_the_report(tmp_path: Path) -> None:
    out = tmp_path / "ingest"
    run = subprocess.run(
        [sys.executable, "benchmarks/bench_ingest_vessels.py", "--trees", ".", ".",
         "--labels", "a", "b", "--rounds", "1", "--repeats", "2", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    result = json.loads((out / "bench-ingest-vessels.json").read_text())
    assert set(result["median_us_per_report"]) == {"a", "b"}
    for label in ("a", "b"):
        figures = result["median_us_per_report"][label]
        assert set(figures) == {"500x1", "50x10", "5x100"}
        assert all(0 < v < 10_000 for v in figures.values())
    md = (out / "bench-ingest-vessels.md").read_text()
    assert "| 500 vessels x 1 report(s) |" in md and "last / first" in md
