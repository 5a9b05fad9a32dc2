"""The window-reads benchmark's worker on a small fleet: real Redis, every figure measured."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.benchmarks.loader import REPO, load_benchmark


@pytest.mark.redis
def test_worker_measures_every_figure_on_a_small_fleet(monkeypatch: pytest.MonkeyPatch) -> None:
    bench = load_benchmark("bench_window_reads")
    monkeypatch.setattr(bench, "VESSELS", 40)
    figures = bench.worker(Path(REPO), 1)["figures"]
    assert set(figures) == {key for key, _, _ in bench.FIGURES}
    assert all(v > 0 for v in figures.values()), figures
    # A 10 h window at 300 s slots: 121-122 records of 21 bytes, with its generation hash.
    assert 2_541 < figures["bytes_per_vessel"] < 8_000
