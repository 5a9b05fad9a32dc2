"""``vts feed``: AIS from a live NMEA 0183 stream (or a log) into ``POST /v1/positions/batch``.

A VTS centre's AIS arrives as NMEA sentences over TCP or UDP (AIS-catcher, rtl-ais, gpsd, a
national network's stream). This process is the bridge: it reads the stream, decodes it with
:mod:`service.nmea` (pyais), and posts the position reports to the API in batches, every second or
every 500 reports, whichever comes first. It cleans nothing: the API validates every report and
says why it rejects one (lat 91, a 30 kn jump, ...), and the feed counts those reasons.

Sources: ``tcp://host:port`` (the feed connects; when the source drops or refuses, it reconnects
with capped exponential backoff), ``udp://[host]:port`` (the feed listens; host defaults to
0.0.0.0), or a file (plain or gzip; ``--realtime`` replays it at the pace of its report times).

Delivery: a batch leaves the feed's memory only once the API has answered 200. A 503 (or 429) keeps
the batch and retries after ``Retry-After``; a refused or broken connection retries with capped
backoff. A batch whose answer was lost can be sent twice: the window store counts the second copy
as duplicates, so every report is stored once. The reader stops reading (TCP backpressure) while
``--max-pending`` reports wait. SIGTERM or SIGINT: stop reading, post what is held (for at most
``--drain-timeout-s``), exit 0. 401/403: the key is wrong; the feed exits 2 rather than drop data.

Progress: one log line every ``--progress-s`` seconds (lines and sentences read, reports decoded,
rejected with reasons, posted), and the same as Prometheus counters on ``--metrics-port``.
"""

from __future__ import annotations

import argparse
import contextlib
import gzip
import http.client
import logging
import os
import re
import signal
import socket
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final
from urllib.parse import urlsplit

import orjson

from service.nmea import NmeaCounts, NmeaDecoder, NmeaPosition

log = logging.getLogger("vts.feed")

#: Decoder counts that are reasons a sentence or message was not turned into a report.
DECODE_REJECTIONS: Final = ("bad_checksum", "malformed", "incomplete_multipart", "undecodable")
_NUMBER: Final = re.compile(r"-?\d+(?:\.\d+)?(?:e-?\d+)?")


@dataclass(frozen=True)
class Source:
    """Where the sentences come from."""

    kind: str  # "tcp", "udp" or "file"
    host: str = ""
    port: int = 0
    path: Path | None = None

    @classmethod
    def parse(cls, text: str) -> Source:
        """``tcp://host:port``, ``udp://[host]:port`` or a file path."""
        if text.startswith(("tcp://", "udp://")):
            parts = urlsplit(text)
            if parts.port is None:
                raise ValueError(f"{text}: a port is needed (tcp://host:port, udp://[host]:port)")
            host = parts.hostname or ""
            if parts.scheme == "tcp" and not host:
                raise ValueError(f"{text}: tcp:// needs a host")
            return cls(parts.scheme, host or "0.0.0.0", parts.port)
        if "://" in text:
            raise ValueError(f"{text}: the source is tcp://host:port, udp://[host]:port or a file")
        return cls("file", path=Path(text))

    def __str__(self) -> str:
        return str(self.path) if self.kind == "file" else f"{self.kind}://{self.host}:{self.port}"


@dataclass
class FeedConfig:
    """Settings of one feed process (the command-line flags)."""

    source: Source
    api: str
    api_key: str | None = None
    realtime: bool = False
    batch_reports: int = 500
    batch_interval_s: float = 1.0
    progress_s: float = 60.0
    metrics_port: int | None = None
    metrics_host: str = "127.0.0.1"
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 30.0
    max_retry_after_s: float = 60.0
    max_pending: int = 200_000
    http_timeout_s: float = 30.0
    drain_timeout_s: float = 30.0


@dataclass
class FeedStats:
    """What the feed has done; read by the progress line and the Prometheus collector."""

    decoder: NmeaCounts = field(default_factory=NmeaCounts)
    decoded: int = 0
    posted_batches: int = 0
    posted_reports: int = 0
    accepted: int = 0
    api_rejected: Counter[str] = field(default_factory=Counter)
    post_failures: Counter[str] = field(default_factory=Counter)
    dropped: Counter[str] = field(default_factory=Counter)
    source_connects: int = 0
    source_failures: int = 0

    def rejected(self) -> dict[str, int]:
        """Reports or sentences not posted (decoder reasons) or refused (API reasons)."""
        out = {k: getattr(self.decoder, k) for k in DECODE_REJECTIONS if getattr(self.decoder, k)}
        out.update({f"api {k}": v for k, v in self.api_rejected.items()})
        out.update({f"dropped ({k})": v for k, v in self.dropped.items()})
        return out


