"""profile_forecast on a few requests and one cold batch: every section, and the phases table."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.redis
def test_profiles_singles_and_the_cold_batch_with_its_phases(tmp_path: Path) -> None:
    out = tmp_path / "profile.txt"
    small = ["--requests", "6", "--vessels", "3", "--batches", "1", "--top", "5"]
    run = subprocess.run(
        [sys.executable, "benchmarks/profile_forecast.py", *small, "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    text = out.read_text()
    for heading in ("## uncached: 6 requests", "## cached: 6 requests", "## cold 1,000-vessel"):
        assert heading in text
    assert "back to back" in text
    phases = text[text.index("| phase (profiler off) |") :].splitlines()[2:6]
    names = [row.split("|")[1].strip() for row in phases]
    assert names[:3] == ["lookup", "compute", "write-back"]
    assert all(float(row.split("|")[2]) >= 0 for row in phases[:3])
