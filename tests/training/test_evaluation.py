"""Evaluation metrics on hand-built cases, and a seconds-long ``vts evaluate`` smoke run."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from service.core.features import FeatureConfig
from service.core.geodesy import destination, from_local_km
from service.core.kinematics import constant_velocity
from service.core.model_card import sha256_file
from tests.service.actor_factory import build_actor
from training.baselines import KalmanCV
from training.data.cleaning import clean
from training.data.dataset import WINDOW_POINTS, Windows
from training.data.prepare import PrepareConfig, prepare
from training.data.readers import tracktable_paths, tracktable_sources
from training.evaluation.comparison import (
    FitCache,
    MethodSpec,
    SampleSet,
    bootstrap_rmse_difference,
    complete_windows,
    fit_key,
    horizon_errors,
    rmse,
    run_method,
    summarise,
    verdict_words,
)
from training.evaluation.replay import ReplayStats, replay_track

REPO = Path(__file__).resolve().parents[2]


def test_rmse_of_a_hand_built_case() -> None:
    assert np.isclose(rmse([3.0, 4.0])[()], np.sqrt(12.5))
    assert np.allclose(rmse([[1.0, 0.0], [1.0, 2.0]]), [1.0, np.sqrt(2.0)])


def test_longitude_errors_are_taken_the_short_way_round_the_antimeridian() -> None:
    err = horizon_errors(
        np.array([[10.0]]), np.array([[179.9]]), np.array([[10.0]]), np.array([[-179.9]])
    )
    assert np.isclose(err.dlon_deg[0, 0], -0.2)
    assert err.dist_km[0, 0] < 25.0


def test_per_horizon_summary_keeps_horizons_apart() -> None:
    # Forecast k hours ahead lies exactly k km north of the truth (k = 1..4), for every sample.
    s = 5
    true_lat = np.tile(np.linspace(40.0, 41.0, 4), (s, 1))
    true_lon = np.full((s, 4), -70.0)
    pred_lat, pred_lon = from_local_km(true_lat, true_lon, 0.0, np.arange(1.0, 5.0)[None, :])
    rows = summarise(horizon_errors(pred_lat, pred_lon, true_lat, true_lon))
    assert [r["horizon_h"] for r in rows] == [1, 2, 3, 4]
    for k, row in enumerate(rows, start=1):
        assert np.isclose(row["rmse_km"], k, rtol=1e-3)
        assert np.isclose(row["mean_km"], k, rtol=1e-3)
        assert np.isclose(row["median_km"], k, rtol=1e-3)
        assert np.isclose(row["rmse_lat_deg"], pred_lat[0, k - 1] - true_lat[0, k - 1])
        assert row["rmse_lon_deg"] < 1e-12 and row["n"] == s


def test_summary_refuses_samples_that_are_not_identical() -> None:
    lat = np.array([[1.0, np.nan]])
    with pytest.raises(AssertionError, match="identical"):
        summarise(horizon_errors(lat, lat, lat, lat))


def _windows(n_future: list[int]) -> Windows:
    s = len(n_future)
    lat, lon = destination(40.0, -70.0, 0.0, 10.0 * np.arange(WINDOW_POINTS)[None, :])
    lat, lon = np.repeat(lat, s, 0), np.repeat(lon, s, 0)
    for i, nf in enumerate(n_future):
        lat[i, 11 + nf :] = np.nan
        lon[i, 11 + nf :] = np.nan
    return Windows(
        t_s=np.tile(np.arange(WINDOW_POINTS) * 3600.0, (s, 1)),
        lat=lat,
        lon=lon,
        sog_kn=np.full(s, np.nan),
        cog_deg=np.full(s, np.nan),
        voyage_idx=np.arange(s, dtype=np.int64),
        mmsi=np.arange(s, dtype=np.int64),
        n_future=np.array(n_future, np.int64),
    )


def test_identical_samples_need_every_future_hour_and_align_with_the_truth() -> None:
    w = _windows([4, 2, 4, 1])
    assert complete_windows(w, 4).tolist() == [0, 2]
    assert complete_windows(w, 1).tolist() == [0, 1, 2, 3]
    samples = SampleSet.from_windows("test", w, 4)
    assert len(samples) == 2 and samples.steps == 4 and not samples.has_course
    assert np.array_equal(samples.true_lat, w.lat[[0, 2], 11:15])
    assert np.array_equal(samples.hist_lon, w.lon[[0, 2], :11])
    assert samples.groups.tolist() == [0, 2]


def test_bootstrap_difference_of_identical_methods_is_zero_and_of_a_better_one_negative() -> None:
    rng = np.random.default_rng(0)
    errors = rng.uniform(0, 10, (60, 4))
    groups = np.arange(60) // 3
    diff, low, high = bootstrap_rmse_difference(errors, errors, groups, n_boot=200)
    assert np.allclose(diff, 0) and np.allclose(low, 0) and np.allclose(high, 0)
    diff, low, high = bootstrap_rmse_difference(0.5 * errors, errors, groups, n_boot=200)
    assert np.all(diff < 0) and np.all(high < 0) and np.all(low <= diff) and np.all(diff <= high)
    assert np.allclose(diff, -0.5 * rmse(errors))


def test_verdict_words_say_when_the_model_does_not_win() -> None:
    assert verdict_words(-1.0, -1.5, -0.5, "stay-put").startswith("beats stay-put by 1.00 km")
    assert verdict_words(1.0, 0.5, 1.5, "stay-put").startswith("does NOT beat stay-put")
    assert "within noise" in verdict_words(-0.2, -0.6, 0.3, "Kalman CV")


def test_fit_cache_returns_the_fitted_method_for_the_same_key_only(tmp_path: Path) -> None:
    cache = FitCache(tmp_path)
    w = _windows([4, 4, 4, 4])
    spec = MethodSpec("Kalman CV", KalmanCV, "KalmanCV", modules=("training.baselines.kalman",))
    fitted = KalmanCV(q=0.125)
    key = fit_key(spec, w)
    cache.save(key, fitted, 1.5)
    back = cache.load(key)
    assert back is not None and isinstance(back[0], KalmanCV)
    assert back[0].q == 0.125 and back[1] == 1.5
    assert fit_key(spec, _windows([4, 4, 4])) != key, "other training data, other key"
    assert cache.load("other") is None
    run = run_method(spec, w, [SampleSet.from_windows("test", w, 4)], cache=cache, log=str)
    assert run.cached and run.info["q"] == 0.125 and run.forecasts["test"][0].shape == (4, 4)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The three bundled tracktable files through ``vts prepare`` (about 2 s)."""
    out = tmp_path_factory.mktemp("eval") / "dataset"
    prepare(
        PrepareConfig(source="tracktable", inputs=tuple(tracktable_paths())),
        out,
        progress=lambda _line: None,
    )
    return out


