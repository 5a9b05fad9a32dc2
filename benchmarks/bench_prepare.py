"""Throughput and memory of ``vts prepare``, on one CPU core, from the real files.

Prints and writes ``reports/bench-prepare.{json,md}``:

* reading: raw rows/s of each reader on the real files (tracktable ``.traj``; MarineCadastre CSV
  plain, gzip and zip; the generic CSV reader);
* clean, segment, resample, and the three together: raw rows/s on the tracktable files replicated
  ``--replicas`` times (each copy a new set of MMSIs, so the rows are distinct vessels) and on the
  MarineCadastre day file replicated the same way;
* memory: peak RSS (``VmHWM`` of /proc/self/status; ``ru_maxrss`` would carry the parent's
  over exec) of a full ``prepare`` run, each in a fresh process, over 1, 2, 4, 8 input files:
  it must not grow with the number of files; and over one NOAA file of growing size.

Usage: ``.venv/bin/python benchmarks/bench_prepare.py [--replicas 10] [--repeats 3]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("POLARS_MAX_THREADS", "1")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import gzip  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import zipfile  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from training.data.cleaning import CleaningConfig, clean  # noqa: E402
from training.data.readers import (  # noqa: E402
    ColumnMap,
    read_generic_csv,
    read_noaa,
    read_traj,
    tracktable_paths,
)
from training.data.resampling import resample  # noqa: E402
from training.data.voyages import long_voyages, segment_voyages  # noqa: E402

NOAA = REPO.parent / "shared" / "data" / "noaa"
TARGET_ROWS_PER_S = 1_000_000


def timed(fn: Callable[[], Any], repeats: int) -> tuple[list[tuple[float, float]], Any]:
    """(wall s, CPU s of this process) of each of ``repeats`` calls, and the last result.

    On a shared machine the wall time includes waiting for a core; the process CPU time (this
    process is pinned to one core and polars to one thread) is the time the work itself took.
    """
    times: list[tuple[float, float]] = []
    result: Any = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        times.append((time.perf_counter() - w0, time.process_time() - c0))
    return times, result


def rate(rows: int, times: list[tuple[float, float]]) -> dict[str, float]:
    """Rows/s at the best and the median wall time, and at the best CPU time."""
    wall = [w for w, _ in times]
    cpu = [c for _, c in times]
    return {
        "rows": rows,
        "best_s": round(min(wall), 4),
        "median_s": round(statistics.median(wall), 4),
        "best_cpu_s": round(min(cpu), 4),
        "rows_per_s_best": round(rows / min(wall)),
        "rows_per_s_median": round(rows / statistics.median(wall)),
        "rows_per_cpu_s_best": round(rows / max(min(cpu), 1e-9)),
    }


def replicate(frame: pl.DataFrame, copies: int) -> pl.DataFrame:
    """``copies`` copies of a raw frame, each with its own MMSIs (valid nine-digit numbers)."""
    codes = frame.get_column("mmsi").rank("dense").cast(pl.Int64)
    n = int(codes.max() or 0) + 1
    return pl.concat(
        frame.with_columns((100_000_000 + k * n + codes).alias("mmsi")) for k in range(copies)
    )


def bench_reading(repeats: int, tmp: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for path in tracktable_paths():
        times, df = timed(lambda p=path: read_traj(p), repeats)
        out[f"tracktable {path.name}"] = rate(df.height, times)
    day = NOAA / "marinecadastre_2022-01-03_first100k.csv"
    for path in sorted(NOAA.glob("*.csv")):
        times, df = timed(lambda p=path: read_noaa(p), repeats)
        out[f"noaa {path.name}"] = rate(df.height, times)
    gz = tmp / "AIS_2022_01_03.csv.gz"
    gz.write_bytes(gzip.compress(day.read_bytes(), compresslevel=6))
    zp = tmp / "AIS_2022_01_03.zip"
    with zipfile.ZipFile(zp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.write(day, arcname="AIS_2022_01_03.csv")
    for label, path in (("noaa gzip", gz), ("noaa zip", zp)):
        times, df = timed(lambda p=path: read_noaa(p), repeats)
        out[f"{label} {day.name}"] = rate(df.height, times)
    mapping = ColumnMap.parse(
        "mmsi=MMSI,timestamp=BaseDateTime,lat=LAT,lon=LON,sog=SOG,cog=COG,heading=Heading,"
        "vessel_type=VesselType,nav_status=Status"
    )
    times, df = timed(lambda: read_generic_csv(day, mapping), repeats)
    out[f"csv (mapped) {day.name}"] = rate(df.height, times)
    return out


def bench_stages(
    raw: pl.DataFrame, config: CleaningConfig, min_voyage_h: float, repeats: int
) -> dict[str, Any]:
    rows = raw.height
    t_clean, result = timed(lambda: clean(raw, config), repeats)
    fixes = result.fixes
    t_seg, voyages = timed(lambda: segment_voyages(fixes), repeats)
    kept = voyages.take(long_voyages(voyages, min_voyage_h))
    t_res, _grid = timed(lambda: resample(fixes, kept), repeats)

    def chain() -> int:
        r = clean(raw, config)
        v = segment_voyages(r.fixes)
        k = v.take(long_voyages(v, min_voyage_h))
        return len(resample(r.fixes, k))

    t_all, points = timed(chain, repeats)
    return {
        "raw_rows": rows,
        "kept_fixes": len(fixes),
        "voyages": len(voyages),
        "voyages_resampled": len(kept),
        "fixes_resampled": int(kept.n_fixes.sum()),
        "minute_points": int(points),
        "clean": rate(rows, t_clean),
        "segment": rate(rows, t_seg),
        "resample": rate(rows, t_res),
        "resample_per_fix_resampled": rate(int(kept.n_fixes.sum()), t_res),
        "clean_segment_resample": rate(rows, t_all),
        "drops": {k: v for k, v in result.drops.items() if v},
    }


CHILD = """
import json, sys, time
from pathlib import Path
from training.data.prepare import PrepareConfig, prepare
paths = tuple(Path(p) for p in sys.argv[4:])
t0 = time.perf_counter()
config = PrepareConfig(source=sys.argv[2], inputs=paths, group_rows=int(sys.argv[3]))
m = prepare(config, Path(sys.argv[1]), progress=lambda line: None)
hwm = [l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith("VmHWM")]
print(json.dumps({"peak_rss_mib": int(hwm[0].split()[1]) / 1024,
                  "seconds": time.perf_counter() - t0, "rows": m["rows_read"],
                  "voyages": m["voyages"], "points": m["points"]}))