def report_body(position: NmeaPosition) -> dict[str, Any]:
    """The API's JSON form of a decoded report (absent fields left out; sentinels passed on)."""
    assert position.t_s is not None
    body: dict[str, Any] = {
        "mmsi": position.mmsi,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(position.t_s)),
        "lat": position.lat,
        "lon": position.lon,
    }
    if position.sog_kn is not None:
        body["sog"] = position.sog_kn
    if position.cog_deg is not None:
        body["cog"] = position.cog_deg
    if position.heading_deg is not None:
        body["heading"] = int(position.heading_deg)
    if position.vessel_type is not None:
        body["vessel_type"] = position.vessel_type
    if position.nav_status is not None:
        body["nav_status"] = position.nav_status
    return body


def reason_key(error: str) -> str:
    """An API rejection reason without its particulars (numbers, times, the text after the
    first colon or parenthesis), so that reasons can be counted: ``position jump``."""
    head = error.split(": ", 1)[0].split(" (", 1)[0]
    return _NUMBER.sub("#", head).strip()[:60] or "unknown"


class Pending:
    """Reports decoded and not yet accepted by the API (thread-safe; bounded by backpressure)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._items: deque[dict[str, Any]] = deque()
        self._cond = threading.Condition()
        self.closed = False
        """No more reports will come (end of file, or stopping)."""

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: dict[str, Any], stop: threading.Event) -> bool:
        """Add a report, waiting while the buffer is full (not once stopping: a decoded report
        is never dropped); False when stopping."""
        with self._cond:
            while len(self._items) >= self.limit and not stop.is_set():
                self._cond.wait(0.2)
            self._items.append(item)
            if len(self._items) == 1 or len(self._items) % 100 == 0:
                self._cond.notify_all()
            return not stop.is_set()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def wait_for(self, n: int, timeout_s: float) -> None:
        """Until ``n`` reports wait, the source is closed, or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while len(self._items) < n and not self.closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._cond.wait(left)

    def peek(self, n: int) -> list[dict[str, Any]]:
        with self._cond:
            return [self._items[i] for i in range(min(n, len(self._items)))]

    def drop(self, n: int) -> None:
        with self._cond:
            for _ in range(n):
                self._items.popleft()
            self._cond.notify_all()


class ApiClient:
    """One keep-alive HTTP(S) connection to the API; reconnects after any failure."""

    def __init__(self, api: str, api_key: str | None, timeout_s: float) -> None:
        parts = urlsplit(api.rstrip("/"))
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"--api {api}: expected http(s)://host[:port]")
        self.https = parts.scheme == "https"
        self.host = parts.hostname
        self.port = parts.port or (443 if self.https else 80)
        self.path = (parts.path or "") + "/v1/positions/batch"
        self.timeout_s = timeout_s
        self.headers = {"content-type": "application/json", "user-agent": "vts-feed"}
        if api_key:
            self.headers["x-api-key"] = api_key
        self._conn: http.client.HTTPConnection | None = None

    def post(self, body: bytes) -> tuple[int, dict[str, str], bytes]:
        """POST a batch; (status, lower-case headers, body). Raises OSError/HTTPException."""
        if self._conn is None:
            cls = http.client.HTTPSConnection if self.https else http.client.HTTPConnection
            self._conn = cls(self.host, self.port, timeout=self.timeout_s)
        try:
            self._conn.request("POST", self.path, body=body, headers=self.headers)
            response = self._conn.getresponse()
            data = response.read()
        except (OSError, http.client.HTTPException):
            self.close()
            raise
        headers = {k.lower(): v for k, v in response.getheaders()}
        if response.will_close:
            self.close()
        return response.status, headers, data

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None


class Backoff:
    """Capped exponential backoff: initial, 2x, 4x, ... up to the cap; reset on success."""

    def __init__(self, initial_s: float, cap_s: float) -> None:
        self.initial_s, self.cap_s = initial_s, cap_s
        self.next_s = initial_s

    def delay(self) -> float:
        now, self.next_s = self.next_s, min(self.cap_s, self.next_s * 2)
        return now

    def reset(self) -> None:
        self.next_s = self.initial_s


class FatalFeedError(RuntimeError):
    """The API refuses the feed for good (wrong key); carry on would drop every report."""


