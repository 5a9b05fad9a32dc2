"""What the state's turn input looks like on the prepared windows, by the vessel's speed: the angle
between the last two half-hour moves per hour (the input before commit 12034a2) against the
cross-track turn the state vector computes now (``turn_right``).

    python benchmarks/bench_turn_input.py [--data var/dataset] [--out reports/turn-input]

Both are read off the same fine tracks (:func:`training.model.gated.window_states`' tracks, the
last 10 h on the 5-minute grid); the angle rate is computed here as the old state vector did
(zero where either half-hour move is under 0.3 km), since the service no longer computes it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core.ais import MAX_STEP_KM  # noqa: E402
from service.core.features import FeatureConfig  # noqa: E402
from service.core.geodesy import to_local_km  # noqa: E402
from service.core.state import FINE_PER_HOUR, MIN_TURN_MOVE_KM, STATE_NAMES  # noqa: E402
from training.data.dataset import load_dataset, window_fine_tracks  # noqa: E402
from training.model.gated import window_states  # noqa: E402

#: Speed bands (km/h of the last hour's move).
BANDS = ((0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 1e9))


def angle_rate_deg_h(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """``[B]`` signed angle between the last two half-hour moves per hour (starboard > 0)."""
    half = FINE_PER_HOUR // 2
    idx = [-1 - 2 * half, -1 - half, -1]
    east, north = to_local_km(lat[:, -1:], lon[:, -1:], lat[:, idx], lon[:, idx])
    xy = np.stack([east, north], axis=-1)
    a, c = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 1]
    cross = a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]
    dot = np.sum(a * c, axis=-1)
    turning = (np.linalg.norm(a, axis=-1) >= MIN_TURN_MOVE_KM) & (
        np.linalg.norm(c, axis=-1) >= MIN_TURN_MOVE_KM
    )
    return np.where(turning, -np.degrees(np.arctan2(cross, dot)) / 0.5, 0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "turn-input")
    args = parser.parse_args()
    ds = load_dataset(args.data)
    doc: dict[str, object] = {
        "command": "python benchmarks/bench_turn_input.py " + " ".join(sys.argv[1:]),
        "data": str(args.data),
        "sets": {},
    }
    lines = [
        "# The turn input on the prepared windows",
        "",
        f"`{doc['command']}`; {args.data} (1 h stride windows of the train and test voyages).",
        "",
        "| windows | speed km/h | n | angle rate: share over 90 / 180 deg/h | angle rate: median "
        "abs deg/h | cross-track turn: median / p99 abs km/h |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    sets: dict[str, object] = {}
    for name, windows in (("train", ds.train), ("test", ds.test)):
        lat, lon = window_fine_tracks(ds.points, windows)
        angle = angle_rate_deg_h(lat, lon)
        values = window_states(ds.points, windows, FeatureConfig()).values
        cross = values[:, STATE_NAMES.index("turn_right")] * MAX_STEP_KM
        speed = values[:, STATE_NAMES.index("cv_speed")] * MAX_STEP_KM
        rows = []
        for lo, hi in ((0.0, 1e9), *BANDS):
            m = (speed >= lo) & (speed < hi)
            if not m.any():
                continue
            row = {
                "speed_km_h": [lo, None if hi >= 1e9 else hi],
                "n": int(m.sum()),
                "angle_over_90": float(np.mean(np.abs(angle[m]) > 90.0)),
                "angle_over_180": float(np.mean(np.abs(angle[m]) > 180.0)),
                "angle_median_abs": float(np.median(np.abs(angle[m]))),
                "cross_median_abs": float(np.median(np.abs(cross[m]))),
                "cross_p99_abs": float(np.quantile(np.abs(cross[m]), 0.99)),
            }
            rows.append(row)
            band = "all" if (lo, hi) == (0.0, 1e9) else f"{lo:g}-{'' if hi >= 1e9 else f'{hi:g}'}"
            lines.append(
                f"| {name} | {band} | {row['n']} | {100 * row['angle_over_90']:.0f} % / "
                f"{100 * row['angle_over_180']:.0f} % | {row['angle_median_abs']:.1f} | "
                f"{row['cross_median_abs']:.2f} / {row['cross_p99_abs']:.2f} |"
            )
        sets[name] = rows
    doc["sets"] = sets
    lines.append("")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
