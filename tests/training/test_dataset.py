"""Windows and the dataset files: counts, gaps, offsets, the split, the on-disk round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import polars.testing
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import DataFormatError
from training.data.cleaning import CleaningConfig
from training.data.dataset import ORIGIN, WINDOW_POINTS, Windows, load_dataset, make_windows
from training.data.prepare import PrepareConfig, prepare, split_voyages
from training.data.readers import ColumnMap


def minute_points(voyage_minutes: list[int], t0: int = 1_600_000_020) -> pl.DataFrame:
    """Per-minute points of voyages of the given lengths; lat encodes (voyage, minute)."""
    frames = []
    for v, n in enumerate(voyage_minutes):
        m = np.arange(n)
        frames.append(
            pl.DataFrame(
                {
                    "voyage_idx": np.full(n, v, np.int32),
                    "mmsi": np.full(n, 200_000_000 + v, np.int64),
                    "t_s": (t0 // 60 * 60 + v * 10_000_000 + m * 60).astype(np.int64),
                    "lat": v + m / 10_000.0,
                    "lon": np.full(n, -70.0),
                    "sog_kn": m.astype(np.float64),
                    "cog_deg": np.full(n, 90.0),
                }
            )
        )
    return pl.concat(frames)


def test_window_counts_and_valid_future_hours_of_a_16_hour_voyage() -> None:
    # 961 minutes = 16 h of points -> hourly points 0..16 -> origins at hours 10..15.
    w = make_windows(minute_points([961]))
    assert len(w) == 6
    assert w.n_future.tolist() == [4, 4, 4, 3, 2, 1]
    assert w.lat.shape == (6, WINDOW_POINTS)
    assert not np.isnan(w.lat[:, : ORIGIN + 1]).any()
    assert np.isnan(w.lat[-1, ORIGIN + 2 :]).all()
    np.testing.assert_allclose(np.diff(w.t_s, axis=1), 3600.0)
    # The origin of the first window is hour 10 = minute 600.
    np.testing.assert_allclose(w.lat[0, ORIGIN], 600 / 10_000.0, atol=1e-12)
    np.testing.assert_allclose(w.sog_kn, [600, 660, 720, 780, 840, 900])


def test_short_voyages_give_no_window_and_exactly_eleven_hours_give_none() -> None:
    # 11 hourly points (10 h + 1 min of points) has no future point: no window.
    assert len(make_windows(minute_points([601]))) == 0
    assert len(make_windows(minute_points([661]))) == 1
    assert len(make_windows(minute_points([100]))) == 0


def test_offset_shifts_the_hourly_grid() -> None:
    points = minute_points([961])
    w = make_windows(points, offset_min=30)
    # Hourly points at minutes 30, 90, ..., 930 -> 16 hours -> 5 windows.
    assert len(w) == 5
    first_t = points.get_column("t_s")[0]
    assert w.t_s[0, 0] == first_t + 30 * 60


def test_windows_of_several_voyages_never_mix_them() -> None:
    points = minute_points([900, 1500, 700])
    w = make_windows(points.sample(fraction=1.0, shuffle=True, seed=3))
    assert np.bincount(w.voyage_idx, minlength=3).tolist() == [4, 14, 1]
    valid = ~np.isnan(w.lat)
    voyage_of_value = np.floor(w.lat + 1e-9)
    assert np.all(
        voyage_of_value[valid] == np.repeat(w.voyage_idx, WINDOW_POINTS).reshape(-1, 15)[valid]
    )


def test_a_missing_minute_truncates_the_voyage_grid() -> None:
    points = minute_points([1500])
    holed = points.filter(pl.col("t_s") != points.get_column("t_s")[16 * 60])
    w = make_windows(holed)
    assert len(w) == 5  # hours 0..15 usable -> origins 10..14
    assert w.n_future.tolist() == [4, 4, 3, 2, 1]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 2000), min_size=1, max_size=6), st.integers(0, 59))
def test_windows_never_span_a_gap(lengths: list[int], offset: int) -> None:
    points = minute_points(lengths)
    w = make_windows(points, offset_min=offset)
    hours = [max((n - 1 - offset) // 60 + 1, 0) for n in lengths]
    assert len(w) == sum(max(h - ORIGIN - 1, 0) for h in hours)
    assert np.all((w.n_future >= 1) & (w.n_future <= 4))
    valid = ~np.isnan(w.lat)
    assert valid[:, : ORIGIN + 1].all()
    # Every valid point belongs to the window's voyage and is exactly one hour after the previous.
    voyage_of_value = np.floor(w.lat + 1e-9)
    assert np.all((voyage_of_value == w.voyage_idx[:, None])[valid])
    minute_of_value = np.round((w.lat - voyage_of_value) * 10_000.0)
    step = np.diff(minute_of_value, axis=1)[valid[:, 1:]]
    assert np.all(step == 60)


def test_windows_subset_and_npz_round_trip(tmp_path: Path) -> None:
    w = make_windows(minute_points([961, 1200]))
    part = w.subset(w.voyage_idx == 1)
    assert len(part) == len(w) - 6
    part.save(tmp_path / "w.npz")
    back = Windows.load(tmp_path / "w.npz")
    for name in ("t_s", "lat", "lon", "sog_kn", "cog_deg", "voyage_idx", "mmsi", "n_future"):
        np.testing.assert_array_equal(getattr(back, name), getattr(part, name))
    assert back.voyage_idx.dtype == np.int64 and back.lat.dtype == np.float64


def test_split_is_seeded_disjoint_and_eight_to_two() -> None:
    ids = [f"src/{200_000_000 + k}/20200101T000000Z" for k in range(250)]
    a = split_voyages(ids, 0.2, seed=7)
    assert a.sum() == 50
    np.testing.assert_array_equal(a, split_voyages(ids, 0.2, seed=7))
    assert not np.array_equal(a, split_voyages(ids, 0.2, seed=8))
    # Order-independent: the same voyages get the same split when listed in another order.
    perm = np.random.default_rng(0).permutation(250)
    b = split_voyages([ids[k] for k in perm], 0.2, seed=7)
    np.testing.assert_array_equal(b, a[perm])


def write_tracks_csv(path: Path, n_voyages: int) -> None:
    """A CSV of straight tracks, 14 h each at one fix per 90 s, with a 2 h gap between voyages."""
    rows = []
    t = 1_700_000_000
    for v in range(n_voyages):
        mmsi = 300_000_000 + v // 2
        for k in range(14 * 40 + 1):
            rows.append((mmsi, t + k * 90, 30.0 + v + k * 1e-3, -60.0 - k * 1e-3, 4.0))
        t += 14 * 3600 + 7200 if v % 2 == 0 else 0
    pl.DataFrame(rows, schema=["ship", "time", "y", "x", "speed"], orient="row").write_csv(path)


def test_prepare_writes_a_consistent_dataset_with_a_disjoint_split(tmp_path: Path) -> None:
    csv = tmp_path / "tracks.csv"
    write_tracks_csv(csv, 10)
    config = PrepareConfig(
        source="csv",
        inputs=(csv,),
        column_map=ColumnMap.parse("mmsi=ship,timestamp=time,lat=y,lon=x,sog=speed"),
    )
    manifest = prepare(config, tmp_path / "ds", progress=lambda line: None)
    ds = load_dataset(tmp_path / "ds")
    assert ds.manifest == manifest
    assert manifest["voyages"] == 10 == ds.voyages.height
    assert manifest["vessels"] == 5
    assert manifest["train_voyages"] == 8 and manifest["test_voyages"] == 2
    assert manifest["points"] == ds.points.height
    assert manifest["train_samples"] == len(ds.train) and manifest["test_samples"] == len(ds.test)
    train_v = set(ds.voyages.filter(pl.col("split") == "train").get_column("voyage_idx"))
    test_v = set(ds.voyages.filter(pl.col("split") == "test").get_column("voyage_idx"))
    assert not train_v & test_v
    assert set(ds.train.voyage_idx.tolist()) <= train_v
    assert set(ds.test.voyage_idx.tolist()) <= test_v
    by_split = ds.points.group_by("split").agg(pl.col("voyage_idx").unique())
    for split, idx in by_split.iter_rows():
        assert set(idx) == (train_v if split == "train" else test_v)
    # Windows rebuilt from the points file are the ones stored.
    again = make_windows(ds.points.filter(pl.col("split") == "train"))
    np.testing.assert_array_equal(again.lat, ds.train.lat)
    assert list(ds.points.columns[:10]) == [
        "voyage_idx",
        "voyage_id",
        "mmsi",
        "source",
        "t_s",
        "lat",
        "lon",
        "sog_kn",
        "cog_deg",
        "split",
    ]
    assert ds.points.get_column("t_s").to_numpy().__mod__(60).max() == 0
    assert manifest["content_hash"].startswith("sha256:")
    # Same inputs and configuration -> same content hash; a new run replaces the old atomically.
    again_manifest = prepare(config, tmp_path / "ds", progress=lambda line: None)
    assert again_manifest["content_hash"] == manifest["content_hash"]
    assert (tmp_path / "ds").is_symlink()
    releases = sorted(p.name for p in tmp_path.glob(".ds-*"))
    assert len(releases) == 2


def test_load_dataset_names_what_is_missing(tmp_path: Path) -> None:
    with pytest.raises(DataFormatError, match=r"manifest\.json"):
        load_dataset(tmp_path)


def test_join_files_lets_voyages_cross_file_boundaries(tmp_path: Path) -> None:
    whole = tmp_path / "whole.csv"
    write_tracks_csv(whole, 6)
    frame = pl.read_csv(whole)
    cut = int(frame.get_column("time").min()) + 23 * 3600  # 7 h into the second pair
    (tmp_path / "a").mkdir()
    first, second = tmp_path / "a" / "day1.csv", tmp_path / "a" / "day2.csv"
    frame.filter(pl.col("time") < cut).write_csv(first)
    frame.filter(pl.col("time") >= cut).write_csv(second)
    mapping = ColumnMap.parse("mmsi=ship,timestamp=time,lat=y,lon=x,sog=speed")

    def run(inputs: tuple[Path, ...], name: str, join: bool) -> Path:
        config = PrepareConfig(source="csv", inputs=inputs, column_map=mapping, join_files=join)
        prepare(config, tmp_path / name, progress=lambda line: None)
        return tmp_path / name

    one = load_dataset(run((whole,), "one", False))
    joined = load_dataset(run((first, second), "joined", True))
    split = load_dataset(run((first, second), "split", False))
    assert joined.manifest["voyages"] == one.manifest["voyages"] == 6
    assert split.manifest["voyages"] < 6  # voyages cut at the file boundary fall under 12 h
    cols = ["mmsi", "t_s", "lat", "lon", "sog_kn"]
    assert_frame_equal = pl.testing.assert_frame_equal
    assert_frame_equal(
        joined.points.select(cols).sort("mmsi", "t_s"), one.points.select(cols).sort("mmsi", "t_s")
    )
    assert joined.manifest["rows_read"] == one.manifest["rows_read"]
    assert joined.manifest["rows_kept"] == one.manifest["rows_kept"]
    # A voyage's source is the file of its first fix.
    crossing = joined.voyages.filter(pl.col("last_fix_s") >= cut).filter(
        pl.col("first_fix_s") < cut
    )
    assert crossing.height > 0
    assert set(crossing.get_column("source")) == {"day1"}


def test_vessel_groups_give_the_same_dataset_as_one_pass(ais_data: Path, tmp_path: Path) -> None:
    src = ais_data / "marinecadastre_2022-01-03_excerpt.csv"

    def run(group_rows: int, name: str) -> Path:
        config = PrepareConfig(
            source="noaa",
            inputs=(src,),
            cleaning=CleaningConfig(vessel_types=None),
            min_voyage_h=0.2,
            group_rows=group_rows,
        )
        prepare(config, tmp_path / name, progress=lambda line: None)
        return tmp_path / name

    whole = load_dataset(run(10_000_000, "whole"))
    grouped = load_dataset(run(60, "grouped"))  # 203 raw rows in groups of at most 60
    assert grouped.manifest["inputs"][0]["vessel_groups"] == 4
    assert whole.manifest["voyages"] > 0
    for key in ("voyages", "points", "rows_kept", "drops", "train_samples", "test_samples"):
        assert grouped.manifest[key] == whole.manifest[key], key
    cols = ["voyage_id", "mmsi", "t_s", "lat", "lon", "sog_kn", "cog_deg", "split"]
    polars.testing.assert_frame_equal(
        grouped.points.select(cols).sort("voyage_id", "t_s"),
        whole.points.select(cols).sort("voyage_id", "t_s"),
    )


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 1), st.sampled_from([60, 300, 900, 1800, 3600, 3601, 7200])),
        min_size=2,
        max_size=160,
    )
)
def test_windows_from_raw_fixes_never_span_a_report_gap_over_one_hour(
    steps: list[tuple[int, int]],
) -> None:
    from tests.training.helpers import make_fixes
    from training.data.resampling import resample
    from training.data.voyages import segment_voyages

    vessel = np.sort(np.array([s[0] for s in steps]))
    t = 1_600_000_000 + np.cumsum([s[1] for s in steps]).astype(np.int64)
    lat = 40.0 + np.arange(t.size) * 1e-3
    fixes = make_fixes(t, lat, np.full(t.size, -70.0), mmsi=vessel + 200_000_000)
    voyages = segment_voyages(fixes)
    grid = resample(fixes, voyages)
    points = pl.DataFrame(
        {
            "voyage_idx": grid.voyage.astype(np.int32),
            "mmsi": voyages.mmsi[grid.voyage],
            "t_s": grid.t_s,
            "lat": grid.lat,
            "lon": grid.lon,
        }
    )
    w = make_windows(points)
    gaps = np.flatnonzero((np.diff(t) > 3600) & (vessel[1:] == vessel[:-1]))
    for k in range(len(w)):
        valid = ~np.isnan(w.lat[k])
        t_first, t_last = w.t_s[k, 0], w.t_s[k, valid][-1]
        mine = vessel + 200_000_000 == w.mmsi[k]
        for g in gaps:
            if mine[g]:
                assert not (t[g] < t_last and t[g + 1] > t_first), "window spans a gap"
