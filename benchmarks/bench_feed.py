"""Benchmark of the NMEA decoding and of ``vts feed``: what a national AIS stream costs.

1. Decoder throughput, sentences per CPU second, on the whole real logs in ``../shared/data/nmea``
   (this benchmark reads ``../shared/``; the tests never do): the home-made decoder the project had
   until the pyais one replaced it (its source read from git at ``OLD_REV``) beside
   ``training.data.readers.nmea`` now (pyais, through ``service.nmea``), both as the offline reader
   (log -> polars frame), and ``service.nmea.NmeaDecoder`` alone (the feed's per-line path).
2. ``vts feed`` as a process: a loopback TCP source sends the Danish Maritime Authority log at a
   steady 100, 300 and 1,000 AIS sentences/s (a national network's stream is 100-300/s); the feed
   decodes and posts to a stub API on loopback that answers 200 at once, so the figure is the
   feed's own CPU (read from /proc/<pid>/stat over the steady part of each run).

    python benchmarks/bench_feed.py            # writes reports/bench-feed.{md,json}
"""

from __future__ import annotations

import argparse
import gzip
import http.server
import importlib.util
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import ModuleType
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED_NMEA = REPO.parent / "shared" / "data" / "nmea"
#: The last commit with the home-made decoder in training/data/readers/nmea.py.
OLD_REV = "f44a7fd"
LOGS = (
    "dma_ais_sample_2013-11-12.txt.gz",
    "dma_aislib_stream_example.txt",
    "aisdb_20211101.nm4.gz",
    "noaadata_uscg_2006-07-15.ais",
    "pyais_nmea_data_sample.txt",
)


def old_decoder() -> ModuleType:
    """The home-made decoder as it was at OLD_REV (read from git, not kept in the tree)."""
    source = subprocess.run(
        ["git", "show", f"{OLD_REV}:training/data/readers/nmea.py"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout
    path = REPO / "var" / "bench_feed_old_nmea.py"
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(source)
    spec = importlib.util.spec_from_file_location("old_nmea", path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules["old_nmea"] = module
    spec.loader.exec_module(module)
    return module


def cpu_best(fn: Any, repeats: int) -> tuple[float, float]:
    """(best, median) process CPU seconds of fn() over the repeats."""
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return min(times), statistics.median(times)


def bench_decoders(repeats: int) -> list[dict[str, Any]]:
    from service.nmea import NmeaDecoder
    from training.data.readers.nmea import read_nmea_with_counts

    old = old_decoder()
    rows = []
    for name in LOGS:
        path = SHARED_NMEA / name
        data = path.read_bytes()
        lines = (gzip.decompress(data) if data[:2] == b"\x1f\x8b" else data).splitlines()
        _, counts = read_nmea_with_counts(path)
        _, old_counts = old.read_nmea_with_counts(path)

        def stream(lines: list[bytes] = lines) -> None:
            decoder = NmeaDecoder()
            for line in lines:
                decoder.decode_line(line, received_s=0)

        o_best, o_med = cpu_best(lambda p=path: old.read_nmea_with_counts(p), repeats)
        n_best, n_med = cpu_best(lambda p=path: read_nmea_with_counts(p), repeats)
        s_best, s_med = cpu_best(stream, repeats)
        n = counts.sentences
        rows.append(
            {
                "log": name,
                "lines": len(lines),
                "sentences": n,
                "position_reports": counts.position_reports,
                "same_counts_as_old": {**old_counts.to_dict(), "lines": 0}
                == {**counts.to_dict(), "lines": 0},
                "old_reader_sentences_per_cpu_s": round(n / o_best),
                "new_reader_sentences_per_cpu_s": round(n / n_best),
                "new_stream_decoder_sentences_per_cpu_s": round(n / s_best),
                "cpu_s": {
                    "old_reader": [round(o_best, 4), round(o_med, 4)],
                    "new_reader": [round(n_best, 4), round(n_med, 4)],
                    "new_stream_decoder": [round(s_best, 4), round(s_med, 4)],
                },
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr)
    return rows


# --- the feed as a process ---------------------------------------------------------------------


class StubApi(http.server.ThreadingHTTPServer):
    daemon_threads = True
    reports = 0
    batches = 0


class StubHandler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers["content-length"]))
        n = body.count(b'"mmsi"')
        server = self.server
        assert isinstance(server, StubApi)
        server.reports += n
        server.batches += 1
        answer = json.dumps({"accepted": n, "rejected": []}).encode()
        self.send_response(200)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(answer)))
        self.end_headers()
        self.wfile.write(answer)

    def log_message(self, *args: Any) -> None:
        pass


