"""The open-loop service benchmark end to end: real Redis, `vts serve`, the report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.benchmarks.loader import REPO


@pytest.mark.redis
def test_one_short_run_writes_the_report(tmp_path: Path) -> None:
    out = tmp_path / "open-loop"
    run = subprocess.run(
        [sys.executable, "benchmarks/bench_service_open_loop.py", "--workers", "1",
         "--rates", "20", "--repeats", "1", "--seconds", "1.5", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    result = json.loads((out / "bench-service-open-loop.json").read_text())
    (part,) = result["runs"]["1"]["20.0"]
    assert part["errors"] == 0 and part["requests"] > 5
    assert 0 < part["p50_ms"] <= part["p99_ms"] <= part["max_ms"]
    assert part["ingest_reports_per_s"] > 0
    md = (out / "bench-service-open-loop.md").read_text()
    assert "| 1 | 20.0 |" in md
