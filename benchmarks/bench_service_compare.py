"""Before/after of the service benchmark: repeated ``bench_service.py`` runs of two trees, compared.

On a shared machine one run of each is not a comparison: the other engineers' jobs come and go.
So both trees are measured alternately (before, after, before, after, ... each run a full
``benchmarks/bench_service.py --out DIR``, the same benchmark script copied into both trees), and
this program reads the runs' ``bench-service.json`` files, takes for every figure the median over
the runs of each tree (each run's figure is already the median of its repeats), and writes

- ``reports/bench-service.md``: the report of the last "after" run (``bench_service.write_report``)
  followed by a "Before and after" section: per worker count and figure the before and after
  medians, their ratio (after / before; below 1 is better for times, above 1 for rates), the
  bar/goal verdict of the after median, and every run's value with its load average;
- ``reports/bench-service-compare.json``: the same figures.

    .venv/bin/python benchmarks/bench_service_compare.py \\
        --before /tmp/bench-base-1 /tmp/bench-base-2 --after /tmp/bench-new-1 /tmp/bench-new-2 \\
        --before-label "6dbf897 (before)" --after-label "HEAD (after)"
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_service import GOALS, summarise, write_report  # noqa: E402

Getter = Callable[[dict[str, Any], dict[str, Any]], float | None]

#: (label, goal key or None, higher is better, getter(run, summary)).
FIGURES: list[tuple[str, str | None, bool, Getter]] = [
    ("issue load: single 4 h forecast p99 (ms)", "single_p99_ms", False,
     lambda r, s: s["issue_load"]["p99_ms"]),
    ("issue load: p50 (ms)", None, False, lambda r, s: s["issue_load"]["p50_ms"]),
    ("issue load: requests/s", None, True, lambda r, s: s["issue_load"]["requests_per_s"]),
    ("issue load: server CPU per request (ms)", None, False,
     lambda r, s: s["issue_load"]["server_cpu_ms_per_request"]),
    ("issue load: Redis CPU per request (ms)", None, False,
     lambda r, s: statistics.median(
         1e3 * x["redis_cpu_s"] / x["requests"] for x in r["issue_load"]
     )),
    ("issue load: requests per batch (one worker's)", None, True,
     lambda r, s: s["issue_load"]["mean_batch"]),
    ("every vessel equally often (uncached path): p99 (ms)", "single_p99_ms", False,
     lambda r, s: s["uniform_load"]["p99_ms"]),
    ("every vessel equally often: p50 (ms)", None, False,
     lambda r, s: s["uniform_load"]["p50_ms"]),
    ("every vessel equally often: server CPU per request (ms)", None, False,
     lambda r, s: s["uniform_load"]["server_cpu_ms_per_request"]),
    ("console load: p99 (ms)", None, False, lambda r, s: s["console_load"]["p99_ms"]),
    ("server CPU per uncached forecast, one connection (ms)", None, False,
     lambda r, s: r["cpu_uncached"]["server_cpu_ms_per_forecast"]),
    ("latency p50 of an uncached forecast, one connection (ms)", None, False,
     lambda r, s: r["cpu_uncached"]["p50_ms"]),
    ("server CPU per cached forecast, one connection (ms)", None, False,
     lambda r, s: r["cpu_cached"]["server_cpu_ms_per_forecast"]),
    ("1,000-vessel batch, model path, cold p50 (ms)", "batch_1000_ms", False,
     lambda r, s: r["batch_fleet"]["cold"]["p50_ms"]),
    ("1,000-vessel batch, model path, warm p50 (ms)", "batch_1000_ms", False,
     lambda r, s: r["batch_fleet"]["warm"]["p50_ms"]),
    ("1,000 real-day vessels, cold p50 (ms)", "batch_1000_ms", False,
     lambda r, s: r["batch_real"]["cold"]["p50_ms"]),
    ("ingest, 2 clients (reports/s)", "ingest_reports_per_s", True,
     lambda r, s: r["ingest"]["reports_per_s"]),
    ("ingest server CPU per report (us)", None, False,
     lambda r, s: r["ingest"]["server_cpu_us_per_report"]),
    ("Redis per vessel, all horizons cached (B)", "redis_bytes_per_vessel", False,
     lambda r, s: r["memory_all_horizons"]["per_vessel_bytes_mean"]),
    ("floor: bare FastAPI p99 (ms)", None, False, lambda r, s: s["floor"]["p99_ms"]),
]  # fmt: skip


def load(dirs: list[Path]) -> list[dict[str, Any]]:
    """The results in ``dirs`` (each a bench_service --out folder), summaries recomputed."""
    out = []
    for d in dirs:
        result = json.loads((d / "bench-service.json").read_text())
        result["summary"] = [summarise(r) for r in result["runs"]]
        out.append(result)
    return out


def figures(results: list[dict[str, Any]], workers: int) -> dict[str, list[float | None]]:
    """Every figure of every result for one worker count, in result order."""
    table: dict[str, list[float | None]] = {label: [] for label, *_ in FIGURES}
    for result in results:
        index = [r["workers"] for r in result["runs"]].index(workers)
        run, summary = result["runs"][index], result["summary"][index]
        for label, _key, _higher, get in FIGURES:
            table[label].append(get(run, summary))
    return table


def _median(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(statistics.median(present)) if present else None


def _fmt(value: float | None) -> str:
    if value is None:
        return "n/a"
    if abs(value) >= 1000:
        return f"{value:,.0f}"
    return f"{value:.1f}" if abs(value) >= 10 else f"{value:.2f}"


def _verdict(value: float | None, key: str | None, higher: bool) -> str:
    if key is None or value is None:
        return ""
    bar, goal = GOALS[key]["bar"], GOALS[key]["goal"]
    ok = (lambda x: value >= x) if higher else (lambda x: value <= x)
    if ok(goal):
        return "goal met" if goal != bar else "met"
    return "bar met, goal not" if ok(bar) else "**NOT met**"


def section(
    before: list[dict[str, Any]], after: list[dict[str, Any]], labels: tuple[str, str]
) -> tuple[list[str], dict[str, Any]]:
    """The markdown section and its JSON."""
    loads_b = [(r["load_average_start"], r["load_average_end"]) for r in before]
    loads_a = [(r["load_average_start"], r["load_average_end"]) for r in after]
    lines = [
        "",
        "## Before and after",
        "",
        f"Before: {labels[0]}; after: {labels[1]}. {len(before)} full benchmark runs of each, "
        "alternating on the same machine in the same session (the same benchmark script in both "
        "trees); each cell is the median over those runs of the run's own figure (itself the "
        "median of its repeats), the ratio is after / before (below 1 is better for times, "
        "above 1 for rates). 1-minute load average at start-end of each run: before "
        + ", ".join(f"{a:.1f}-{b:.1f}" for a, b in loads_b)
        + "; after "
        + ", ".join(f"{a:.1f}-{b:.1f}" for a, b in loads_a)
        + " (2 cores, shared with the other engineers' jobs). Latency figures under such "
        "contention say little about the bars on a quiet machine; the CPU figures and the "
        "before/after ratios are the comparison.",
        "",
    ]
    out: dict[str, Any] = {"before": labels[0], "after": labels[1], "workers": {}}
    workers = sorted({r["workers"] for r in after[0]["runs"]})
    for w in workers:
        fb, fa = figures(before, w), figures(after, w)
        lines += [
            f"### {w} worker(s)",
            "",
            "| figure | before | after | after / before | after vs bar / goal "
            "| runs (before; after) |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        rows = {}
        for label, key, higher, _get in FIGURES:
            mb, ma = _median(fb[label]), _median(fa[label])
            ratio = ma / mb if mb and ma is not None else None
            runs = (
                ", ".join(_fmt(v) for v in fb[label]) + "; " + ", ".join(_fmt(v) for v in fa[label])
            )
            ratio_text = "" if ratio is None else f"{ratio:.2f}"
            lines.append(
                f"| {label} | {_fmt(mb)} | {_fmt(ma)} | {ratio_text} | "
                f"{_verdict(ma, key, higher)} | {runs} |"
            )
            rows[label] = {"before": fb[label], "after": fa[label], "before_median": mb,
                           "after_median": ma, "ratio": ratio}  # fmt: skip
        lines.append("")
        out["workers"][str(w)] = rows
    return lines, out


def main() -> int:
    """Compare and write the reports."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, nargs="+", required=True)
    parser.add_argument("--after", type=Path, nargs="+", required=True)
    parser.add_argument("--before-label", default="before")
    parser.add_argument("--after-label", default="after")
    parser.add_argument("--out", type=Path, default=ROOT / "reports")
    args = parser.parse_args()
    before, after = load(args.before), load(args.after)
    write_report(after[-1], args.out)
    lines, data = section(before, after, (args.before_label, args.after_label))
    md = args.out / "bench-service.md"
    md.write_text(md.read_text().rstrip("\n") + "\n" + "\n".join(lines))
    (args.out / "bench-service-compare.json").write_text(json.dumps(data, indent=2) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
