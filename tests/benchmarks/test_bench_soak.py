"""CI's 30-second version of the soak benchmark: a real uvicorn, real reports, no error."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent.parent


@pytest.mark.slow
@pytest.mark.redis
def test_soak_30_seconds_without_errors(tmp_path: Path) -> None:
    out = tmp_path / "bench-soak"
    run = subprocess.run(
        [sys.executable, "benchmarks/bench_soak.py", "--seconds", "30", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["error_responses"] == 0, result["error_samples"]
    assert result["setup"]["store"] == "redis"
    kinds = result["requests"]
    assert set(kinds) == {"ingest_batch", "forecast_one", "forecast_batch", "track", "forecast_log"}
    assert all(k["requests"] > 0 for k in kinds.values())
    assert result["ingested"]["accepted"] > 5_000
    assert result["forecast_log"]["dropped"] == 0
    assert result["forecast_log"]["written"] > 0
    assert "Error responses: 0 of" in out.with_suffix(".md").read_text()
