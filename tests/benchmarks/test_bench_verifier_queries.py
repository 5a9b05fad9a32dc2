"""The verifier-reads benchmark's worker on a small forecast log: both reads time and agree."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.benchmarks.loader import REPO, load_benchmark


def test_worker_times_both_reads_on_a_small_log(monkeypatch: pytest.MonkeyPatch) -> None:
    bench = load_benchmark("bench_verifier_queries")
    monkeypatch.setattr(bench, "VESSELS", 20)
    monkeypatch.setattr(bench, "PER_VESSEL", (30,))
    out = bench.worker(Path(REPO), 1)
    figures = out["figures"]
    assert set(figures) == {"next_due_ms_30", "pending_ms_30", "pending_rows_30"}
    assert figures["next_due_ms_30"] > 0 and figures["pending_ms_30"] > 0
    # One forecast every 10 minutes, verified as its points came true: nothing is due now.
    assert figures["pending_rows_30"] == 0
