"""compare_open_loop: every repeat of every run of a setup pooled per (workers, rate)."""

from __future__ import annotations

import json
from pathlib import Path

from tests.benchmarks.loader import load_benchmark


def _run(folder: Path, p99s: dict[str, list[float]], load: float) -> Path:
    """A run folder as bench_service_open_loop writes it (only the fields the comparison reads)."""

    def repeat(p99: float) -> dict[str, float]:
        return {
            "p50_ms": p99 / 10,
            "p90_ms": p99 / 2,
            "p99_ms": p99,
            "max_ms": 2 * p99,
            "requests_per_s": 50.0,
            "server_cpu_share": 0.4,
            "errors": 0,
        }

    folder.mkdir(parents=True)
    doc = {
        "command": "python benchmarks/bench_service_open_loop.py --workers 1",
        "load_average_start": load,
        "load_average_end": load + 0.1,
        "runs": {"1": {rate: [repeat(p) for p in values] for rate, values in p99s.items()}},
    }
    (folder / "bench-service-open-loop.json").write_text(json.dumps(doc))
    return folder


def test_pools_the_repeats_of_every_run_and_takes_the_median(tmp_path: Path) -> None:
    compare = load_benchmark("compare_open_loop")
    before = [
        _run(tmp_path / "b1", {"50.0": [100.0, 120.0], "200.0": [150.0, 130.0]}, 0.5),
        _run(tmp_path / "b2", {"50.0": [80.0, 140.0], "200.0": [140.0, 160.0]}, 0.6),
    ]
    after = [
        _run(tmp_path / "a1", {"50.0": [40.0, 60.0], "200.0": [70.0, 50.0]}, 0.5),
        _run(tmp_path / "a2", {"50.0": [50.0, 70.0], "200.0": [60.0, 80.0]}, 0.7),
    ]
    result = compare.compare(before, after, ["in api", "worker"])
    (low, high) = result["rows"]
    assert (low["workers"], low["rate"], high["rate"]) == (1, 50.0, 200.0)
    assert low["before"]["p99_ms"] == 110.0 and low["after"]["p99_ms"] == 55.0
    assert low["ratio"]["p99_ms"] == 0.5
    assert sorted(low["before"]["p99_runs"]) == [80.0, 100.0, 120.0, 140.0]
    assert high["before"]["p99_ms"] == 145.0 and high["after"]["p99_ms"] == 65.0
    text = compare.markdown(result)
    assert "| 1 | 50 |" in text and "110.0 / 55.0 (0.50)" in text and "0.5-0.6" in text
