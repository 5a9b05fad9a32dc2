"""The live verifier's database reads as the forecast log grows.

Every second the verifier asks, for the vessels that reported, when each one's next logged
point falls due (``next_due_by_vessel``) and, for those with points due, their pending forecasts
(``pending_forecasts``; :mod:`service.verification`). The log keeps 7 days of forecasts, almost
all of them verified long ago. Per tree (``--trees``, the trees alternating, each in a fresh
process: :func:`benchmarks.alternate.tree_benchmark`) this builds a SQLite forecast log with the
tree's own schema (``Base.metadata.create_all``: its indexes) of 1,000 vessels with
``--per-vessel`` forecasts each, one every 10 minutes back from now (so all but the last 4 h
verified), then times, median of ``--repeats``, the two reads for all 1,000 vessels as the
verifier makes them, due by now (the rows or objects they return included; a tree whose
``pending_forecasts`` takes no ``due_by`` reads every pending forecast, as it did).

    .venv/bin/python benchmarks/bench_verifier_queries.py --trees /tmp/before . \\
        --labels before after --out reports/bench-verifier-queries
"""

from __future__ import annotations

import inspect
import os
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.alternate import save_comparison, tree_benchmark  # noqa: E402

VESSELS = 1000
#: Forecasts per vessel measured (one every 10 minutes: 144 a day).
PER_VESSEL = (144, 1008)


def worker(tree: Path, repeats: int) -> dict[str, Any]:
    """In a fresh process with ``tree`` first on the path: ms per read by log size."""
    sys.path.insert(0, str(tree))
    from sqlalchemy import create_engine, insert
    from sqlalchemy.orm import Session

    import service.db.repository as repo
    from service.db.models import Base, ForecastLogEntry

    assert Path(repo.__file__).is_relative_to(tree), repo.__file__
    now = datetime.now(UTC).replace(microsecond=0)
    mmsis = [212_000_000 + v for v in range(VESSELS)]
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="vts-verifier-") as tmp:
        for per_vessel in PER_VESSEL:
            engine = create_engine(f"sqlite:///{tmp}/log-{per_vessel}.sqlite3")
            Base.metadata.create_all(engine)
            rows = []
            for k in range(per_vessel):
                origin = now - timedelta(minutes=10 * (k + 1))
                age_h = (now - origin).total_seconds() / 3600
                scored = min(4, int(age_h))  # points 1..4 h after the origin, verified
                points = [
                    {
                        "horizon_h": h,
                        "timestamp": (origin + timedelta(hours=h)).isoformat(),
                        "lat": 40.0,
                        "lon": -70.0,
                        "radius90_km": 5.0,
                    }
                    for h in range(1, 5)
                ]
                rows += [
                    {
                        "mmsi": m,
                        "origin_time": origin,
                        "origin_lat": 40.0,
                        "origin_lon": -70.0,
                        "horizon_h": 4,
                        "points": points,
                        "method": "cnn-ppo",
                        "model_version": "bench",
                        "model_id": None,
                        "history_h": 10.0,
                        "issued_at": origin,
                        "scored_h": scored,
                    }
                    for m in mmsis
                ]
            with Session(engine) as session, session.begin():
                for lo in range(0, len(rows), 20_000):
                    session.execute(insert(ForecastLogEntry), rows[lo : lo + 20_000])
            del rows
            # The verifier's filter where the tree has one: points due by now.
            takes_due_by = "due_by" in inspect.signature(repo.pending_forecasts).parameters
            due_ms, pending_ms = [], []
            for _ in range(repeats):
                with Session(engine) as session:
                    start = time.perf_counter()
                    due = repo.next_due_by_vessel(session, mmsis=mmsis)
                    due_ms.append(1e3 * (time.perf_counter() - start))
                    start = time.perf_counter()
                    kwargs = {"due_by": now} if takes_due_by else {}
                    pending = repo.pending_forecasts(session, mmsis=mmsis, **kwargs)
                    pending_ms.append(1e3 * (time.perf_counter() - start))
                assert len(due) == VESSELS
            out[f"next_due_ms_{per_vessel}"] = statistics.median(due_ms)
            out[f"pending_ms_{per_vessel}"] = statistics.median(pending_ms)
            out[f"pending_rows_{per_vessel}"] = len(pending)
            engine.dispose()
    return {"tree": str(tree), "load_average_1m": os.getloadavg()[0], "figures": out}


def main() -> int:
    parsed = tree_benchmark(
        __file__,
        __doc__.split("\n\n")[0],
        worker,
        default_out=ROOT / "reports" / "bench-verifier-queries",
        default_repeats=5,
    )
    if parsed is None:
        return 0
    args, labels, results, loads = parsed
    runs = {label: [r["figures"] for r in rs] for label, rs in zip(labels, results, strict=True)}
    result, median = save_comparison(args, "bench_verifier_queries", runs, loads)
    command = result["command"]
    lines = [
        "# The live verifier's reads by forecast-log size (SQLite)",
        "",
        f"Measured {result['measured_at']} with `{command}` (what is measured: the program's "
        f"docstring). Median of {args.repeats} reads per run, then over {args.rounds} rounds, "
        "the trees alternating. 1-minute load average at each run's start: "
        f"{', '.join(f'{x:.1f}' for x in loads)} (2 cores).",
        "",
        "| forecasts in the log (1,000 vessels) | read | "
        + " | ".join(labels)
        + (" | last / first |" if len(labels) > 1 else " |"),
        "| --- | --- | "
        + " | ".join("---" for _ in labels)
        + (" | --- |" if len(labels) > 1 else " |"),
    ]
    for per_vessel in PER_VESSEL:
        for key, what in (
            ("next_due_ms", "next due per vessel"),
            ("pending_ms", "pending forecasts"),
        ):
            k = f"{key}_{per_vessel}"
            cells = [f"{median[label][k]:,.1f} ms" for label in labels]
            ratio = (
                f" | {median[labels[-1]][k] / median[labels[0]][k]:.2f} |"
                if len(labels) > 1
                else " |"
            )
            lines.append(f"| {VESSELS * per_vessel:,} | {what} | " + " | ".join(cells) + ratio)
    lines += [
        "",
        "Pending forecasts returned: "
        + "; ".join(
            f"{label} "
            + ", ".join(f"{median[label][f'pending_rows_{p}']:,.0f}" for p in PER_VESSEL)
            for label in labels
        )
        + " (per log size).",
    ]
    (args.out / "bench-verifier-queries.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
