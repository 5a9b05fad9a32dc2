"""Live recalibration of ``radius90_km`` through the running service, on waters the model never saw.

    python benchmarks/bench_live_recalibration.py --data DATASET --model MODEL.onnx --label NAME
        [--split test] [--window 1000] [--out reports/live-recalibration]

The raw tracktable reports of the dataset's ``--split`` voyages (for a leave-one-region-out
rotation's dataset: every voyage of the held-out file) are replayed in time order through the
app's HTTP API (``POST /v1/positions/batch``), all vessels together, and at every hourly origin of
the judged protocol (DESIGN, "How forecasts are judged": 10 h of continuous track behind, 4 h
ahead) the vessels due then are forecast with ``POST /v1/forecasts``; after each hour the app's
live verifier scores whatever has come true (:mod:`service.verification`), which moves the live
recalibration (:mod:`service.recalibration`). The replay runs twice on fresh databases: with the
recalibration off (``VTS_RADIUS_RECALIBRATION_WINDOW=0``: the sidecar's radii) and on
(``--window``). Coverage = share of the true positions (the cleaned track interpolated at each
point's time, as the judged replay scores) within the served ``radius90_km``, per horizon; bar
85-95 %. Beside them, what ``training.evaluation.calibration_report``'s replay of the same rule
(``live_scale``) gives on the first run's radii, so the served rule can be checked against the
offline one. The app runs in process (in-process window store, SQLite), its verifier
driven by the benchmark after every hour, not by its 1 s timer.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fastapi.testclient import TestClient  # noqa: E402

from service.app import create_app  # noqa: E402
from service.config import Settings  # noqa: E402
from service.core.ais import MAX_HORIZON_H, STEP_S  # noqa: E402
from service.core.geodesy import haversine_km  # noqa: E402
from service.core.model_card import ModelCard, sidecar_path  # noqa: E402
from service.core.uncertainty import RECALIBRATION_WINDOW  # noqa: E402
from service.report_validation import format_timestamp  # noqa: E402
from training.data.readers import tracktable_sources  # noqa: E402
from training.evaluation.calibration_report import BAR, live_scale  # noqa: E402
from training.evaluation.replay import replay_samples, voyage_reports  # noqa: E402
from training.provenance import code_revision  # noqa: E402

#: Reports per ingest request (the service's default slice).
INGEST_BATCH = 5_000


def _reports(voyages: pl.DataFrame, files: dict[str, Path], split: str) -> pl.DataFrame:
    """Every raw report of the split's voyages, by time (the replay's reports)."""
    frames = [
        raw.select("mmsi", "t_s", "lat", "lon")
        for _, raw, *_ in voyage_reports(voyages, files, split=split)
    ]
    return pl.concat(frames).unique().sort(["t_s", "mmsi"])


def live_run(
    model: Path,
    reports: pl.DataFrame,
    due: dict[int, list[int]],
    *,
    window: int,
) -> dict[str, Any]:
    """Replay ``reports`` through a fresh app; at each grid hour of ``due`` forecast its MMSIs.
    Returns the served forecasts by (mmsi, origin) and what the app's verification says."""
    t = reports.get_column("t_s").to_numpy()
    rows = reports.to_dicts()
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(
            model_path=model,
            redis_url=None,
            database_url=f"sqlite:///{Path(tmp) / 'vts.sqlite3'}",
            verification_interval_s=3600.0,  # the benchmark drives the verifier itself
            radius_recalibration_window=window,
            max_batch_reports=INGEST_BATCH,
        )
        served: dict[tuple[int, float], dict[str, Any]] = {}
        multipliers: list[tuple[float, list[float]]] = []
        started = time.time()
        since = format_timestamp(started - 5)
        with TestClient(create_app(settings)) as client:
            verifier = client.app.state.operations.verifier  # type: ignore[attr-defined]
            cursor = 0

            def ingest(upto: int) -> None:
                nonlocal cursor
                for lo in range(cursor, upto, INGEST_BATCH):
                    batch = [
                        {
                            "mmsi": int(r["mmsi"]),
                            "timestamp": format_timestamp(float(r["t_s"])),
                            "lat": float(r["lat"]),
                            "lon": float(r["lon"]),
                        }
                        for r in rows[lo : min(upto, lo + INGEST_BATCH)]
                    ]
                    answer = client.post("/v1/positions/batch", json={"reports": batch})
                    answer.raise_for_status()
                cursor = max(cursor, upto)

            for g in sorted(due):
                ingest(int(np.searchsorted(t, g, side="right")))
                client.portal.call(verifier.drain)
                body = {"mmsis": due[g], "horizon_h": MAX_HORIZON_H}
                answer = client.post("/v1/forecasts", json=body)
                answer.raise_for_status()
                for f in answer.json()["forecasts"]:
                    origin = (
                        np.datetime64(f["origin"]["timestamp"].rstrip("Z"), "s")
                        .astype(np.int64)
                        .item()
                    )
                    served[(int(f["mmsi"]), float(origin))] = f
                state = client.app.state.operations.recalibration  # type: ignore[attr-defined]
                m = state.multiplier() if state is not None else None
                multipliers.append((float(g), [1.0] * MAX_HORIZON_H if m is None else m.tolist()))
            ingest(len(rows))
            client.portal.call(verifier.drain)
            verification = client.get("/v1/verification", params={"since": since}).json()
        return {
            "served": served,
            "multipliers": multipliers,
            "verification": verification,
            "wall_s": time.time() - started,
        }


