"""What the ``vts feed`` tests run against: the real app under uvicorn on 127.0.0.1 (with a
recorder in front that can also answer 503), a loopback TCP server that replays a real NMEA log
and can be dropped and restarted, and the feed itself as a ``vts feed`` subprocess."""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import uvicorn

from service.app import create_app
from service.config import Settings
from service.feed import report_body
from service.nmea import NmeaDecoder
from tests.faults.tcp_proxy import free_port

REPO = Path(__file__).resolve().parents[2]

Key = tuple[int, str, float, float]


def key(report: dict[str, Any]) -> Key:
    """What identifies a report in these tests: MMSI, time and position."""
    return (report["mmsi"], report["timestamp"], report["lat"], report["lon"])


def decoded_reports(lines: list[bytes]) -> Counter[Key]:
    """The reports a log holds, decoded once offline (each sentence here has its own time)."""
    decoder = NmeaDecoder()
    out: Counter[Key] = Counter()
    for line in lines:
        report = decoder.decode_line(line)
        if report is not None:
            assert report.t_s is not None
            out[key(report_body(report))] += 1
    return out


class Recorder:
    """ASGI wrapper of the real app: records every report of a batch the app answered 200 for;
    while ``unavailable_until`` is in the future it answers 503 with Retry-After: 1 instead."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.lock = threading.Lock()
        self.reports: Counter[Key] = Counter()
        self.batches: list[int] = []
        self.refused = 0
        self.unavailable_until = 0.0
        self.on_success: Callable[[int], None] | None = None

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope["path"] != "/v1/positions/batch":
            await self.app(scope, receive, send)
            return
        chunks = []
        while True:
            message = await receive()
            chunks.append(message.get("body", b""))
            if not message.get("more_body"):
                break
        body = b"".join(chunks)
        if time.monotonic() < self.unavailable_until:
            with self.lock:
                self.refused += 1
            await send(
                {
                    "type": "http.response.start",
                    "status": 503,
                    "headers": [(b"retry-after", b"1"), (b"content-type", b"application/json")],
                }
            )
            await send({"type": "http.response.body", "body": b'{"detail": "down"}'})
            return
        delivered = False
        status: list[int] = []

        async def replay() -> dict[str, Any]:
            nonlocal delivered
            if delivered:
                return {"type": "http.disconnect"}
            delivered = True
            return {"type": "http.request", "body": body, "more_body": False}

        async def capture(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status.append(message["status"])
            await send(message)

        await self.app(scope, replay, capture)
        if status == [200]:
            reports = json.loads(body)["reports"]
            with self.lock:
                self.reports.update(key(r) for r in reports)
                self.batches.append(len(reports))
                n = len(self.batches)
            if self.on_success is not None:
                self.on_success(n)

    def count(self) -> int:
        with self.lock:
            return sum(self.reports.values())


@contextlib.contextmanager
def live_api(actor_path: Path, tmp_path: Path) -> Iterator[tuple[str, Recorder, int]]:
    """The real app (in-process window store, SQLite) under uvicorn on a spare loopback port."""
    settings = Settings(
        model_path=actor_path,
        redis_url=None,
        database_url=f"sqlite:///{tmp_path / 'feed-api.sqlite3'}",
        retry_after_s=1,
    )
    recorder = Recorder(create_app(settings))
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(recorder, host="127.0.0.1", port=port, log_config=None, lifespan="on")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        assert thread.is_alive(), "uvicorn stopped while starting"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}", recorder, port
    finally:
        server.should_exit = True
        thread.join(timeout=15)


class ReplayServer:
    """A TCP source on loopback (as AIS-catcher or a national stream serves one): sends the log's
    lines to each client in turn, continuing where the last connection stopped. ``drop_after``
    lines into the stream it closes the connection and stops listening (the source is down) until
    :meth:`restart`."""

    def __init__(self, lines: list[bytes], *, drop_after: int | None = None, pace_s: float = 0.0):
        self.lines = lines
        self.port = free_port()
        self.sent = 0
        self.drop_after = drop_after
        self.pace_s = pace_s
        self.connections = 0
        self.done = threading.Event()
        self._stop = threading.Event()
        self._listener: socket.socket | None = None
        self.restart()

    def restart(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(4)
        listener.settimeout(0.2)
        self._listener = listener
        threading.Thread(target=self._serve, args=(listener,), daemon=True).start()

    def _serve(self, listener: socket.socket) -> None:
        with listener:
            while not self._stop.is_set():
                try:
                    conn, _ = listener.accept()
                except TimeoutError:
                    continue
                except OSError:
                    return
                self.connections += 1
                with conn:
                    if self._send(conn):
                        listener.close()  # dropped: nothing listens until restart()
                        return

    def _send(self, conn: socket.socket) -> bool:
        """Send lines; True when the server drops here."""
        while self.sent < len(self.lines) and not self._stop.is_set():
            if self.drop_after is not None and self.sent >= self.drop_after:
                self.drop_after = None
                conn.shutdown(socket.SHUT_RDWR)
                return True
            end = min(self.sent + 50, len(self.lines))
            if self.drop_after is not None:
                end = min(end, self.drop_after)
            conn.sendall(b"".join(line + b"\r\n" for line in self.lines[self.sent : end]))
            self.sent = end
            if self.pace_s:
                time.sleep(self.pace_s)
        self.done.set()
        self._stop.wait()  # a live stream stays open
        return False

    def close(self) -> None:
        self._stop.set()
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.close()


class FeedProcess:
    """``vts feed ...`` as a subprocess; stderr collected line by line."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "feed", *args],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._collect, daemon=True)
        self._reader.start()

    def _collect(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            self.lines.append(line.rstrip("\n"))

    def log(self) -> str:
        return "\n".join(self.lines)

    def wait_for_log(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(text in line for line in self.lines):
            assert self.process.poll() is None or self._reader.is_alive(), self.log()
            assert time.monotonic() < deadline, f"no {text!r} in the feed's log:\n{self.log()}"
            time.sleep(0.05)

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM, then the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        return self.wait(timeout_s)

    def wait(self, timeout_s: float) -> int:
        try:
            code = self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise AssertionError(f"vts feed did not exit in {timeout_s} s:\n{self.log()}") from None
        self._reader.join(timeout=5)
        return code


def wait_until(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)
