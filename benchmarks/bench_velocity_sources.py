"""How the reported SOG/COG and the fixes' own 15-minute velocity compare where both exist.

The state vector's current velocity (service.core.state) is the reported SOG/COG where present and
plausible, else the chord of the fixes over the last 15 minutes (service.core.priors.fix_velocity),
which is all that the bundled tracktable training data has. This program measures, on real NOAA
reports that carry SOG/COG, how far the two estimates are apart.

Reads ``../shared/data/noaa/*.csv`` (outside the repository; a benchmark, not a test). For every
report with a report of the same vessel between 15 and 30 minutes before it (and none more than
10 minutes apart in between), the track is interpolated at ``t - 15 min`` and the chord velocity
compared with the report's SOG/COG (sentinels 102.3 kn / 360 deg dropped).

    python benchmarks/bench_velocity_sources.py  # writes reports/velocity-sources.{json,md}
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import polars as pl

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core.ais import COG_NOT_AVAILABLE_DEG, SOG_NOT_AVAILABLE_KN  # noqa: E402
from service.core.geodesy import knots_to_km_per_h  # noqa: E402
from service.core.priors import LEAD_S, current_velocity, fix_velocity  # noqa: E402
from service.core.resample import interp_track  # noqa: E402
from training.provenance import code_revision  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "noaa"
MAX_STEP_S = 600.0


def pairs(path: Path) -> dict[str, np.ndarray]:
    """Reported and fix-derived velocity of every report with 15 min of dense track behind it."""
    frame = pl.read_csv(path, infer_schema_length=10_000).select(
        pl.col("MMSI").cast(pl.Int64),
        pl.col("BaseDateTime").str.to_datetime().dt.epoch("s").cast(pl.Float64).alias("t"),
        pl.col("LAT").cast(pl.Float64),
        pl.col("LON").cast(pl.Float64),
        pl.col("SOG").cast(pl.Float64),
        pl.col("COG").cast(pl.Float64),
    )
    frame = frame.sort(["MMSI", "t"]).unique(["MMSI", "t"], keep="first", maintain_order=True)
    out: dict[str, list[float]] = {k: [] for k in ("sog", "cog", "fix_kn", "fix_cog", "used")}
    for (_mmsi,), g in frame.group_by(["MMSI"], maintain_order=True):
        t = g["t"].to_numpy()
        if t.size < 3:
            continue
        lat, lon = g["LAT"].to_numpy(), g["LON"].to_numpy()
        sog, cog = g["SOG"].to_numpy(), g["COG"].to_numpy()
        for i in range(1, t.size):
            lead_t = t[i] - LEAD_S
            j = int(np.searchsorted(t, lead_t, side="right")) - 1
            if j < 0 or t[i] - t[j] > 2 * LEAD_S or np.max(np.diff(t[j : i + 1])) > MAX_STEP_S:
                continue
            if not (np.isfinite(sog[i]) and np.isfinite(cog[i])):
                continue
            if sog[i] >= SOG_NOT_AVAILABLE_KN or cog[i] >= COG_NOT_AVAILABLE_DEG:
                continue
            l_lat, l_lon = interp_track(t[j : i + 1], lat[j : i + 1], lon[j : i + 1], [lead_t])
            kn, course = fix_velocity(lat[i], lon[i], l_lat[0], l_lon[0])
            used, _ = current_velocity(lat[i], lon[i], l_lat[0], l_lon[0], sog[i], cog[i])
            out["sog"].append(sog[i])
            out["cog"].append(cog[i])
            out["fix_kn"].append(float(kn))
            out["fix_cog"].append(float(course))
            out["used"].append(float(used == sog[i]))
    return {k: np.asarray(v) for k, v in out.items()}


def summary(p: dict[str, np.ndarray]) -> dict[str, float]:
    """Agreement statistics of one file's pairs."""
    if p["sog"].size == 0:
        return {"n": 0}
    d_speed = np.abs(p["sog"] - p["fix_kn"])
    moving = (p["sog"] > 2.0) & (p["fix_kn"] > 2.0)
    d_course = np.abs((p["cog"] - p["fix_cog"] + 180.0) % 360.0 - 180.0)
    v_rep = knots_to_km_per_h(p["sog"])[:, None] * np.stack(
        [np.sin(np.radians(p["cog"])), np.cos(np.radians(p["cog"]))], -1
    )
    v_fix = knots_to_km_per_h(p["fix_kn"])[:, None] * np.stack(
        [np.sin(np.radians(p["fix_cog"])), np.cos(np.radians(p["fix_cog"]))], -1
    )
    d_vec = np.linalg.norm(v_rep - v_fix, axis=-1)
    return {
        "n": int(p["sog"].size),
        "sog_used_fraction": float(p["used"].mean()),
        "speed_abs_diff_kn_median": float(np.median(d_speed)),
        "speed_abs_diff_kn_p90": float(np.percentile(d_speed, 90)),
        "n_moving": int(moving.sum()),
        "course_abs_diff_deg_median_moving": float(np.median(d_course[moving]))
        if moving.any()
        else float("nan"),
        "course_abs_diff_deg_p90_moving": float(np.percentile(d_course[moving], 90))
        if moving.any()
        else float("nan"),
        "velocity_vector_diff_kmh_rms": float(np.sqrt(np.mean(d_vec**2))),
        "velocity_vector_diff_kmh_rms_moving": float(np.sqrt(np.mean(d_vec[moving] ** 2)))
        if moving.any()
        else float("nan"),
        "one_hour_dr_gap_km_median_moving": float(np.median(d_vec[moving]))
        if moving.any()
        else float("nan"),
    }