def coverage(errors: np.ndarray, radius: np.ndarray) -> dict[str, list[float]]:
    """Coverage and mean radius per horizon over the finite errors."""
    out: dict[str, list[float]] = {"coverage": [], "mean_radius_km": [], "rmse_km": []}
    for k in range(errors.shape[1]):
        ok = np.isfinite(errors[:, k]) & np.isfinite(radius[:, k])
        out["coverage"].append(float(np.mean(errors[ok, k] <= radius[ok, k])))
        out["mean_radius_km"].append(float(np.mean(radius[ok, k])))
        out["rmse_km"].append(float(np.sqrt(np.mean(errors[ok, k] ** 2))))
    return out


def main(argv: list[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a prepared dataset")
    parser.add_argument("--model", type=Path, required=True, help="an ONNX model with sidecar")
    parser.add_argument("--label", required=True, help="what the test is (e.g. 'NY held out')")
    parser.add_argument("--split", default="test")
    parser.add_argument("--window", type=int, default=RECALIBRATION_WINDOW)
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "live-recalibration")
    args = parser.parse_args(argv)

    voyages = pl.read_parquet(args.data / "voyages.parquet")
    files = tracktable_sources()
    rep = replay_samples(voyages, files, split=args.split, keep_tracks=True)
    assert rep.tracks is not None
    mmsi = np.array([tr.mmsi for tr in rep.tracks], np.int64)
    origin = rep.origin_t_s
    grid = np.ceil(origin / STEP_S) * STEP_S
    due: dict[int, list[int]] = {}
    for g, m in zip(grid.tolist(), mmsi.tolist(), strict=True):
        due.setdefault(int(g), []).append(int(m))
    reports = _reports(voyages, files, args.split)
    print(f"{args.label}: {len(origin)} judged origins, {reports.height} reports, {len(due)} hours")

    runs = {}
    for name, window in (("off", 0), ("on", args.window)):
        run = live_run(args.model, reports, due, window=window)
        lat = np.full((len(origin), MAX_HORIZON_H), np.nan)
        lon, radius = lat.copy(), lat.copy()
        matched = 0
        for i, key in enumerate(zip(mmsi.tolist(), origin.tolist(), strict=True)):
            f = run["served"].get(key)
            if f is None:
                continue
            matched += 1
            lat[i] = [p["lat"] for p in f["points"]]
            lon[i] = [p["lon"] for p in f["points"]]
            radius[i] = [p["radius90_km"] for p in f["points"]]
        errors = haversine_km(lat, lon, rep.samples.true_lat, rep.samples.true_lon)
        runs[name] = {
            "window": window,
            "matched": matched,
            "wall_s": run["wall_s"],
            **coverage(errors, radius),
            "final_multiplier": run["multipliers"][-1][1] if run["multipliers"] else None,
            "verification": run["verification"],
            "errors": errors,
            "radius": radius,
        }
        print(f"  {name}: {runs[name]['coverage']} ({matched} matched, {run['wall_s']:.0f} s)")
    off = runs["off"]
    scale = live_scale(off["errors"], off["radius"], origin, window=args.window)
    simulated = coverage(off["errors"], off["radius"] * scale)
    card = ModelCard.load(sidecar_path(args.model))
    doc = {
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": "python benchmarks/bench_live_recalibration.py " + shlex.join(sys.argv[1:]),
        "code_revision": code_revision(),
        "machine": f"{platform.machine()}, {len(os.sched_getaffinity(0))} CPUs",
        "label": args.label,
        "model": {"path": str(args.model), "version": card.version},
        "judged_origins": len(origin),
        "reports": reports.height,
        "hours": len(due),
        "bar": BAR,
        "runs": {
            name: {k: v for k, v in r.items() if k not in ("errors", "radius")}
            for name, r in runs.items()
        },
        "simulated_on_off_radii": simulated,
    }
    write(doc, args.out)


def _met(values: list[float]) -> str:
    return "met" if all(BAR[0] <= v <= BAR[1] for v in values) else "**missed**"


def _pct(values: list[float]) -> str:
    return " / ".join(f"{100 * v:.1f} %" for v in values)


def _km(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def write(doc: dict[str, Any], out: Path) -> None:
    """Merge ``doc`` into ``OUT.json`` under its label (one entry per test) and rewrite
    ``OUT.md`` from every entry."""
    path = out.with_suffix(".json")
    tests = json.loads(path.read_text())["tests"] if path.is_file() else {}
    tests[doc["label"]] = doc
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"tests": tests}, indent=1) + "\n")
    lines = [
        "# Live recalibration of radius90_km through the running service",
        "",
        (__doc__ or "").split("\n\n", 2)[2].strip(),
        "",
        "| test | model | judged origins | recalibration | coverage 1 / 2 / 3 / 4 h | "
        "mean radius km | RMSE km | bar |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, t in tests.items():
        for name, r in t["runs"].items():
            what = "off (sidecar)" if name == "off" else f"on (window {r['window']})"
            lines.append(
                f"| {label} | {t['model']['version']} | {r['matched']} of {t['judged_origins']} "
                f"| {what} | {_pct(r['coverage'])} | {_km(r['mean_radius_km'])} "
                f"| {_km(r['rmse_km'])} | {_met(r['coverage'])} |"
            )
        s = t["simulated_on_off_radii"]
        lines.append(
            f"| {label} | {t['model']['version']} | {t['judged_origins']} | offline replay "
            f"(calibration_report's live_scale on the off radii) | {_pct(s['coverage'])} "
            f"| {_km(s['mean_radius_km'])} | {_km(s['rmse_km'])} | {_met(s['coverage'])} |"
        )
    held_out = [t for label, t in tests.items() if "held out" in label]
    if held_out:
        counts = {
            name: sum(BAR[0] <= c <= BAR[1] for t in held_out for c in t["runs"][name]["coverage"])
            for name in ("off", "on")
        }
        total = sum(len(t["runs"]["off"]["coverage"]) for t in held_out)
        lines += [
            "",
            f"Horizons within the bar over the {len(held_out)} held-out tests: sidecar radii "
            f"{counts['off']} of {total}, with the live recalibration {counts['on']} of {total}.",
        ]
    lines += ["", "Commands, code and multipliers at the end of each replay:", ""]
    for label, t in tests.items():
        on = t["runs"].get("on", {})
        final = on.get("final_multiplier") or []
        lines.append(
            f"- {label}: `{t['command']}` (code {t['code_revision']}, {t['machine']}, "
            f"{t['reports']} reports over {t['hours']} forecast hours); final multiplier "
            f"{_km(final)}; wall {on.get('wall_s', 0):.0f} s with recalibration."
        )
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