"""


def bench_memory(counts: list[int], tmp: Path) -> list[dict[str, Any]]:
    src = tracktable_paths()[0]
    copies = tmp / "copies"
    copies.mkdir()
    links = []
    for k in range(max(counts)):
        link = copies / f"{src.stem}_copy{k:02d}.traj"
        link.symlink_to(src)
        links.append(link)
    out = []
    for n in counts:
        row = _child_prepare(tmp / f"ds{n}", "tracktable", links[:n])
        row["files"] = n
        out.append(row)
        print(
            f"  memory: {n} files x {src.name}: peak RSS {row['peak_rss_mib']:.0f} MiB, "
            f"{row['rows']:,} rows in {row['seconds']:.1f} s",
            flush=True,
        )
    return out


def _child_prepare(
    out: Path, source: str, inputs: list[Path], group_rows: int = 2_000_000
) -> dict[str, Any]:
    """Run ``prepare`` in a fresh interpreter; its peak RSS, time and counts."""
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(out), source, str(group_rows), *map(str, inputs)],
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    row: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return row


def bench_file_size(copies: list[int], tmp: Path) -> list[dict[str, Any]]:
    """Peak RSS of ``prepare`` on one MarineCadastre file of growing size (the real day file's
    rows written ``k`` times with fresh MMSIs): what bounds memory is the largest file."""
    day = read_noaa(NOAA / "marinecadastre_2022-01-03_first100k.csv")
    out = []
    for k in copies:
        path = tmp / f"AIS_x{k}.csv"
        big = replicate(day, k).with_columns(
            pl.from_epoch("t_s", time_unit="s").dt.strftime("%Y-%m-%dT%H:%M:%S").alias("t")
        )
        big.select(
            pl.col("mmsi").alias("MMSI"),
            pl.col("t").alias("BaseDateTime"),
            pl.col("lat").alias("LAT"),
            pl.col("lon").alias("LON"),
            pl.col("sog_kn").alias("SOG"),
            pl.col("cog_deg").alias("COG"),
            pl.col("heading_deg").alias("Heading"),
            pl.col("vessel_type").alias("VesselType"),
            pl.col("nav_status").alias("Status"),
        ).write_csv(path)
        del big
        for group_rows in (2_000_000, 250_000) if k == max(copies) else (2_000_000,):
            row = _child_prepare(tmp / f"size{k}-{group_rows}", "noaa", [path], group_rows)
            row["file_mib"] = round(path.stat().st_size / 2**20, 1)
            row["group_rows"] = group_rows
            out.append(row)
            print(
                f"  file size: {row['rows']:,} rows ({row['file_mib']} MiB CSV), groups of "
                f"{group_rows:,} rows: peak RSS {row['peak_rss_mib']:.0f} MiB",
                flush=True,
            )
        path.unlink()
    return out


def machine() -> dict[str, Any]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores_visible": os.cpu_count(),
        "pinned_to_cores": sorted(os.sched_getaffinity(0)),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "polars": pl.__version__,
        "POLARS_MAX_THREADS": os.environ.get("POLARS_MAX_THREADS"),
    }


def write_reports(result: dict[str, Any], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    lines = [
        "# `vts prepare` throughput and memory",
        "",
        f"Command: `{result['command']}`  ",
        f"Machine: {result['machine']['cpu']}, pinned to core(s) "
        f"{result['machine']['pinned_to_cores']}, POLARS_MAX_THREADS="
        f"{result['machine']['POLARS_MAX_THREADS']}; load average at start "
        f"{result['machine']['load_average']}, at end {result['load_average_end']} "
        "(the machine is shared by five engineers: wall times include waiting for the core, so "
        "rows per CPU second of the pinned, single-threaded process is the one-core figure; "
        "best and median wall show the noise).",
        "",
        "## Reading (raw rows/s)",
        "",
        "| reader and file | rows | best wall s | rows/s (best wall) | rows/s (median wall) | "
        "rows per CPU s |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in result["reading"].items():
        lines.append(
            f"| {name} | {r['rows']:,} | {r['best_s']:.3f} | {r['rows_per_s_best']:,} | "
            f"{r['rows_per_s_median']:,} | {r['rows_per_cpu_s_best']:,} |"
        )
    for key, title in (
        ("tracktable", "tracktable files"),
        ("noaa", "MarineCadastre 2022-01-03 first 100k rows"),
    ):
        s = result["stages"][key]
        lines += [
            "",
            f"## Clean + segment + resample: {title} x {result['replicas']} "
            f"({s['raw_rows']:,} raw rows; {s['config']})",
            "",
            f"{s['kept_fixes']:,} fixes kept, {s['voyages']:,} voyages, "
            f"{s['voyages_resampled']:,} resampled ({s['fixes_resampled']:,} fixes) into "
            f"{s['minute_points']:,} minute points.",
            "",
            "| stage | best wall s | raw rows/s (best wall) | raw rows/s (median wall) | "
            "raw rows per CPU s |",
            "| --- | ---: | ---: | ---: | ---: |",
        ]
        for stage in ("clean", "segment", "resample", "clean_segment_resample"):
            r = s[stage]
            lines.append(
                f"| {stage.replace('_', ' + ')} | {r['best_s']:.3f} | {r['rows_per_s_best']:,} | "
                f"{r['rows_per_s_median']:,} | {r['rows_per_cpu_s_best']:,} |"
            )
        r = s["clean_segment_resample"]
        verdict_wall = "met" if r["rows_per_s_best"] >= TARGET_ROWS_PER_S else "not met"
        verdict_cpu = "met" if r["rows_per_cpu_s_best"] >= TARGET_ROWS_PER_S else "not met"
        lines.append("")
        lines.append(
            f"Target >= {TARGET_ROWS_PER_S:,} raw rows/s on one core for clean + segment + "
            f"resample: **{verdict_cpu}** by CPU time ({r['rows_per_cpu_s_best']:,} rows per "
            f"CPU second), {verdict_wall} by wall time on this shared machine "
            f"({r['rows_per_s_best']:,} rows/s)."
        )
    lines += [
        "",
        "## Memory: full `prepare` over N input files (each a fresh process)",
        "",
        "| files | raw rows | voyages | points | seconds | peak RSS MiB |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in result["memory"]:
        lines.append(
            f"| {r['files']} | {r['rows']:,} | {r['voyages']:,} | {r['points']:,} | "
            f"{r['seconds']:.1f} | {r['peak_rss_mib']:.0f} |"
        )
    mem = [r["peak_rss_mib"] for r in result["memory"]]
    rows_growth = result["memory"][-1]["rows"] / result["memory"][0]["rows"]
    lines += [
        "",
        f"Peak RSS over {result['memory'][0]['files']} to {result['memory'][-1]['files']} files: "
        f"{min(mem):.0f} to {max(mem):.0f} MiB (from {result['memory'][1]['files']} files on: "
        f"{min(mem[1:]):.0f} to {max(mem[1:]):.0f} MiB) while the rows grow {rows_growth:.0f}x: "
        "files are processed one at a time, each file's arrays freed before the next is read, "
        "and the points streamed to disk.",
        "",
        "## Memory: one MarineCadastre file of growing size",
        "",
        "What bounds memory is the largest single file: it is parsed whole, then processed in "
        "groups of vessels of at most `--group-rows` raw rows (default 2,000,000; the last row "
        "shows a smaller group size on the largest file):",
        "",
        "| raw rows | CSV MiB | group rows | seconds | peak RSS MiB |",
        "| ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in result["memory_by_file_size"]:
        lines.append(
            f"| {r['rows']:,} | {r['file_mib']} | {r['group_rows']:,} | {r['seconds']:.1f} | "
            f"{r['peak_rss_mib']:.0f} |"
        )
    lines.append("")
    out.with_suffix(".md").write_text("\n".join(lines), encoding="utf-8")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replicas", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--files", default="1,2,4,8")
    parser.add_argument("--core", type=int, default=None, help="CPU core to pin to")
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "bench-prepare")
    parser.add_argument(
        "--render-only", action="store_true", help="rewrite the .md from the existing .json"
    )
    args = parser.parse_args()
    if args.render_only:
        write_reports(json.loads(args.out.with_suffix(".json").read_text()), args.out)
        return 0
    cores = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {args.core if args.core is not None else cores[-1]})
    result: dict[str, Any] = {
        "command": "python benchmarks/bench_prepare.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "replicas": args.replicas,
        "repeats": args.repeats,
    }
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        print("reading ...", flush=True)
        result["reading"] = bench_reading(args.repeats, tmp)
        for name, r in result["reading"].items():
            print(f"  read {name}: {r['rows_per_s_best']:,} rows/s", flush=True)
        stages: dict[str, Any] = {}
        print("stages: tracktable ...", flush=True)
        tt = replicate(pl.concat([read_traj(p) for p in tracktable_paths()]), args.replicas)
        stages["tracktable"] = bench_stages(tt, CleaningConfig(), 12.0, args.repeats)
        stages["tracktable"]["config"] = "default configuration, voyages >= 12 h resampled"
        del tt
        print("stages: noaa ...", flush=True)
        noaa = replicate(read_noaa(NOAA / "marinecadastre_2022-01-03_first100k.csv"), args.replicas)
        stages["noaa"] = bench_stages(noaa, CleaningConfig(vessel_types=None), 0.0, args.repeats)
        stages["noaa"]["config"] = (
            "all vessel types, every voyage resampled (min 0 h: the file spans 25 minutes)"
        )
        del noaa
        result["stages"] = stages
        for key, s in stages.items():
            for stage in ("clean", "segment", "resample", "clean_segment_resample"):
                r = s[stage]
                print(
                    f"  {key} {stage}: {r['rows_per_s_best']:,} raw rows/s (best of "
                    f"{args.repeats}; median {r['rows_per_s_median']:,}; "
                    f"{r['rows_per_cpu_s_best']:,} per CPU s)",
                    flush=True,
                )
        print("memory ...", flush=True)
        result["memory"] = bench_memory([int(x) for x in args.files.split(",")], tmp)
        print("memory by file size ...", flush=True)
        result["memory_by_file_size"] = bench_file_size([1, 4, 10], tmp)
    result["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    write_reports(result, args.out)
    print(f"wrote {args.out.with_suffix('.md')} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
