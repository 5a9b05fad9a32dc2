"""Smoke test of a running service (the built image, in scripts/image_test.sh): readiness, ingest of
real reports (tests/data NOAA excerpt), a forecast, /metrics; after `vts feed` ran, that its
reports arrived. Standard library only; exits non-zero with the reason.

    python scripts/image_smoke.py --api http://127.0.0.1:8000 --wait-ready 60 --phase before-feed
    python scripts/image_smoke.py --api http://127.0.0.1:8000 --phase after-feed
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"


def call(api: str, method: str, path: str, body: Any = None) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(
        api + path, data=data, method=method, headers={"content-type": "application/json"}
    )
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            raw = response.read()
            status = response.status
    except urllib.error.HTTPError as exc:
        raw, status = exc.read(), exc.code
    text = raw.decode()
    try:
        return status, json.loads(text)
    except json.JSONDecodeError:
        return status, text


def ingested(api: str) -> float:
    status, text = call(api, "GET", "/metrics")
    assert status == 200, status
    return sum(
        float(v) for v in re.findall(r"^vts_reports_ingested_total\{.*\} (\S+)$", text, re.M)
    )


def wait_ready(api: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            status, body = call(api, "GET", "/readyz")
            if status == 200:
                return
        except OSError as exc:
            body = str(exc)
        if time.monotonic() > deadline:
            raise SystemExit(f"image smoke: not ready after {seconds} s: {body}")
        time.sleep(0.5)


def before_feed(api: str) -> None:
    status, body = call(api, "GET", "/healthz")
    assert status == 200, (status, body)
    # Real reports: every row of the vessels in the 2022 MarineCadastre excerpt.
    with (DATA / "marinecadastre_2022-01-03_excerpt.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    reports = [
        {
            "mmsi": int(r["MMSI"]),
            "timestamp": r["BaseDateTime"] + "Z",
            "lat": float(r["LAT"]),
            "lon": float(r["LON"]),
            **({"sog": float(r["SOG"])} if r["SOG"] else {}),
            **({"cog": float(r["COG"])} if r["COG"] else {}),
        }
        for r in rows
    ]
    status, body = call(api, "POST", "/v1/positions/batch", {"reports": reports})
    assert status == 200 and body["accepted"] >= 90, (status, str(body)[:500])
    mmsi = 338148873  # CAZADOR, the file's first row
    status, forecast = call(api, "GET", f"/v1/vessels/{mmsi}/forecast?horizon_h=4")
    assert status == 200, (status, forecast)
    assert [p["horizon_h"] for p in forecast["points"]] == [1, 2, 3, 4], forecast
    last = max(r["timestamp"] for r in reports if r["mmsi"] == mmsi)
    assert forecast["origin"]["timestamp"] == last, (forecast["origin"], last)
    status, batch = call(api, "POST", "/v1/forecasts", {"mmsis": [mmsi, 111111111]})
    assert status == 200 and batch["missing"] == [111111111], batch
    assert ingested(api) >= len(reports)
    status, ready = call(api, "GET", "/readyz")
    assert status == 200, ready
    print(f"image smoke: {body['accepted']} reports accepted, forecast by {forecast['method']}")


def after_feed(api: str, before: float) -> None:
    total = ingested(api)
    assert total - before >= 1014, (before, total)  # every report of the log reached the API
    print(f"image smoke: {total - before:.0f} reports from vts feed ingested")


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--api", required=True)
    parser.add_argument("--wait-ready", type=float, default=0.0)
    parser.add_argument("--phase", choices=("before-feed", "after-feed"), required=True)
    args = parser.parse_args()
    api = args.api.rstrip("/")
    marker = Path("/tmp/vts-image-smoke-ingested.json")
    if args.wait_ready:
        wait_ready(api, args.wait_ready)
    try:
        if args.phase == "before-feed":
            before_feed(api)
            marker.write_text(json.dumps({"ingested": ingested(api)}))
        else:
            after_feed(api, json.loads(marker.read_text())["ingested"])
    except AssertionError as exc:
        print(f"image smoke ({args.phase}) failed: {str(exc)[:2000]}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
