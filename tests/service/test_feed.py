"""``vts feed`` run as users run it (a subprocess) against the real app under uvicorn on loopback,
fed real NMEA logs (tests/data/): over TCP with the source dropped mid-stream and restarted, with
the API down for a while, stopped by SIGTERM, over UDP with bad sentences; and its parts."""

from __future__ import annotations

import gzip
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections import Counter
from pathlib import Path

import pytest

from service.feed import Backoff, Source, reason_key, report_body
from service.nmea import NmeaDecoder
from tests.faults.tcp_proxy import TcpProxy, free_port
from tests.service.feed_harness import (
    FeedProcess,
    ReplayServer,
    decoded_reports,
    live_api,
    wait_until,
)

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"
#: Two real logs with their own times ($PGHP), 1,014 + 162 position reports.
DMA = gzip.decompress((DATA / "dma_ais_sample_2013-11-12_excerpt.txt.gz").read_bytes())
STREAM = (DATA / "dma_aislib_stream_example_excerpt.txt").read_bytes()
LINES = DMA.splitlines() + STREAM.splitlines()
FAST = ("--progress-s", "0.5", "--backoff-max-s", "1", "--batch-interval-s", "0.2")


def test_the_logs_replayed_here_hold_what_tests_data_readme_says() -> None:
    expected = decoded_reports(LINES)
    assert sum(expected.values()) == 1_014 + 162
    assert len(LINES) == 3_114 + 446


