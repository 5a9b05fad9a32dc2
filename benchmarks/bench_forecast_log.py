"""Forecast-log capacity: how fast the writer's batched inserts go and what a row costs on disk.

For SQLite (a temporary file) and PostgreSQL (a temporary database on 127.0.0.1:5432, dropped
afterwards), inserts ``--rows`` forecasts shaped like the service's (4 points) through the
repository in batches of the writer's size (1,000), then measures the query of one vessel's
forecasts by origin time, and on PostgreSQL the table's size with its indexes per row.

    .venv/bin/python benchmarks/bench_forecast_log.py   # reports/bench-forecast-log.{md,json}
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import secrets
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sqlalchemy import text  # noqa: E402

from service.db import repository as repo  # noqa: E402
from service.db.migrate import open_database  # noqa: E402

T0 = datetime(2020, 6, 30, tzinfo=UTC)
BATCH = 1_000
VESSELS = 500


def records(n: int) -> list[repo.ForecastRecord]:
    """``n`` forecasts of ``VESSELS`` vessels, one a second, four hourly points each."""
    out = []
    for i in range(n):
        origin = T0 + timedelta(seconds=i)
        out.append(
            repo.ForecastRecord(
                mmsi=367_000_000 + i % VESSELS,
                origin_time=origin,
                origin_lat=40.1234567,
                origin_lon=-74.1234567,
                points=tuple(
                    {
                        "horizon_h": k,
                        "timestamp": (origin + timedelta(hours=k)).strftime("%Y-%m-%dT%H:%M:%SZ"),
                        "lat": 40.1234567 + 0.01 * k,
                        "lon": -74.1234567 - 0.01 * k,
                    }
                    for k in range(1, 5)
                ),
                method="cnn-ppo",
                model_version="cnn-ppo-2026-12-13",
                history_h=10.0,
                issued_at=origin,
            )
        )
    return out


def measure(url: str, rows: list[repo.ForecastRecord]) -> dict[str, Any]:
    """Insert rate, query latency and (PostgreSQL) bytes per row."""
    db = open_database(url)
    try:
        start = time.perf_counter()
        for i in range(0, len(rows), BATCH):
            with db.session() as s:
                repo.insert_forecasts(s, records=rows[i : i + BATCH])
        insert_s = time.perf_counter() - start
        query_ms = []
        for k in range(50):
            t = time.perf_counter()
            with db.session() as s:
                got = repo.forecasts_for_vessel(s, mmsi=367_000_000 + k, since=T0)
            query_ms.append((time.perf_counter() - t) * 1000)
            assert len(got) == 100
        query_ms.sort()
        result: dict[str, Any] = {
            "rows": len(rows),
            "insert_rows_per_s": len(rows) / insert_s,
            "query_100_rows_p50_ms": query_ms[len(query_ms) // 2],
            "query_100_rows_max_ms": query_ms[-1],
        }
        if db.engine.dialect.name == "postgresql":
            with db.engine.connect() as c:
                size = c.execute(text("SELECT pg_total_relation_size('forecast_log')")).scalar()
            result["bytes_per_row_with_indexes"] = int(size or 0) / len(rows)
        return result
    finally:
        db.dispose()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, default=50_000)
    parser.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-forecast-log")
    args = parser.parse_args(argv)
    rows = records(args.rows)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        results["sqlite"] = measure(f"sqlite:///{tmp}/log.sqlite3", rows)
    import psycopg
    from psycopg import sql

    name = f"vts_bench_{secrets.token_hex(4)}"
    admin = "host=127.0.0.1 port=5432 user=postgres dbname=postgres"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
    try:
        results["postgresql"] = measure(
            f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}", rows
        )
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(sql.SQL("DROP DATABASE {} WITH (FORCE)").format(sql.Identifier(name)))
    soak = ROOT / "reports" / "bench-soak.json"
    rate = None
    if soak.is_file():
        s = json.loads(soak.read_text())
        rate = (s["forecast_log"]["written"] or 0) / s["setup"]["duration_s"]
    week_rows = rate * 7 * 86_400 if rate else None
    bpr = results["postgresql"]["bytes_per_row_with_indexes"]
    out = {
        "benchmark": "bench_forecast_log",
        "command": "python benchmarks/bench_forecast_log.py " + " ".join(argv or sys.argv[1:]),
        "when": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "batch_rows": BATCH,
        "results": results,
        "soak_forecasts_per_s": rate,
        "seven_day_rows_at_soak_rate": week_rows,
        "seven_day_gib_at_soak_rate": week_rows * bpr / 2**30 if week_rows else None,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(out, indent=2) + "\n")
    lines = [
        "# Forecast log capacity",
        "",
        f"Command: `{out['command']}` ({out['when']}, Python {out['machine']['python']}, "
        f"{out['machine']['cpus']} CPUs, shared). Written by `benchmarks/bench_forecast_log.py`.",
        "",
        f"{args.rows} forecasts (4 points each, {VESSELS} vessels) inserted through the "
        f"repository in batches of {BATCH} (the writer's batch size), then 50 queries of 100 "
        "forecasts of one vessel by origin time.",
        "",
        "| backend | insert rows/s | query p50 ms | query max ms | bytes/row with indexes |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for backend, r in results.items():
        bytes_row = r.get("bytes_per_row_with_indexes")
        lines.append(
            f"| {backend} | {r['insert_rows_per_s']:.0f} | {r['query_100_rows_p50_ms']:.2f} | "
            f"{r['query_100_rows_max_ms']:.2f} | "
            f"{'-' if bytes_row is None else f'{bytes_row:.0f}'} |"
        )
    if week_rows:
        lines += [
            "",
            f"At the soak benchmark's rate ({rate:.0f} forecasts/s, `reports/bench-soak.json`), "
            f"7 days of retention hold {week_rows / 1e6:.0f} million rows, about "
            f"{out['seven_day_gib_at_soak_rate']:.0f} GiB on PostgreSQL.",
        ]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