def main() -> None:
    files = sorted(DATA.glob("*.csv"))
    results = {}
    for path in files:
        results[path.name] = summary(pairs(path))
        print(path.name, json.dumps(results[path.name]))
    doc = {
        "command": "python benchmarks/bench_velocity_sources.py",
        "reads": "../shared/data/noaa/*.csv (outside the repository)",
        "code_revision": code_revision(),
        "lead_s": LEAD_S,
        "files": results,
    }
    out = REPO / "reports"
    (out / "velocity-sources.json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [
        "# Reported SOG/COG against the fixes' 15-minute velocity",
        "",
        f"`{doc['command']}` (reads {doc['reads']}; code {doc['code_revision'][:12]}).",
        "Pairs: reports with a report of the same vessel 15-30 min earlier and no step over "
        "10 min in between; the fixes' velocity is the chord from the track interpolated at "
        "t - 15 min (`service.core.priors.fix_velocity`). Moving: both speeds over 2 kn.",
        "",
        "| file | pairs | SOG used | SOG - fix speed, abs, median / p90 kn | moving "
        "| COG - fix course, abs, median / p90 deg | velocity gap RMS km/h all / moving "
        "| velocity gap median km/h, moving |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, s in results.items():
        if not s.get("n"):
            lines.append(f"| {name} | 0 | | | | | | |")
            continue
        lines.append(
            f"| {name} | {s['n']:,} | {s['sog_used_fraction']:.1%} | "
            f"{s['speed_abs_diff_kn_median']:.2f} / {s['speed_abs_diff_kn_p90']:.2f} | "
            f"{s['n_moving']:,} | {s['course_abs_diff_deg_median_moving']:.1f} / "
            f"{s['course_abs_diff_deg_p90_moving']:.1f} | "
            f"{s['velocity_vector_diff_kmh_rms']:.2f} / "
            f"{s['velocity_vector_diff_kmh_rms_moving']:.2f} | "
            f"{s['one_hour_dr_gap_km_median_moving']:.2f} |"
        )
    lines += [
        "",
        "The velocity gap in km/h is also the gap in km between the two dead reckonings after "
        "one hour. The RMS over all pairs is dominated by position jumps in the fixes (a few "
        "bad fixes give chords of hundreds of km/h): the reason the reported SOG/COG is preferred "
        "where present.",
        "",
    ]
    (out / "velocity-sources.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
