"""bench_forecast_changes: the forecasts a change made worse, found forecast by forecast."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from service.core.geodesy import from_local_km
from tests.benchmarks.loader import load_benchmark
from tests.benchmarks.rotation_files import save_forecasts, write_judged
from training.evaluation.comparison import SampleSet

REPO = Path(__file__).resolve().parents[2]


def _bench():
    return load_benchmark("bench_forecast_changes")


def test_the_forecast_made_worse_is_named_with_its_vessel_and_errors(tmp_path: Path) -> None:
    n = 5
    true_lat = np.full((n, 4), 45.0)
    true_lon = np.linspace(-70.0, -69.0, n)[:, None] + np.zeros((1, 4))
    hist = np.zeros((n, 11))
    samples = SampleSet(
        name="replay", hist_lat=hist + 45.0, hist_lon=hist - 70.0, sog_kn=np.full(n, np.nan),
        cog_deg=np.full(n, np.nan), true_lat=true_lat, true_lon=true_lon, groups=np.arange(n),
    )  # fmt: skip
    # Each vessel steamed north at 5 km/h for the 10 h before its origin, the truth's position.
    t_s = np.arange(11) * 3600.0
    tracks = []
    for i in range(n):
        lat, lon = from_local_km(
            true_lat[i, 0], true_lon[i, 0], np.zeros(11), (t_s - t_s[-1]) / 720
        )
        tracks.append(SimpleNamespace(mmsi=100 + i, t_s=t_s, lat_deg=lat, lon_deg=lon))
    before, after = tmp_path / "before" / "rot", tmp_path / "after" / "rot"
    write_judged(before, samples, tracks)
    base = np.ones((n, 4))
    worse = base.copy()
    worse[3] = 7.0  # forecast 3 (MMSI 103) goes from 1 to 7 km off
    worse[1] = 2.0
    save_forecasts(before / "forecasts/cnn-ppo-seed-0.npz", base, (true_lat, true_lon))
    save_forecasts(after / "forecasts/cnn-ppo-seed-0.npz", worse, (true_lat, true_lon))
    save_forecasts(before / "forecasts-stay-put.npz", np.zeros((n, 4)), (true_lat, true_lon))
    run = _bench().changes(before.parent, after.parent, "rot", 0, horizon_h=3, top=2)
    assert run["n"] == n
    assert abs(run["sum_sq_change_km2"] - 51.0) < 1e-3  # (49 - 1) + (4 - 1)
    first, second = run["top"]
    assert (first["forecast"], first["mmsi"]) == (3, 103)
    assert abs(first["before_km"] - 1.0) < 1e-3 and abs(first["after_km"] - 7.0) < 1e-3
    assert abs(first["stay_put_km"]) < 1e-6
    assert abs(first["share_of_change"] - 48.0 / 51.0) < 1e-3
    assert second["mmsi"] == 101
    # Where it was: 5 km per hour back along its track; the truth at its origin; the after
    # forecast 7 km north of it.
    assert np.allclose(first["history_km_from_origin"], [30, 25, 20, 15, 10, 5], atol=0.05)
    assert np.allclose(first["truth_km_from_origin"], 0.0, atol=1e-6)
    assert np.allclose(first["after_km_from_origin"], 7.0, atol=1e-3)
    assert np.allclose(first["before_km_from_origin"], 1.0, atol=1e-3)
    bench = _bench()
    doc = {"command": "x", "horizon_h": 3, "runs": [run]}
    bench.write_markdown(doc, tmp_path / "out.md")
    text = (tmp_path / "out.md").read_text()
    assert (
        "| rot | 0 | 3 (103) | 30.0 / 25.0 / 20.0 / 15.0 / 10.0 / 5.0 | 0.0 / 0.0 / 0.0 / 0.0 |"
        in text
    )