def test_tcp_source_dropped_mid_stream_and_restarted(actor_path: Path, tmp_path: Path) -> None:
    """The feed reconnects, and every decoded report reaches the API exactly once."""
    expected = decoded_reports(LINES)
    source = ReplayServer(LINES, drop_after=len(LINES) * 2 // 5)
    with live_api(actor_path, tmp_path) as (api, recorder, _):
        feed = FeedProcess(f"tcp://127.0.0.1:{source.port}", "--api", api, *FAST)
        try:
            wait_until(lambda: source.connections == 1 and source.drop_after is None, 30, "drop")
            time.sleep(1.5)  # the source is down: the feed's reconnects are refused
            source.restart()
            assert source.done.wait(30), feed.log()
            wait_until(lambda: recorder.count() >= sum(expected.values()), 30, "every report")
            time.sleep(0.5)  # anything posted twice would arrive now
        finally:
            code = feed.stop()
            source.close()
        assert code == 0, feed.log()
        assert recorder.reports == expected  # none lost, none twice
        assert source.connections == 2
        log = feed.log()
        assert "reconnecting in" in log and "connected" in log
        assert f"decoded {sum(expected.values())}, posted {sum(expected.values())}" in log
        # The store holds the vessels' tracks (some vessels' reports are all refused: MMSI not
        # nine digits, over 30 kn).
        vessels = {k[0] for k in expected if 100_000_000 <= k[0] <= 999_999_999}
        tracked = 0
        for mmsi in vessels:
            try:
                with urllib.request.urlopen(f"{api}/v1/vessels/{mmsi}/track", timeout=5) as r:
                    tracked += bool(json.loads(r.read()))
            except urllib.error.HTTPError as exc:
                assert exc.code == 404
        assert tracked >= len(vessels) // 2, (tracked, len(vessels))


def test_api_down_for_a_while_loses_nothing(actor_path: Path, tmp_path: Path) -> None:
    """503 with Retry-After, then refused connections: batches are kept and retried."""
    log_file = tmp_path / "log.nmea.gz"
    log_file.write_bytes(gzip.compress(b"\n".join(LINES) + b"\n"))
    expected = decoded_reports(LINES)
    with live_api(actor_path, tmp_path) as (_, recorder, port):
        proxy = TcpProxy(port)
        recorder.unavailable_until = time.monotonic() + 2.0  # first: 503 + Retry-After: 1

        def after_success(n: int) -> None:
            if n == 2:  # then: the API unreachable for 2 s
                threading.Timer(0.01, proxy.down).start()
                threading.Timer(2.0, proxy.up).start()

        recorder.on_success = after_success
        feed = FeedProcess(
            str(log_file), "--api", f"http://127.0.0.1:{proxy.port}", "--batch-reports", "200",
            *FAST,
        )  # fmt: skip
        try:
            code = feed.wait(60)  # a file: the feed ends by itself once all is posted
        finally:
            proxy.close()
        log = feed.log()
        assert code == 0, log
        assert recorder.refused >= 1 and "503; retrying in 1.0 s" in log
        assert "Connection refused" in log or "reset" in log.lower(), log
        # Nothing lost; a batch whose answer was cut off may have been sent twice (the store
        # counts the copies as duplicates), never more than one batch per outage.
        assert not expected - recorder.reports
        assert sum((recorder.reports - expected).values()) <= 200


def test_sigterm_posts_what_the_feed_holds(actor_path: Path, tmp_path: Path) -> None:
    log_file = tmp_path / "dma.nmea"
    log_file.write_bytes(DMA)
    with live_api(actor_path, tmp_path) as (api, recorder, _):
        # --realtime: the 5 recorded minutes take 5 minutes; nothing is posted for 60 s.
        feed = FeedProcess(
            str(log_file), "--api", api, "--realtime", "--batch-interval-s", "60",
            "--progress-s", "60",
        )  # fmt: skip
        feed.wait_for_log("feed: ", 30)
        time.sleep(3.0)
        assert recorder.count() == 0
        code = feed.stop()
        log = feed.log()
        assert code == 0, log
        assert "posting what is held" in log
        held = recorder.count()
        assert 0 < held < 1_014  # what 3 s of the recording held, not the whole file
        assert f"decoded {held}, posted {held} " in log.splitlines()[-1]  # none left behind


def test_udp_source_counts_bad_sentences_on_its_metrics(actor_path: Path, tmp_path: Path) -> None:
    bad = (DATA / "dma_aislib_ais250_excerpt.txt").read_bytes()  # 8 bad checksums, no times
    broken = (DATA / "pyais_nmea_data_sample_excerpt.txt").read_bytes()  # 23 empty, 5 orphans
    udp_port, metrics_port = free_port(), free_port()
    with live_api(actor_path, tmp_path) as (api, recorder, _):
        feed = FeedProcess(
            f"udp://127.0.0.1:{udp_port}", "--api", api, "--metrics-port", str(metrics_port),
            *FAST,
        )  # fmt: skip
        try:
            feed.wait_for_log("listening", 30)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                for datagram in (bad, broken):
                    for k in range(0, len(datagram.splitlines()), 10):  # 10 lines a datagram
                        lines = datagram.splitlines()[k : k + 10]
                        sock.sendto(b"\n".join(lines) + b"\n", ("127.0.0.1", udp_port))
                        time.sleep(0.002)
            wait_until(lambda: recorder.count() >= 15 + 122, 30, "the decoded reports")
            with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics") as r:
                text = r.read().decode()
        finally:
            code = feed.stop()
        assert code == 0, feed.log()
        assert 'vts_feed_rejected_total{reason="bad_checksum"} 8.0' in text
        assert 'vts_feed_rejected_total{reason="undecodable"} 23.0' in text
        # Parts still waiting count as incomplete once they are stale or the feed stops.
        assert "incomplete_multipart 5" in feed.log().splitlines()[-1]
        assert "vts_feed_sentences_total 176.0" in text
        assert "vts_feed_reports_decoded_total 137.0" in text
        assert "bad_checksum 8" in feed.log().splitlines()[-1]
        # No time in these logs: each report carries its receive time.
        (stamp,) = {ts[:10] for _, ts, _, _ in recorder.reports}
        assert stamp == time.strftime("%Y-%m-%d", time.gmtime())


def test_api_key_from_the_environment_and_a_refused_key_stops_the_feed(
    actor_path: Path, tmp_path: Path
) -> None:
    log_file = tmp_path / "stream.nmea"
    log_file.write_bytes(STREAM)
    created = subprocess.run(
        [
            sys.executable, "-m", "service.cli", "keys",
            "--database-url", f"sqlite:///{tmp_path / 'feed-api.sqlite3'}",
            "create", "--name", "feed", "--scope", "ingest",
        ],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    token = created.stdout.strip()
    with live_api(actor_path, tmp_path) as (api, recorder, _):
        wrong = FeedProcess(str(log_file), "--api", api, "--api-key", "vts_wrong", *FAST)
        assert wrong.wait(30) == 2
        assert "refused the key (401)" in wrong.log()
        assert recorder.count() == 0
        feed = FeedProcess(
            str(log_file), "--api", api, *FAST, env={**os.environ, "VTS_API_KEY": token}
        )
        assert feed.wait(30) == 0, feed.log()
    assert recorder.count() == 162


# --- the parts -------------------------------------------------------------------------------


def test_sources_parse_and_bad_ones_say_why() -> None:
    assert Source.parse("tcp://ais.example:5631") == Source("tcp", "ais.example", 5631)
    assert Source.parse("udp://:10110") == Source("udp", "0.0.0.0", 10110)
    assert Source.parse("udp://127.0.0.1:10110") == Source("udp", "127.0.0.1", 10110)
    assert Source.parse("logs/ais.nmea.gz").path == Path("logs/ais.nmea.gz")
    for bad, why in (("tcp://host", "port"), ("tcp://:5631", "host"), ("http://x:1", "source")):
        with pytest.raises(ValueError, match=why):
            Source.parse(bad)


def test_backoff_doubles_up_to_its_cap_and_resets() -> None:
    backoff = Backoff(0.5, 4.0)
    assert [backoff.delay() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    backoff.reset()
    assert backoff.delay() == 0.5


def test_report_times_come_from_the_sentence_else_the_receive_time() -> None:
    sentence = b"!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C"
    decoder = NmeaDecoder()
    got = [
        decoder.decode_line(b"\\s:42809,c:1635731889*00\\" + sentence, received_s=7),
        decoder.decode_line(b"\\s:1,c:1635731889123*00\\" + sentence, received_s=7),  # ms
        decoder.decode_line(sentence + b",r003669946,1325394060,1325394001", received_s=7),
    ]
    decoder.decode_line(b"$PGHP,1,2013,11,12,12,0,0,11,219,,2190067,1,62*26")
    got.append(decoder.decode_line(sentence, received_s=7))
    got.append(decoder.decode_line(sentence, received_s=7))
    assert [(r.t_s, r.time_source) for r in got if r is not None] == [
        (1_635_731_889, "tag_block"),
        (1_635_731_889, "tag_block"),
        (1_325_394_060, "uscg"),
        (1_384_257_600, "pghp"),
        (7, "received"),
    ]


def test_report_body_is_the_api_form_with_sentinels_passed_on() -> None:
    # gpsd_ais-18-27.log: a type 27 with SOG and COG "not available"? Use a known type 1.
    decoder = NmeaDecoder()
    report = decoder.decode_line(b"!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C", received_s=0)
    assert report is not None
    body = report_body(report)
    assert body == {
        "mmsi": 477553000,
        "timestamp": "1970-01-01T00:00:00Z",
        "lat": 47.582833,
        "lon": -122.345833,
        "sog": 0.0,
        "cog": 51.0,
        "heading": 181,
        "nav_status": 5,
    }


def test_api_rejection_reasons_are_counted_without_their_particulars() -> None:
    assert reason_key("position jump: implies 41 kn to the stored fix at 2013-11-12T12:00Z") == (
        "position jump"
    )
    assert reason_key("lat 91 means 'position not available' (ITU-R M.1371)") == (
        "lat # means 'position not available'"
    )
    assert reason_key("sog 35.5 kn is above the 30 kn cleaning limit") == (
        "sog # kn is above the # kn cleaning limit"
    )
    assert Counter(map(reason_key, ["mmsi must have nine digits (1-2), got 3"] * 2)) == {
        "mmsi must have nine digits": 2
    }


def test_a_multipart_part_waiting_over_ten_seconds_counts_as_incomplete() -> None:
    part1 = b"!AIVDM,2,1,9,B,55R3Vn82=ILTQ3KKS>1<D60Dq@E918U<F222221J1`?164vc03S1CCAD,0*2A"
    single = b"!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C"
    decoder = NmeaDecoder()
    assert decoder.decode_line(part1, received_s=100) is None
    decoder.decode_line(single, received_s=105)
    assert decoder.counts.incomplete_multipart == 0  # may still be completed
    decoder.decode_line(single, received_s=111)
    assert decoder.counts.incomplete_multipart == 1
    decoder.finish()
    assert decoder.counts.incomplete_multipart == 1  # counted once


def test_the_feed_runs_on_the_service_dependencies_only() -> None:
    """What the image holds: no training code, polars or torch behind ``vts feed``."""
    blocked = ["torch", "polars", "pyarrow", "matplotlib", "scipy", "onnx", "training", "httpx"]
    code = f"""
import sys
for name in {blocked!r}:
    sys.modules[name] = None
from service.cli import build_parser
from service.feed import report_body
from service.nmea import NmeaDecoder
args = build_parser().parse_args(["feed", "udp://:10110", "--api", "http://api:8000"])
assert args.func.__module__ == "service.feed"
r = NmeaDecoder().decode_line(b"!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C", received_s=0)
print(report_body(r)["mmsi"])
"""
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0 and run.stdout.strip() == "477553000", run.stderr[-2000:]


def test_the_commented_compose_feed_service_is_valid_once_uncommented() -> None:
    import re

    import yaml

    text = (REPO / "docker-compose.yml").read_text()
    lines = text.splitlines()
    start = lines.index("  # feed:")
    end = next(i for i in range(start + 1, len(lines)) if not lines[i].startswith("  #   "))
    uncommented = lines[:start] + ["  " + ln[4:] for ln in lines[start:end]] + lines[end:]
    services = yaml.safe_load("\n".join(uncommented))["services"]
    feed, api = services["feed"], services["api"]
    assert feed["image"] == api["image"]
    command = feed["command"]
    assert command[:4] == ["python", "-m", "service.cli", "feed"]
    assert command[command.index("--api") + 1] == "http://api:8000"
    assert feed["depends_on"] == {"api": {"condition": "service_healthy"}}
    port = command[command.index("--metrics-port") + 1]
    assert f"127.0.0.1:{port}/metrics" in " ".join(feed["healthcheck"]["test"])
    assert re.fullmatch(r"\$\{\w+:\?[^}]*\}", feed["environment"]["VTS_API_KEY"])
    assert "ports" not in feed  # a TCP client; nothing to publish
    assert f'"feed:{port}"' in (REPO / "deploy" / "prometheus.yml").read_text()  # its scrape job
