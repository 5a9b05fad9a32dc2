"""Issue 8's rotations: which points train and which test, the bar per rotation, the verdict."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from training.data.dataset import load_dataset
from training.evaluation.cross_region import (
    NEW_YORK,
    Rotation,
    best_prior,
    cached_model_forecasts,
    rotation_specs,
    split_rotation,
    time_cut_s,
    verdict,
    write_rotation_dataset,
)

SOURCES = ("US_coastal_2020_06_30", NEW_YORK, "VirginiaBeach_2020_06_04_to_06_filtered")


def _dataset() -> tuple[pl.DataFrame, pl.DataFrame]:
    """Per-minute points and voyages: one 20 h voyage per source, New York's two voyages span
    0-20 h and 10-30 h (the New York time span is 30 h, so its cut is at 24 h)."""
    rows, voys = [], []
    spans = {SOURCES[0]: [(0, 20)], NEW_YORK: [(0, 20), (10, 30)], SOURCES[2]: [(0, 20)]}
    idx = 0
    for source, parts in spans.items():
        for lo, hi in parts:
            t = np.arange(lo * 3600, hi * 3600 + 1, 60, dtype=np.int64)
            rows.append(
                pl.DataFrame(
                    {
                        "voyage_idx": np.full(t.size, idx, np.int32),
                        "voyage_id": [f"{source}/{idx}"] * t.size,
                        "mmsi": np.full(t.size, 100 + idx, np.int64),
                        "source": [source] * t.size,
                        "t_s": t,
                        "lat": 40.0 + t / 3600.0 * 0.1,
                        "lon": np.full(t.size, -70.0),
                        "sog_kn": np.full(t.size, np.nan),
                        "cog_deg": np.full(t.size, np.nan),
                        "split": ["train"] * t.size,
                    }
                )
            )
            voys.append(
                {
                    "voyage_idx": idx,
                    "voyage_id": f"{source}/{idx}",
                    "mmsi": 100 + idx,
                    "source": source,
                    "split": "train",
                    "start_s": int(t[0]),
                    "end_s": int(t[-1]),
                    "n_points": int(t.size),
                    "n_fixes": int(t.size),
                    "first_fix_s": int(t[0]),
                    "last_fix_s": int(t[-1]),
                }
            )
            idx += 1
    voyages = pl.DataFrame(voys).with_columns(pl.col("voyage_idx").cast(pl.Int32))
    return pl.concat(rows), voyages


def test_four_rotations_and_their_bars() -> None:
    rots = rotation_specs(list(SOURCES))
    assert [r.name for r in rots] == [
        f"holdout-{NEW_YORK}",
        f"holdout-{SOURCES[0]}",
        f"holdout-{SOURCES[2]}",
        f"time-{NEW_YORK}",
    ]
    assert [r.bar for r in rots] == [1.15, 1.00, 1.00, 1.00]
    assert [r.name for r in rotation_specs(["a", "b"])] == ["holdout-a", "holdout-b"]


def test_time_cut_is_at_80_percent_of_the_span() -> None:
    assert time_cut_s([100.0, 300.0, 200.0]) == pytest.approx(260.0)
    assert time_cut_s([0.0, 10.0], test_fraction=0.5) == pytest.approx(5.0)


def test_leave_one_out_tests_every_voyage_of_the_held_out_file_only() -> None:
    points, voyages = _dataset()
    split = split_rotation(points, voyages, Rotation("h", "holdout", SOURCES[2]))
    test_src = split.points.filter(pl.col("split") == "test").get_column("source").unique()
    train_src = split.points.filter(pl.col("split") == "train").get_column("source").unique()
    assert test_src.to_list() == [SOURCES[2]]
    assert sorted(train_src.to_list()) == sorted([SOURCES[0], NEW_YORK])
    assert split.replay_voyages.get_column("voyage_idx").to_list() == [3]
    assert split.cut_s is None
    assert split.points.height == points.height


def test_time_split_cuts_new_york_at_the_cut_and_renumbers_the_part_after_it() -> None:
    points, voyages = _dataset()
    split = split_rotation(points, voyages, Rotation("t", "time", NEW_YORK))
    cut = 24 * 3600.0
    assert split.cut_s == pytest.approx(cut)
    assert split.points.get_column("source").unique().to_list() == [NEW_YORK]
    train = split.points.filter(pl.col("split") == "train")
    test = split.points.filter(pl.col("split") == "test")
    assert train.get_column("t_s").max() < cut <= test.get_column("t_s").min()
    # voyage 1 ends before the cut: all train; voyage 2 crosses it: two voyages
    assert sorted(train.get_column("voyage_idx").unique().to_list()) == [1, 2]
    # after-cut parts are numbered from the dataset's max voyage_idx + 1 in New York's order
    assert test.get_column("voyage_idx").unique().to_list() == [4 + 1]
    v = split.voyages.sort("voyage_idx")
    assert v.get_column("voyage_idx").to_list() == [1, 2, 5]
    assert v.get_column("split").to_list() == ["train", "train", "test"]
    after = v.filter(pl.col("voyage_idx") == 5).row(0, named=True)
    assert after["start_s"] == cut and after["end_s"] == 30 * 3600
    assert after["voyage_id"].endswith("/after-cut")
    # the judged replay runs over the whole original voyage (history may precede the cut)
    assert split.replay_voyages.get_column("voyage_idx").to_list() == [2]


def write_base(root: Path) -> Path:
    """:func:`_dataset` written as a base dataset (points, voyages, manifest) in ``root/base``."""
    points, voyages = _dataset()
    base = root / "base"
    base.mkdir()
    points.write_parquet(base / "points.parquet")
    voyages.write_parquet(base / "voyages.parquet")
    (base / "manifest.json").write_text(json.dumps({"format": 1}))
    return base


def test_rotation_dataset_loads_as_a_prepared_dataset(tmp_path) -> None:
    base = write_base(tmp_path)
    rot = Rotation("t", "time", NEW_YORK)
    write_rotation_dataset(base, rot, tmp_path / "rot")
    ds = load_dataset(tmp_path / "rot")
    assert ds.manifest["rotation"]["cut_s"] == pytest.approx(24 * 3600.0)
    assert len(ds.train) > 0 and len(ds.test) == 0  # 6 h after the cut: too short a window
    assert np.all(ds.train.t_s[np.isfinite(ds.train.lat)] < 24 * 3600.0)


def test_best_prior_and_verdict() -> None:
    rmse = {
        "constant velocity": [2.0, 4.0, 6.0, 8.0],
        "dead reckoning (current velocity)": [1.0, 5.0, 7.0, 9.0],
        "stay-put": [3.0, 3.5, 5.0, 10.0],
    }
    best, names = best_prior(rmse)
    assert best == [1.0, 3.5, 5.0, 8.0]
    assert names == [
        "dead reckoning (current velocity)",
        "stay-put",
        "stay-put",
        "constant velocity",
    ]
    ok = verdict([0.9, 1.0, 0.7, 0.8], [1, 2, 3, 4], [2, 3, 4, 5], 1.0)
    assert ok["bar_met"] and ok["below_prior_gate"] and not ok["goal_met"]
    bad = verdict([0.5, 1.1, 0.5, 0.5], [1, 2, 3, 4], [2, 2, 4, 5], 1.15)
    assert bad["bar_met"] and not bad["below_prior_gate"] and not bad["goal_met"]
    assert not verdict([1.2, 0.5, 0.5, 0.5], [1, 1, 1, 1], [2, 2, 2, 2], 1.15)["bar_met"]


def test_the_gate_is_compared_over_its_seeds_and_against_its_best_seed() -> None:
    from training.evaluation.cross_region import GATE, gate_name, gate_summary

    assert gate_name(0) == GATE and gate_name(3) == f"{GATE} seed 3"
    rmse = {
        "stay-put": [2.0, 4.0, 6.0, 8.0],
        GATE: [1.0, 2.0, 3.0, 4.0],
        gate_name(3): [3.0, 4.0, 5.0, 6.0],
        "CNN-PPO seed 0": [1.5, 2.5, 3.5, 4.5],
    }
    gate = gate_summary(rmse, [2.0, 4.0, 6.0, 8.0])
    assert gate is not None and gate["seeds"] == [0, 3]
    assert gate["rmse_km_mean"] == [2.0, 3.0, 4.0, 5.0]
    assert gate["rmse_km_min"] == [1.0, 2.0, 3.0, 4.0]
    assert gate["ratio_mean"] == [1.0, 0.75, 4.0 / 6.0, 5.0 / 8.0]
    v = verdict([0.9] * 4, rmse["CNN-PPO seed 0"], gate["rmse_km_mean"], 1.0, gate["rmse_km_min"])
    # Below the mean of the gate's seeds, not below its best seed.
    assert v["below_prior_gate"] and not v["below_best_gate_seed"]
    assert "below_best_gate_seed" not in verdict([0.9] * 4, [1] * 4, [2] * 4, 1.0)
    assert gate_summary({"stay-put": [1.0] * 4}, [1.0] * 4) is None


def test_model_forecasts_are_cached_by_the_model_file_and_the_judged_samples(
    tmp_path, monkeypatch
) -> None:
    from training.evaluation import cross_region

    calls = []

    def fake(model, judged):
        calls.append(model.read_bytes())
        return {"lat": np.full((2, 4), len(calls), float), "lon": np.zeros((2, 4)), "n": 2}

    monkeypatch.setattr(cross_region, "model_forecasts", fake)
    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"one")
    first = cached_model_forecasts(tmp_path, "CNN-PPO seed 0", onnx, None, "judged-a")
    again = cached_model_forecasts(tmp_path, "CNN-PPO seed 0", onnx, None, "judged-a")
    assert len(calls) == 1 and again["n"] == 2
    np.testing.assert_array_equal(again["lat"], first["lat"])
    assert (tmp_path / "forecasts" / "cnn-ppo-seed-0.npz").is_file()
    onnx.write_bytes(b"two")
    assert (
        cached_model_forecasts(tmp_path, "CNN-PPO seed 0", onnx, None, "judged-a")["lat"][0, 0] == 2
    )
    cached_model_forecasts(tmp_path, "CNN-PPO seed 0", onnx, None, "judged-b")
    assert calls == [b"one", b"two", b"two"]
