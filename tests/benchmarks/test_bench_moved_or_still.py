"""bench_moved_or_still: judged errors against stay-put, split by the vessel's last hour."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.core.geodesy import from_local_km
from tests.benchmarks.loader import load_benchmark
from tests.benchmarks.rotation_files import save_forecasts, write_judged
from training.evaluation.comparison import SampleSet


def test_errors_are_split_into_vessels_that_moved_and_that_sat(tmp_path: Path) -> None:
    n = 4
    true_lat = np.full((n, 4), 45.0)
    true_lon = np.linspace(-70.0, -69.0, n)[:, None] + np.zeros((1, 4))
    # Hourly histories ending at 45 N: vessels 0 and 1 came 5 km north in the last hour, 2 and 3
    # 0.2 km (still).
    last_km = np.array([5.0, 5.0, 0.2, 0.2])
    lat_prev, lon_prev = from_local_km(45.0, -70.0, np.zeros(n), -last_km)
    hist_lat = np.full((n, 11), 45.0)
    hist_lat[:, -2] = lat_prev
    hist_lon = np.full((n, 11), -70.0)
    hist_lon[:, -2] = lon_prev
    samples = SampleSet(
        name="replay", hist_lat=hist_lat, hist_lon=hist_lon, sog_kn=np.full(n, np.nan),
        cog_deg=np.full(n, np.nan), true_lat=true_lat, true_lon=true_lon, groups=np.arange(n),
    )  # fmt: skip
    rot = tmp_path / "root" / "rot"
    write_judged(rot, samples, [])
    model = np.array([[3.0] * 4, [3.0] * 4, [1.0] * 4, [1.0] * 4])
    stay = np.array([[4.0] * 4, [4.0] * 4, [0.0] * 4, [0.0] * 4])
    save_forecasts(rot / "forecasts/cnn-ppo-seed-0.npz", model, (true_lat, true_lon))
    save_forecasts(rot / "forecasts-stay-put.npz", stay, (true_lat, true_lon))
    out = load_benchmark("bench_moved_or_still").split(tmp_path / "root", "rot", 0)
    moved, still = out["moved"], out["still"]
    assert (moved["n"], still["n"]) == (2, 2)
    np.testing.assert_allclose(moved["model_rmse_km"], 3.0, atol=1e-3)
    np.testing.assert_allclose(moved["stay_put_rmse_km"], 4.0, atol=1e-3)
    np.testing.assert_allclose(still["model_rmse_km"], 1.0, atol=1e-3)
    np.testing.assert_allclose(still["stay_put_rmse_km"], 0.0, atol=1e-3)
    # shares of (model MSE - stay-put MSE) over all 4: moved 2 x (9 - 16) / 4, still 2 x 1 / 4
    np.testing.assert_allclose(moved["mse_difference_share_km2"], -3.5, atol=1e-2)
    np.testing.assert_allclose(still["mse_difference_share_km2"], 0.5, atol=1e-2)
    total = np.square(out["model_rmse_km"]) - np.square(out["stay_put_rmse_km"])
    np.testing.assert_allclose(total, -3.0, atol=1e-2)  # the two shares add up to the whole
