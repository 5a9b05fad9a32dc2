"""Two setups of ``bench_service_open_loop.py`` side by side, from their runs' JSON.

Each setup is one or more runs of the open-loop benchmark (``--before`` / ``--after``: the
folders their ``bench-service-open-loop.json`` are in, e.g. alternating runs of the service as
it is and with ``--verify-process``). Per worker count and request rate every repeat of every
run of a setup is pooled, and the table gives the median over them of each figure (p50, p90,
p99, the worst request, answered/s, the server's CPU) and after / before.

    R=reports/bench-verify-process
    .venv/bin/python benchmarks/compare_open_loop.py \\
        --before $R/runs/in-api-1 $R/runs/in-api-2 --after $R/runs/process-1 $R/runs/process-2 \\
        --labels "verified in the API" "vts verify beside it" --out $R
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
#: (figure key, heading, format) of the table, in order.
FIGURES = (
    ("p50_ms", "p50 ms", "{:.1f}"),
    ("p90_ms", "p90 ms", "{:.1f}"),
    ("p99_ms", "p99 ms", "{:.1f}"),
    ("max_ms", "worst ms", "{:.1f}"),
    ("requests_per_s", "answered/s", "{:.1f}"),
    ("server_cpu_share", "server CPU (cores)", "{:.2f}"),
)


def load(folders: list[Path]) -> tuple[list[dict[str, Any]], dict[tuple[str, str], list[Any]]]:
    """The runs' JSON, and every repeat pooled by (workers, rate)."""
    results = [json.loads((f / "bench-service-open-loop.json").read_text()) for f in folders]
    pooled: dict[tuple[str, str], list[Any]] = {}
    for result in results:
        for workers, by_rate in result["runs"].items():
            for rate, runs in by_rate.items():
                pooled.setdefault((workers, rate), []).extend(runs)
    return results, pooled


def compare(before: list[Path], after: list[Path], labels: list[str]) -> dict[str, Any]:
    """Medians of each figure per (workers, rate) and setup, and their ratio."""
    runs_b, pooled_b = load(before)
    runs_a, pooled_a = load(after)
    rows = []
    for key in sorted(set(pooled_b) & set(pooled_a), key=lambda k: (int(k[0]), float(k[1]))):
        row: dict[str, Any] = {"workers": int(key[0]), "rate": float(key[1])}
        for side, pooled in (("before", pooled_b), ("after", pooled_a)):
            runs = pooled[key]
            row[side] = {f: statistics.median(r[f] for r in runs) for f, _, _ in FIGURES}
            row[side]["p99_runs"] = [r["p99_ms"] for r in runs]
            row[side]["errors"] = sum(r["errors"] for r in runs)
        row["ratio"] = {
            f: row["after"][f] / row["before"][f] if row["before"][f] else None
            for f, _, _ in FIGURES
        }
        rows.append(row)
    return {
        "labels": labels,
        "before": [
            {"folder": str(f), "command": r["command"]} for f, r in zip(before, runs_b, strict=True)
        ],
        "after": [
            {"folder": str(f), "command": r["command"]} for f, r in zip(after, runs_a, strict=True)
        ],
        "load_average": {
            "before": [[r["load_average_start"], r["load_average_end"]] for r in runs_b],
            "after": [[r["load_average_start"], r["load_average_end"]] for r in runs_a],
        },
        "rows": rows,
    }


def markdown(result: dict[str, Any]) -> str:
    """The report."""
    before, after = result["labels"]

    def loads(side: str) -> str:
        return ", ".join(f"{a:.1f}-{b:.1f}" for a, b in result["load_average"][side])

    lines = [
        f"# Open loop: {before} against {after}",
        "",
        f"`python benchmarks/compare_open_loop.py` over {len(result['before'])} run(s) of "
        f"each setup of `bench_service_open_loop.py` (the runs' commands and reports are in "
        f"their folders: {', '.join(r['folder'] for r in result['before'] + result['after'])}). "
        "Per worker count and request rate, every repeat of every run pooled; each cell is "
        "the median over them (before / after), then after / before. 1-minute load average at "
        f"the start-end of each run: {before} {loads('before')}; {after} {loads('after')} (2 "
        "cores, shared by the service, Redis and the load generator).",
        "",
        "| workers | requests/s | "
        + " | ".join(h for _, h, _ in FIGURES)
        + " | p99 of each repeat (ms) | errors |",
        "| --- | --- | " + " | ".join("---" for _ in FIGURES) + " | --- | --- |",
    ]
    for row in result["rows"]:
        cells = []
        for key, _, fmt in FIGURES:
            b, a, r = row["before"][key], row["after"][key], row["ratio"][key]
            ratio = "" if r is None else f" ({r:.2f})"
            cells.append(f"{fmt.format(b)} / {fmt.format(a)}{ratio}")
        p99 = "; ".join(
            ", ".join(f"{x:.0f}" for x in row[side]["p99_runs"]) for side in ("before", "after")
        )
        errors = f"{row['before']['errors']} / {row['after']['errors']}"
        lines.append(
            f"| {row['workers']} | {row['rate']:.0f} | "
            + " | ".join(cells)
            + f" | {p99} | {errors} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    """Compare and write ``compare-open-loop.{md,json}`` under ``--out``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, nargs="+", required=True)
    parser.add_argument("--after", type=Path, nargs="+", required=True)
    parser.add_argument("--labels", nargs=2, default=["before", "after"])
    parser.add_argument("--out", type=Path, default=ROOT / "reports")
    args = parser.parse_args()
    result = compare(args.before, args.after, args.labels)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare-open-loop.json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    (args.out / "compare-open-loop.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