#: ``vts`` as a fresh process, and the flags of a seconds-long ``vts evaluate`` (smoke fits).
VTS = [sys.executable, "-c", "from service.cli import main; raise SystemExit(main())"]


def _smoke_evaluate(data: Path, model: Path, tmp_path: Path, out: Path, windows: int) -> list[str]:
    return [
        *VTS, "evaluate", "--data", str(data), "--model", str(model),
        "--run", str(tmp_path / "no-run"), "--out", str(out), "--threads", "1",
        "--max-train-windows", str(windows), "--max-epochs", "1", "--supervised-epochs", "1",
        "--neural-budget-s", "1",
    ]  # fmt: skip


def test_vts_evaluate_smoke_writes_the_report(tiny_dataset: Path, tmp_path: Path) -> None:
    model = tmp_path / "models" / "actor.onnx"
    build_actor(model, FeatureConfig(grid_n=8), scale_km=2.0)
    out = tmp_path / "reports"
    cmd = [
        *_smoke_evaluate(tiny_dataset, model, tmp_path, out, 300),
        "--cache",
        str(tmp_path / "cache"),
        "--cross-budget-s",
        "1",
    ]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["model"]["onnx_sha256"] == sha256_file(model)
    test = doc["tables"]["test"]
    expected = {
        "CNN-PPO",
        "CNN (supervised)",
        "BP",
        "LSTM",
        "GCN",
        "Transformer",
        "Kalman CV",
        "polynomial",
        "grey GM(1,1)",
        "stay-put",
        "constant velocity",
        "dead reckoning (current velocity)",
        "prior gate",
    }
    # dead reckoning from the reported SOG/COG: tracktable has none; from the fixes: every sample
    assert set(test) == expected, "dead reckoning needs SOG/COG, which tracktable lacks"
    n = doc["sample_sets"]["test"]["n"]
    assert n > 0 and all(len(rows) == 4 and rows[0]["n"] == n for rows in test.values())
    assert all(len(rows) == 1 for rows in doc["tables"]["test_1h"].values())
    assert doc["sample_sets"]["replay"]["n"] > 0
    assert set(doc["tables"]["replay"]) == expected | {"service API (deployed)"}
    api = doc["methods"]["service API (deployed)"]["info"]["methods"]
    assert sum(api.values()) == doc["sample_sets"]["replay"]["n"]
    assert len(doc["cross_region"]["rotations"]) == 3
    assert {c["horizon_h"] for c in doc["comparisons"]["test"]} == {1, 2, 3, 4}
    md = (out / "evaluation.md").read_text()
    assert "## Verdict" in md and doc["model"]["onnx_sha256"] in md
    # the baselines' fit windows were capped at 300: the report says from how many
    data = doc["dataset"]
    assert data["train_windows"] == 300 < data["train_windows_available"]
    assert f"drawn at random from {data['train_windows_available']:,}" in md
    rot = doc["cross_region"]["rotations"][0]
    assert rot["n_train_windows"] == min(300, rot["n_train_windows_available"])
    for fig in ("fig7_horizon_errors", "fig8_training_time_latency", "fig10_trajectories"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 1000


def test_vts_evaluate_fits_and_scores_on_the_sides_of_the_runs_time_split(
    tiny_dataset: Path,
) -> None:
    """A run trained with ``--split time`` is evaluated on the same split: test windows and
    judged forecasts from origins after the cut only, the baselines fitted on windows that end
    before it, the split read from the run's log (no training data on the scored side)."""
    from training.data.dataset import ORIGIN, load_dataset, split_windows
    from training.evaluation.pipeline import evaluation_windows, replay_voyages, run_split
    from training.evaluation.replay import replay_samples

    ds = load_dataset(tiny_dataset)
    kind, holdout = run_split({"split": {"kind": "time", "cut_s": 1.0}})
    assert (kind, holdout) == ("time", None)
    train, test, info = evaluation_windows(ds, [0, 30], 500, kind, holdout)
    cut = info["cut_s"]
    assert info["kind"] == "time" and info["train_windows_available"] > len(train) == 500
    assert (test.t_s[:, ORIGIN] >= cut).all()
    assert (train.t_s[:, ORIGIN] + 3600 * train.n_future < cut).all()
    # the very split vts train draws (one definition)
    _, train_test, train_info = split_windows(ds, (0, 30), "time")
    assert train_info["cut_s"] == cut and np.array_equal(train_test.t_s, test.t_s)
    voyages = replay_voyages(ds.voyages, info)
    assert (voyages.get_column("end_s") >= cut).all()
    assert set(voyages.get_column("split").to_list()) == {"test"}
    files = tracktable_sources()
    one = voyages.sort("n_points", descending=True).head(2)
    replay = replay_samples(one, files).after(cut)
    assert len(replay.samples) == replay.stats.kept_after_cut > 0
    assert (replay.origin_t_s >= cut).all()
    # a held-out file: its every voyage replayed, the others' windows fitted
    kind, holdout = run_split(
        {"split": {"kind": "voyage"}, "holdout_source": "US_coastal_2020_06_30"}
    )
    train, test, info = evaluation_windows(ds, [0], None, kind, holdout)
    sources = dict(ds.voyages.select("voyage_idx", "source").iter_rows())
    assert {sources[int(v)] for v in test.voyage_idx} == {"US_coastal_2020_06_30"}
    assert "US_coastal_2020_06_30" not in {sources[int(v)] for v in train.voyage_idx}
    held = replay_voyages(ds.voyages, info)
    assert set(held.get_column("source").to_list()) == {"US_coastal_2020_06_30"}
    assert held.height == ds.voyages.filter(pl.col("source") == "US_coastal_2020_06_30").height


def test_vts_evaluate_replays_a_csv_datasets_own_raw_files(tmp_path: Path) -> None:
    """A centre's own CSV (here the Virginia Beach tracktable file written as CSV, real
    positions): ``vts evaluate --raw`` replays its raw reports through the API's forecasting, read
    and cleaned as ``vts prepare`` did; a file the dataset was not made from is refused."""
    from training.data.readers import read_traj

    (vb,) = [p for p in tracktable_paths() if p.name.startswith("VirginiaBeach")]
    csv = tmp_path / "vb.csv"
    read_traj(vb).select(
        pl.col("mmsi").alias("MMSI"),
        pl.from_epoch("t_s", time_unit="s").dt.strftime("%Y-%m-%dT%H:%M:%S").alias("time"),
        pl.col("lat").alias("LAT"),
        pl.col("lon").alias("LON"),
    ).write_csv(csv)
    ds = tmp_path / "ds"
    columns = "mmsi=MMSI,timestamp=time,lat=LAT,lon=LON"
    prep = [*VTS, "prepare", "--source", "csv", "--input", str(csv), "--out", str(ds)]
    proc = subprocess.run(
        [*prep, "--columns", columns, "--quiet"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    model = tmp_path / "actor.onnx"
    build_actor(model, FeatureConfig(grid_n=8), scale_km=2.0)
    out = tmp_path / "reports"
    cmd = [*_smoke_evaluate(ds, model, tmp_path, out, 200), "--no-cache", "--no-cross-region"]
    proc = subprocess.run(
        [*cmd, "--raw", str(csv)], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["sample_sets"]["replay"]["n"] > 0
    assert doc["replay_stats"]["raw_reports"] > 0
    other = tmp_path / "other.csv"
    other.write_text(csv.read_text()[:-200])
    proc = subprocess.run(
        [*cmd, "--raw", str(other)], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 2 and "not one of the files" in proc.stderr


def test_replay_forecasts_only_where_the_cleaned_track_is_continuous_and_drops_jumps() -> None:
    # A vessel steaming north at 10 km/h, one report every 5 min from t = 0 to 20 h, with one
    # GPS jump at 12 h 02 min and no reports from 16 h to 18 h.
    t = np.arange(0, 20 * 3600 + 1, 300, dtype=np.int64)
    t = t[(t < 16 * 3600) | (t >= 18 * 3600)]
    lat, lon = destination(40.0, -70.0, 0.0, 10.0 * t / 3600.0)
    jump = int(np.searchsorted(t, 12 * 3600 + 120))
    t = np.insert(t, jump, 12 * 3600 + 120)
    lat = np.insert(lat, jump, float(lat[jump]) + 0.5)
    lon = np.insert(lon, jump, float(lon[jump]))
    raw = pl.DataFrame({"mmsi": [366_000_001] * len(t), "t_s": t, "lat": lat, "lon": lon})
    fixes = clean(raw).fixes
    assert len(fixes) == len(t) - 1, "the cleaning stage drops the jump"
    stats = ReplayStats()
    rows = asyncio.run(
        replay_track(366_000_001, raw, fixes.t_s.astype(float), fixes.lat, fixes.lon, stats)
    )
    # 10 h behind and 4 h ahead before the gap (the last report before it is at 15 h 55): origins
    # at 10 and 11 h only; after the gap the track never again holds 10 h.
    assert [r.origin_t_s / 3600 for r in rows] == [10.0, 11.0]
    assert stats.rejected == {"jump": 1}
    for r in rows:
        hours = r.origin_t_s / 3600 - np.arange(10, -1, -1)
        expect_lat, _ = destination(40.0, -70.0, 0.0, 10.0 * hours)
        assert np.allclose(r.hist_lat, expect_lat, atol=1e-7)
        ahead, _ = destination(40.0, -70.0, 0.0, 10.0 * (r.origin_t_s / 3600 + np.arange(1, 5)))
        assert np.allclose(r.true_lat, ahead, atol=1e-7)
        assert r.api_method is None


class _ZeroPolicy:
    """A serving policy whose correction is always zero: forecasts are constant velocity."""

    feature_config = FeatureConfig(grid_n=8)
    version = "zero"

    def __call__(self, maps: np.ndarray) -> np.ndarray:
        return np.zeros((maps.shape[0], 2), np.float32)


def test_replay_records_the_api_answer_under_the_deployed_window_rules() -> None:
    # Reports every 5 min on whole multiples of 300 s: the deployed 10 h window then holds a fix
    # exactly 10 h before the origin, so the API can use the model.
    t = np.arange(0, 16 * 3600 + 1, 300, dtype=np.int64)
    lat, lon = destination(40.0, -70.0, 45.0, 12.0 * t / 3600.0)
    raw = pl.DataFrame({"mmsi": [366_000_002] * len(t), "t_s": t, "lat": lat, "lon": lon})
    fixes = clean(raw).fixes
    rows = asyncio.run(
        replay_track(
            366_000_002,
            raw,
            fixes.t_s.astype(float),
            fixes.lat,
            fixes.lon,
            ReplayStats(),
            api_policy=_ZeroPolicy(),
        )
    )
    assert [r.origin_t_s / 3600 for r in rows] == [10.0, 11.0, 12.0]
    for r in rows:
        assert r.api_method == "cnn-ppo" and r.api_history_h == 10
        cv_lat, cv_lon = constant_velocity(r.hist_lat[None, :], r.hist_lon[None, :], 4)
        assert r.api_lat is not None and r.api_lon is not None
        assert np.allclose(r.api_lat, cv_lat[0]) and np.allclose(r.api_lon, cv_lon[0])


def test_thinned_replay_keeps_the_first_report_of_every_interval() -> None:
    """``replay_samples(report_interval_s=...)``: a feed that reports less often (12-minute
    positions), from the same raw reports."""
    from training.evaluation.replay import thin_reports

    t = np.array([0, 60, 119, 700, 719, 720, 1500, 1439, 2200], np.int64)
    raw = pl.DataFrame({"mmsi": [1] * len(t), "t_s": np.sort(t), "lat": 0.0, "lon": 0.0})
    kept = thin_reports(raw, 720).get_column("t_s").to_list()
    assert kept == [0, 720, 1500, 2200]
    assert thin_reports(raw.head(0), 720).height == 0
    assert thin_reports(raw, 1).height == raw.height


def test_emulated_sog_is_the_chord_from_the_previous_report() -> None:
    """``replay_samples(emulate_sog=True)``: a class A feed's reported velocity, from the reports
    (tracktable has none); a chord the service would refuse as a SOG (over 30 kn) stays absent."""
    from service.core.geodesy import destination
    from training.evaluation.replay import chord_velocity

    t = np.array([0, 60, 120, 120, 180], np.int64)
    km = np.array([0.0, 0.5, 1.0, 1.0, 3.0])  # 15 kn east, then a 120 kn jump
    lat, lon = destination(40.0, -70.0, 90.0, km)
    raw = pl.DataFrame({"mmsi": [1] * 5, "t_s": t, "lat": lat, "lon": lon})
    got = chord_velocity(raw)
    sog = got.get_column("sog_kn").to_numpy()
    cog = got.get_column("cog_deg").to_numpy()
    assert np.isnan(sog[0]) and np.isnan(sog[3]) and np.isnan(sog[4])
    np.testing.assert_allclose(sog[1:3], 0.5 / 1.852 * 60.0, rtol=1e-3)
    np.testing.assert_allclose(cog[1:3], 90.0, atol=0.1)