class Feed:
    """The reader thread (source -> decoder -> pending) and the poster (pending -> API)."""

    def __init__(self, config: FeedConfig) -> None:
        self.config = config
        self.stats = FeedStats()
        self.decoder = NmeaDecoder(counts=self.stats.decoder)
        self.pending = Pending(config.max_pending)
        self.stop = threading.Event()
        self.client = ApiClient(config.api, config.api_key, config.http_timeout_s)
        self._reader_error: BaseException | None = None
        self._last_progress = time.monotonic()

    # --- reading -----------------------------------------------------------------------------

    def _lines(self) -> Iterator[bytes]:
        source = self.config.source
        if source.kind == "file":
            yield from self._file_lines()
        elif source.kind == "tcp":
            yield from self._tcp_lines()
        else:
            yield from self._udp_lines()

    def _file_lines(self) -> Iterator[bytes]:
        path = self.config.source.path
        assert path is not None
        with path.open("rb") as raw:
            magic = raw.read(2)
            raw.seek(0)
            handle: IO[bytes] = (
                gzip.GzipFile(fileobj=raw) if magic == b"\x1f\x8b" else raw  # type: ignore[assignment]
            )
            self.stats.source_connects += 1
            for line in handle:
                if self.stop.is_set():
                    return
                yield line

    def _tcp_lines(self) -> Iterator[bytes]:
        source = self.config.source
        backoff = Backoff(self.config.backoff_initial_s, self.config.backoff_max_s)
        while not self.stop.is_set():
            try:
                sock = socket.create_connection((source.host, source.port), timeout=10.0)
            except OSError as exc:
                self.stats.source_failures += 1
                wait = backoff.delay()
                log.warning("source %s: %s; reconnecting in %.1f s", source, exc, wait)
                self.stop.wait(wait)
                continue
            self.stats.source_connects += 1
            log.info("source %s: connected", source)
            sock.settimeout(1.0)
            buffer = b""  # a partial line never carries over to the next connection
            try:
                while not self.stop.is_set():
                    try:
                        chunk = sock.recv(65536)
                    except TimeoutError:
                        continue
                    if not chunk:
                        raise ConnectionResetError("the source closed the connection")
                    backoff.reset()
                    buffer += chunk
                    *lines, buffer = buffer.split(b"\n")
                    yield from lines
            except OSError as exc:
                self.stats.source_failures += 1
                wait = backoff.delay()
                log.warning("source %s: %s; reconnecting in %.1f s", source, exc, wait)
                self.stop.wait(wait)
            finally:
                sock.close()

    def _udp_lines(self) -> Iterator[bytes]:
        source = self.config.source
        family = socket.AF_INET6 if ":" in source.host else socket.AF_INET
        with socket.socket(family, socket.SOCK_DGRAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            sock.bind((source.host, source.port))
            sock.settimeout(1.0)
            self.stats.source_connects += 1
            log.info("source %s: listening", source)
            while not self.stop.is_set():
                try:
                    datagram = sock.recv(65536)
                except TimeoutError:
                    continue
                yield from datagram.split(b"\n")

    def _read(self) -> None:
        """Reader thread: every line through the decoder; reports into ``pending``."""
        stats, realtime = self.stats, self.config.realtime
        first: tuple[float, int] | None = None  # (monotonic, report time) of the first report
        try:
            for line in self._lines():
                if not line.strip():
                    continue
                report = self.decoder.decode_line(line, received_s=int(time.time()))
                if report is None:
                    continue
                stats.decoded += 1
                if realtime and report.time_source != "received" and report.t_s is not None:
                    if first is None:
                        first = (time.monotonic(), report.t_s)
                    ahead = first[0] + (report.t_s - first[1]) - time.monotonic()
                    if ahead > 0:
                        self.stop.wait(ahead)  # a stop ends the wait; the report is still kept
                if not self.pending.put(report_body(report), self.stop):
                    return
        except BaseException as exc:  # reported by the poster, which then exits non-zero
            self._reader_error = exc
            log.exception("reading %s failed", self.config.source)
        finally:
            self.decoder.finish()
            self.pending.close()

    # --- posting -----------------------------------------------------------------------------

    def _post_batch(self, batch: list[dict[str, Any]], deadline: float | None) -> bool:
        """Post until the API answers 200 (True) or the deadline passes / stop (False)."""
        stats, config = self.stats, self.config
        body = orjson.dumps({"reports": batch})
        backoff = Backoff(config.backoff_initial_s, config.backoff_max_s)
        while True:
            wait: float
            try:
                status, headers, data = self.client.post(body)
            except (OSError, http.client.HTTPException) as exc:
                stats.post_failures["connection"] += 1
                wait = backoff.delay()
                log.warning("POST %s: %s; retrying in %.1f s", config.api, exc, wait)
            else:
                if status == 200:
                    try:
                        answer = orjson.loads(data)
                    except orjson.JSONDecodeError:
                        log.warning("POST %s: 200 without a JSON body", config.api)
                        answer = {}
                    stats.posted_batches += 1
                    stats.posted_reports += len(batch)
                    stats.accepted += int(answer.get("accepted", 0))
                    for item in answer.get("rejected", []):
                        stats.api_rejected[reason_key(str(item.get("error", "")))] += 1
                    return True
                if status in (401, 403):
                    raise FatalFeedError(f"the API refused the key ({status}): {data[:200]!r}")
                if status in (503, 429) or status >= 500:
                    stats.post_failures[str(status)] += 1
                    wait = _retry_after(headers.get("retry-after"), backoff)
                    wait = min(wait, config.max_retry_after_s)
                    log.warning("POST %s: %d; retrying in %.1f s", config.api, status, wait)
                else:  # 413, 422: the batch itself is refused; retrying cannot help
                    stats.dropped[f"http {status}"] += len(batch)
                    log.error("POST %s: %d %s; batch dropped", config.api, status, data[:300])
                    return True
            if deadline is not None and time.monotonic() + wait > deadline:
                return False
            if deadline is None and self.stop.wait(wait):
                return False  # stopping: the drain takes over with its own deadline
            if deadline is not None:
                time.sleep(wait)

    def _progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_progress < self.config.progress_s:
            return
        self._last_progress = now
        s = self.stats
        rejected = "; ".join(f"{k} {v}" for k, v in sorted(s.rejected().items())) or "none"
        log.info(
            "feed: lines %d, sentences %d, decoded %d, posted %d (accepted %d), pending %d, "
            "rejected: %s",
            s.decoder.lines,
            s.decoder.sentences,
            s.decoded,
            s.posted_reports,
            s.accepted,
            len(self.pending),
            rejected,
        )

    def run(self) -> int:
        """Read and post until the source ends (a file) or a stop; the process's exit code."""
        config = self.config
        reader = threading.Thread(target=self._read, name="vts-feed-reader", daemon=True)
        reader.start()
        code = 0
        try:
            while not self.stop.is_set():
                self.pending.wait_for(config.batch_reports, config.batch_interval_s)
                self._progress()
                batch = self.pending.peek(config.batch_reports)
                if not batch:
                    if self.pending.closed:
                        break
                    continue
                if self._post_batch(batch, deadline=None):
                    self.pending.drop(len(batch))
            code = self._drain()
        except FatalFeedError as exc:
            log.error("%s", exc)
            self.stop.set()
            code = 2
        reader.join(timeout=5.0)
        self.client.close()
        self._progress(force=True)
        if self._reader_error is not None and code == 0:
            code = 1
        return code

    def _drain(self) -> int:
        """Post what is held (after a stop, for at most the drain timeout); 0 if all went."""
        self.stop.set()
        deadline = time.monotonic() + self.config.drain_timeout_s
        while len(self.pending):
            batch = self.pending.peek(self.config.batch_reports)
            if not self._post_batch(batch, deadline=deadline):
                left = len(self.pending)
                self.stats.dropped["drain timeout"] += left
                log.error("stopping: %d reports not posted within the drain timeout", left)
                return 1
            self.pending.drop(len(batch))
        return 0


def _retry_after(value: str | None, backoff: Backoff) -> float:
    if value is not None:
        with contextlib.suppress(ValueError):
            return max(0.0, float(value))
    return backoff.delay()


def serve_metrics(feed: Feed, host: str, port: int) -> None:
    """Prometheus counters of the feed on http://host:port/metrics (a daemon thread)."""
    from prometheus_client import CollectorRegistry, start_http_server
    from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

    class Collector:
        def collect(self) -> Iterable[Any]:
            s = feed.stats
            simple = (
                ("vts_feed_lines", "Lines read from the source.", s.decoder.lines),
                ("vts_feed_sentences", "AIS sentences read.", s.decoder.sentences),
                ("vts_feed_reports_decoded", "Position reports decoded.", s.decoded),
                ("vts_feed_reports_posted", "Reports the API answered 200 for.", s.posted_reports),
                ("vts_feed_reports_accepted", "Reports the API accepted.", s.accepted),
                ("vts_feed_batches_posted", "Batches the API answered 200 for.", s.posted_batches),
                ("vts_feed_source_connects", "Source connections made.", s.source_connects),
                ("vts_feed_source_failures", "Source connections failed/lost.", s.source_failures),
            )
            for name, doc, value in simple:
                yield CounterMetricFamily(name, doc, value=value)
            rejected = CounterMetricFamily(
                "vts_feed_rejected",
                "Sentences/messages not decoded, by reason (checksum, malformed, ...).",
                labels=["reason"],
            )
            for reason in DECODE_REJECTIONS:
                rejected.add_metric([reason], getattr(s.decoder, reason))
            yield rejected
            api = CounterMetricFamily(
                "vts_feed_api_rejected", "Reports the API rejected, by reason.", labels=["reason"]
            )
            for reason, n in s.api_rejected.items():
                api.add_metric([reason], n)
            yield api
            failures = CounterMetricFamily(
                "vts_feed_post_failures", "Failed POSTs (retried), by kind.", labels=["kind"]
            )
            for kind, n in s.post_failures.items():
                failures.add_metric([kind], n)
            yield failures
            dropped = CounterMetricFamily(
                "vts_feed_reports_dropped", "Reports given up, by reason.", labels=["reason"]
            )
            for reason, n in s.dropped.items():
                dropped.add_metric([reason], n)
            yield dropped
            yield GaugeMetricFamily(
                "vts_feed_pending_reports", "Reports waiting to be posted.", value=len(feed.pending)
            )

    registry = CollectorRegistry(auto_describe=True)
    registry.register(Collector())
    start_http_server(port, addr=host, registry=registry)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``vts feed`` flags."""
    parser.add_argument("source", help="tcp://host:port, udp://[host]:port, or an NMEA file")
    parser.add_argument("--api", required=True, help="the API's base URL, e.g. http://api:8000")
    parser.add_argument("--api-key", default=None, help="X-API-Key for /v1 (default: $VTS_API_KEY)")
    parser.add_argument(
        "--realtime", action="store_true", help="replay a file at the pace of its report times"
    )
    parser.add_argument("--batch-reports", type=int, default=500, help="most reports per POST")
    parser.add_argument(
        "--batch-interval-s", type=float, default=1.0, help="post at least this often (s)"
    )
    parser.add_argument(
        "--progress-s", type=float, default=60.0, help="seconds between progress log lines"
    )
    parser.add_argument(
        "--metrics-port", type=int, default=None, help="serve Prometheus counters on this port"
    )
    parser.add_argument("--metrics-host", default="127.0.0.1", help="address of --metrics-port")
    parser.add_argument(
        "--backoff-max-s", type=float, default=30.0, help="longest wait between reconnects (s)"
    )
    parser.add_argument(
        "--max-pending", type=int, default=200_000, help="reports held before reading pauses"
    )
    parser.add_argument(
        "--drain-timeout-s", type=float, default=30.0, help="on SIGTERM, post for at most (s)"
    )
    parser.add_argument("--log-level", default=os.environ.get("VTS_LOG_LEVEL", "INFO"))
    parser.set_defaults(func=main)


def _configure_logging(level: str) -> None:
    logger = logging.getLogger("vts")
    logger.setLevel(level.upper())
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False


def main(args: argparse.Namespace) -> int:
    """Run ``vts feed`` with parsed arguments; the exit code."""
    _configure_logging(args.log_level)
    try:
        source = Source.parse(args.source)
        if source.kind == "file" and not (source.path and source.path.is_file()):
            raise ValueError(f"{args.source}: file not found")
        config = FeedConfig(
            source=source,
            api=args.api,
            api_key=args.api_key or os.environ.get("VTS_API_KEY") or None,
            realtime=args.realtime,
            batch_reports=args.batch_reports,
            batch_interval_s=args.batch_interval_s,
            progress_s=args.progress_s,
            metrics_port=args.metrics_port,
            metrics_host=args.metrics_host,
            backoff_max_s=args.backoff_max_s,
            max_pending=args.max_pending,
            drain_timeout_s=args.drain_timeout_s,
        )
        feed = Feed(config)
    except ValueError as exc:
        print(f"vts feed: {exc}", file=sys.stderr)
        return 2
    if not 1 <= config.batch_reports <= 10_000:
        print("vts feed: --batch-reports must be within 1..10000", file=sys.stderr)
        return 2

    def on_signal(signum: int, frame: object) -> None:
        log.info("signal %d: posting what is held, then stopping", signum)
        feed.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if config.metrics_port is not None:
        serve_metrics(feed, config.metrics_host, config.metrics_port)
    log.info("feed: %s -> %s", config.source, config.api)
    return feed.run()
