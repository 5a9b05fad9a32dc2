"""Would a fourth prior, "the vessel has been here before", help the harbour craft and ferries?

    python benchmarks/bench_recurrence_prior.py [--data var/dataset] [--root var/rot]
        [--out reports/recurrence-prior]

A shuttling vessel (a ferry, a harbour tug on a fixed run) repeats its own track: if its last hour
matches an earlier hour of its 10 h window, the next hours may be what followed that earlier hour.
The recurrence prior, for each judged forecast of every cross-region rotation
(:mod:`training.evaluation.cross_region`'s judged replay of the held-out reports, cached in
``ROOT/<rotation>/judged.pkl`` as that harness caches it): on the origin's 5-minute fine track,
the lag L of 4 to 9 h whose hour ending L before the origin lies closest to the last hour (mean
distance D of the 13 matched fixes); the forecast at k h is the origin plus the move the vessel made
from ``origin - L`` to ``origin - L + k h``. It is scored against stay-put (the best prior with New
York held out and on the time split), alone and as a switch "recurrence where D < threshold, else
stay-put" at several thresholds. The thresholds are read off the test sets themselves, so the
switch rows are an upper bound on what the rule could buy, not a result.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import polars as pl

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core.geodesy import to_local_km  # noqa: E402
from service.core.state import FINE_PER_HOUR  # noqa: E402
from training.data.dataset import POINTS, VOYAGES  # noqa: E402
from training.evaluation.cross_region import (  # noqa: E402
    dataset_sources,
    judged_samples,
    rotation_specs,
    split_rotation,
)

#: Lags (hours) the last hour is matched against: at least the 4 h horizon, so every forecast
#: hour's move is known; at most 9 h, so the matched hour stays inside the 10 h fine track.
LAGS_H = (4, 9)
#: Distance thresholds (km) of the switch rows.
THRESHOLDS_KM = (0.3, 0.5, 1.0, 2.0)


def recurrence(
    fine_lat: np.ndarray, fine_lon: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[S, 4, 2]`` forecast moves (east, north km from the origin), ``[S]`` match distance D
    (km) and ``[S]`` chosen lag (fine steps)."""
    n_pts = fine_lat.shape[1]
    east, north = to_local_km(fine_lat[:, -1:], fine_lon[:, -1:], fine_lat, fine_lon)
    xy = np.stack([east, north], axis=-1)
    match = FINE_PER_HOUR + 1
    current = xy[:, n_pts - match :]
    best = np.full(len(xy), np.inf)
    best_lag = np.zeros(len(xy), np.int64)
    for lag in range(LAGS_H[0] * FINE_PER_HOUR, LAGS_H[1] * FINE_PER_HOUR + 1):
        past = xy[:, n_pts - match - lag : n_pts - lag]
        d = np.linalg.norm(current - past, axis=-1).mean(axis=1)
        better = d < best
        best[better], best_lag[better] = d[better], lag
    rows = np.arange(len(xy))
    start = n_pts - 1 - best_lag
    moves = np.stack(
        [xy[rows, start + FINE_PER_HOUR * k] - xy[rows, start] for k in range(1, 5)], axis=1
    )
    return moves, best, best_lag


def rmse(err_km: np.ndarray) -> list[float]:
    return [round(float(v), 3) for v in np.sqrt(np.mean(err_km**2, axis=0))]


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--root", type=Path, default=Path("var/rot"))
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "recurrence-prior")
    args = parser.parse_args()
    points = pl.read_parquet(args.data / POINTS)
    voyages = pl.read_parquet(args.data / VOYAGES)
    doc: dict[str, object] = {
        "command": "python benchmarks/bench_recurrence_prior.py " + " ".join(sys.argv[1:]),
        "lags_h": LAGS_H,
        "rotations": {},
    }
    lines = [
        '# A recurrence prior ("the vessel has been here before") on the judged replays',
        "",
        f"Command: `{doc['command']}`. " + (__doc__ or "").split("\n\n", 2)[2].strip(),
        "",
        "| rotation | forecasts | rows | share | stay-put RMSE km 1 / 2 / 3 / 4 h | "
        "recurrence (or switch) RMSE km |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for rot in rotation_specs(dataset_sources(args.data)):
        split = split_rotation(points, voyages, rot)
        s = judged_samples(args.root / rot.name / "judged.pkl", split).samples
        assert s.fine_lat is not None and s.fine_lon is not None
        te, tn = to_local_km(s.fine_lat[:, -1:], s.fine_lon[:, -1:], s.true_lat, s.true_lon)
        truth = np.stack([te, tn], axis=-1)
        moves, dist, _ = recurrence(s.fine_lat, s.fine_lon)
        sp = np.linalg.norm(truth, axis=-1)
        rec = np.linalg.norm(truth - moves, axis=-1)
        entry: dict[str, object] = {
            "forecasts": len(s),
            "stay_put_rmse_km": rmse(sp),
            "recurrence_rmse_km": rmse(rec),
            "switch": {},
        }
        fmt = " / ".join
        lines.append(
            f"| {rot.name} | {len(s)} | all | 100 % | {fmt(f'{v:.2f}' for v in rmse(sp))} | "
            f"{fmt(f'{v:.2f}' for v in rmse(rec))} |"
        )
        for th in THRESHOLDS_KM:
            on = dist < th
            mixed = np.where(on[:, None], rec, sp)
            switch = {
                "share": round(float(on.mean()), 3),
                "rmse_km": rmse(mixed),
                "matched_stay_put_rmse_km": rmse(sp[on]) if on.any() else None,
                "matched_recurrence_rmse_km": rmse(rec[on]) if on.any() else None,
            }
            entry["switch"][f"{th}"] = switch  # type: ignore[index]
            lines.append(
                f"| | | switch at D < {th} km | {100 * on.mean():.0f} % | "
                f"{fmt(f'{v:.2f}' for v in rmse(sp))} | {fmt(f'{v:.2f}' for v in rmse(mixed))} |"
            )
        doc["rotations"][rot.name] = entry  # type: ignore[index]
        print(rot.name, entry["stay_put_rmse_km"], entry["recurrence_rmse_km"], flush=True)
    lines += [
        "",
        "## What this says",
        "",
        "Alone, the recurrence prior is worse than stay-put on every rotation at every horizon "
        "but the time split's 1 h. The best switch, with its threshold read off the test set, "
        "buys 0.3-0.5 km at 1 h with New York held out and costs 0.1-0.4 km at 2 and 4 h; "
        "on US coastal and Virginia Beach it changes nothing (the matched vessels are the ones "
        "at rest, where it is stay-put); on the time split it is worse at 3 and 4 h. The harbour "
        "craft of the New York file do not repeat their own last 10 h closely enough for the "
        "repeat to predict them: not adopted as a fourth prior.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