def paced_source(groups: list[bytes], rate: float, port_box: list[int], stop: threading.Event):
    """Serve the log over TCP: each group (one AIS sentence with its $PGHP/tag lines) at
    ``rate`` sentences/s, sent in 20 ms slices; loops over the log."""
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    port_box.append(listener.getsockname()[1])
    conn, _ = listener.accept()
    t0 = time.monotonic()
    sent = 0
    k = 0
    while not stop.is_set():
        due = int((time.monotonic() - t0) * rate)
        if due > sent:
            chunk = []
            for _ in range(due - sent):
                chunk.append(groups[k % len(groups)])
                k += 1
            try:
                conn.sendall(b"".join(chunk))
            except OSError:  # the feed was stopped
                break
            sent = due
        time.sleep(0.02)
    conn.close()
    listener.close()


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime + stime


def bench_feed(rates: list[float], seconds: float, warmup_s: float) -> list[dict[str, Any]]:
    data = gzip.decompress((SHARED_NMEA / "dma_ais_sample_2013-11-12.txt.gz").read_bytes())
    groups: list[bytes] = []
    current: list[bytes] = []
    for line in data.splitlines(keepends=True):
        current.append(line)
        if line.startswith(b"!"):
            groups.append(b"".join(current))
            current = []
    rows = []
    for rate in rates:
        api = StubApi(("127.0.0.1", 0), StubHandler)
        threading.Thread(target=api.serve_forever, daemon=True).start()
        port_box: list[int] = []
        stop = threading.Event()
        source = threading.Thread(
            target=paced_source, args=(groups, rate, port_box, stop), daemon=True
        )
        source.start()
        while not port_box:
            time.sleep(0.01)
        feed = subprocess.Popen(
            [
                sys.executable, "-m", "service.cli", "feed", f"tcp://127.0.0.1:{port_box[0]}",
                "--api", f"http://127.0.0.1:{api.server_address[1]}", "--progress-s", "3600",
            ],
            cwd=REPO,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        time.sleep(warmup_s)
        cpu0, wall0, reports0 = proc_cpu_s(feed.pid), time.monotonic(), api.reports
        time.sleep(seconds)
        cpu1, wall1, reports1 = proc_cpu_s(feed.pid), time.monotonic(), api.reports
        feed.terminate()
        _, err = feed.communicate(timeout=60)
        stop.set()
        api.shutdown()
        wall = wall1 - wall0
        row = {
            "sentences_per_s": rate,
            "measured_s": round(wall, 1),
            "feed_cpu_s": round(cpu1 - cpu0, 3),
            "feed_cpu_percent_of_one_core": round(100 * (cpu1 - cpu0) / wall, 2),
            "reports_posted_per_s": round((reports1 - reports0) / wall, 1),
            "exit_code": feed.returncode,
            "last_log_line": err.strip().splitlines()[-1] if err.strip() else "",
        }
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    return rows


def _summary(result: dict[str, Any]) -> str:
    ratios = [
        r["new_reader_sentences_per_cpu_s"] / r["old_reader_sentences_per_cpu_s"]
        for r in result["decoders"]
    ]
    stream = [r["new_stream_decoder_sentences_per_cpu_s"] for r in result["decoders"]]
    feed = {r["sentences_per_s"]: r["feed_cpu_percent_of_one_core"] for r in result["feed"]}
    national = ", ".join(f"{feed[k]:.1f} % at {k:,.0f}/s" for k in sorted(feed) if k <= 300)
    return (
        f"**In short:** pyais decodes at {min(ratios):.2f}-{max(ratios):.2f} times the old "
        f"decoder's speed per CPU second (the price of a maintained decoder: tag blocks, "
        f"multi-part assembly, every message type), {min(stream):,}-{max(stream):,} sentences "
        f"per CPU second on the feed's path: over 100 times a national stream. The whole feed "
        f"process costs {national} of one core (decode, JSON, HTTP keep-alive), "
        f"{feed[max(feed)]:.1f} % at {max(feed):,.0f}/s."
    )


def write_report(result: dict[str, Any], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    m = result["machine"]
    lines = [
        "# NMEA decoding and `vts feed`: throughput and CPU",
        "",
        "Written by `python benchmarks/bench_feed.py` on "
        f"{m['when']} ({m['cpus']} CPUs shared with other jobs; 1-min load average "
        f"{m['load_1min_before']} before the run; Python {m['python']}, pyais {m['pyais']}). "
        "Reads the whole logs in `../shared/data/nmea/` (the tests use only excerpts).",
        "",
        "## Decoder throughput (sentences per CPU second, best of "
        f"{result['repeats']}; process CPU time, so waiting for a shared core is not counted)",
        "",
        f"Old: the home-made decoder (training/data/readers/nmea.py at {OLD_REV}, read from git). "
        "New reader: the same job (log -> polars frame) through `service.nmea` (pyais). "
        "Stream decoder: `NmeaDecoder.decode_line` per line, the feed's path.",
        "",
        _summary(result),
        "",
        "| log | sentences | old reader | new reader | new / old | stream decoder | same counts |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["decoders"]:
        ratio = r["new_reader_sentences_per_cpu_s"] / r["old_reader_sentences_per_cpu_s"]
        lines.append(
            f"| `{r['log']}` | {r['sentences']:,} | {r['old_reader_sentences_per_cpu_s']:,} "
            f"| {r['new_reader_sentences_per_cpu_s']:,} | {ratio:.2f} "
            f"| {r['new_stream_decoder_sentences_per_cpu_s']:,} "
            f"| {'yes' if r['same_counts_as_old'] else 'no'} |"
        )
    lines += [
        "",
        '"Same counts": every `NmeaCounts` field but `lines` equal (the old reader split lines '
        "on Latin-1 line breaks inside comments as well; the new one splits on CR/LF only).",
        "",
        f"## `vts feed` as a process ({result['feed_seconds']} s measured per rate after "
        f"{result['feed_warmup_s']} s warm-up)",
        "",
        "A loopback TCP source sends the DMA log (a `\\si:` tag-block line, a `$PGHP` line and the "
        "sentence: three lines per sentence) at a steady rate; a stub API on loopback answers "
        "200 at once, so the CPU is the feed's own (decode, batch, JSON, HTTP).",
        "",
        "| AIS sentences/s | feed CPU (% of one core) | reports posted/s | exit code |",
        "| --- | --- | --- | --- |",
    ]
    for r in result["feed"]:
        lines.append(
            f"| {r['sentences_per_s']:,.0f} | {r['feed_cpu_percent_of_one_core']:.1f} "
            f"| {r['reports_posted_per_s']:,.0f} | {r['exit_code']} |"
        )
    lines.append("")
    out.with_suffix(".md").write_text("\n".join(lines))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rates", default="100,300,1000")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--warmup-s", type=float, default=3.0)
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "bench-feed")
    parser.add_argument(
        "--render-only", action="store_true", help="rewrite the .md from the .json, measure nothing"
    )
    args = parser.parse_args()
    if args.render_only:
        write_report(json.loads(args.out.with_suffix(".json").read_text()), args.out)
        print(args.out.with_suffix(".md").read_text())
        return 0
    if not SHARED_NMEA.is_dir():
        print(f"bench_feed: needs the whole logs at {SHARED_NMEA}", file=sys.stderr)
        return 2
    import pyais

    result = {
        "machine": {
            "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "cpus": os.cpu_count(),
            "load_1min_before": round(os.getloadavg()[0], 2),
            "python": platform.python_version(),
            "pyais": pyais.__version__,
        },
        "repeats": args.repeats,
        "decoders": bench_decoders(args.repeats),
        "feed_seconds": args.seconds,
        "feed_warmup_s": args.warmup_s,
        "feed": bench_feed([float(r) for r in args.rates.split(",")], args.seconds, args.warmup_s),
    }
    write_report(result, args.out)
    print(args.out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
