"""Client CPU of the Redis window store's ingest by how many vessels a batch spans.

A 500-report batch of the service benchmark's issue load holds one report each of about 500
vessels, a real day's 10,000-report batch many reports each of a few hundred. What the API
process spends per report in ``RedisWindowStore.ingest`` (packing the script calls, parsing
their replies) depends on the calls per batch, so this measures 500-report batches spanning
500, 50 and 5 vessels (1, 10 and 100 reports each), as this process's CPU time
(``time.process_time``) per report, median of ``--repeats`` batches; Redis's own CPU is not
included. Real Redis on 127.0.0.1:6379, a private key prefix removed afterwards.

Each tree (``--trees``: checkouts or exports of the repository, e.g. before and after a change)
is measured in its own fresh process, the trees alternating for ``--rounds`` rounds; a figure is
the median over the rounds.

    .venv/bin/python benchmarks/bench_ingest_vessels.py --trees /tmp/before . \\
        --labels before after --out reports/bench-ingest-vessels
"""

from __future__ import annotations

import asyncio
import json
import os
import shlex
import statistics
import sys
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.alternate import delete_keys, tree_benchmark  # noqa: E402

REDIS_URL = "redis://127.0.0.1:6379/0"
#: (vessels, reports each) of the 500-report batches measured.
SHAPES = ((500, 1), (50, 10), (5, 100))


def worker(tree: Path, repeats: int) -> dict[str, Any]:
    """In a fresh process with ``tree`` first on the path: median CPU us per report by shape."""
    sys.path.insert(0, str(tree))
    import service.window_store as ws
    from service.report_validation import Fix

    assert Path(ws.__file__).is_relative_to(tree), ws.__file__

    async def run() -> dict[str, Any]:
        prefix = f"vtsbench-{uuid.uuid4().hex[:8]}"
        store = ws.RedisWindowStore.from_url(REDIS_URL, prefix=prefix)
        now = time.time()
        t0 = int(now) - 4 * 3600
        out: dict[str, Any] = {}
        try:
            for vessels, each in SHAPES:
                per_report = []
                for b in range(repeats + 2):
                    fixes = [
                        Fix(
                            mmsi=210_000_000 + v,
                            t_s=t0 + 600 * b + 5 * j,
                            lat_deg=round(40.0 + 0.002 * b + 1e-5 * j + 0.01 * v, 7),
                            lon_deg=-70.0,
                        )
                        for v in range(vessels)
                        for j in range(each)
                    ]
                    start = time.process_time()
                    outcomes = await store.ingest(fixes, now_s=now)
                    spent = time.process_time() - start
                    assert all(o.result.accepted for o in outcomes)
                    if b >= 2:  # two warm-up batches (script load, connections)
                        per_report.append(1e6 * spent / len(fixes))
                out[f"{vessels}x{each}"] = statistics.median(per_report)
        finally:
            await delete_keys(store.client, prefix)
            await store.aclose()
        return out

    load = os.getloadavg()[0]
    return {"tree": str(tree), "load_average_1m": load, "us_per_report": asyncio.run(run())}


def main() -> int:
    parsed = tree_benchmark(
        __file__,
        __doc__.split("\n\n")[0],
        worker,
        default_out=ROOT / "reports" / "bench-ingest-vessels",
        default_repeats=20,
    )
    if parsed is None:
        return 0
    args, labels, results, loads = parsed
    runs = {
        label: [r["us_per_report"] for r in rs] for label, rs in zip(labels, results, strict=True)
    }
    shapes = [f"{v}x{e}" for v, e in SHAPES]
    median = {
        label: {s: statistics.median(r[s] for r in rs) for s in shapes}
        for label, rs in runs.items()
    }
    command = "python benchmarks/bench_ingest_vessels.py " + shlex.join(sys.argv[1:])
    result = {
        "measured_at": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": command,
        "load_average_1m": loads,
        "runs": runs,
        "median_us_per_report": median,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench-ingest-vessels.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        "# Ingest CPU by the vessels a batch spans",
        "",
        f"Measured {result['measured_at']} with `{command}`: this process's CPU per report in "
        "`RedisWindowStore.ingest` for 500-report batches (real Redis 127.0.0.1:6379; Redis's own "
        f"CPU not included), median of {args.repeats} batches per run, then the median over "
        f"{args.rounds} rounds with the trees alternating, each in a fresh process. 1-minute load "
        f"average at each run's start: {', '.join(f'{x:.1f}' for x in loads)} (2 cores).",
        "",
        "| batch of 500 reports | "
        + " | ".join(f"{label} (us per report)" for label in labels)
        + (" | last / first |" if len(labels) > 1 else " |"),
        "| --- | " + " | ".join("---" for _ in labels) + (" | --- |" if len(labels) > 1 else " |"),
    ]
    for (vessels, each), s in zip(SHAPES, shapes, strict=True):
        cells = [f"{median[label][s]:.1f}" for label in labels]
        ratio = (
            f" | {median[labels[-1]][s] / median[labels[0]][s]:.2f} |" if len(labels) > 1 else " |"
        )
        lines.append(f"| {vessels} vessels x {each} report(s) | " + " | ".join(cells) + ratio)
    lines += [
        "",
        "Per run (us per report, " + ", ".join(shapes) + "):",
        "",
    ]
    for label, rs in runs.items():
        lines.append(
            f"- {label}: " + "; ".join(", ".join(f"{r[s]:.1f}" for s in shapes) for r in rs)
        )
    (args.out / "bench-ingest-vessels.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
