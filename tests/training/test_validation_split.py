"""Validation voyages: the plain draw, and the draw per source file (``stratify_validation``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pytest

from training.commands.train import make_preset, validation_strata
from training.data.dataset import WINDOW_POINTS, Windows
from training.evaluation.scoring import (
    ORIGIN,
    RECENT_POOL,
    UNLISTED_SOURCE,
    split_validation,
    window_sources,
)


def _windows(voyage_idx: np.ndarray) -> Windows:
    n = voyage_idx.size
    grid = np.zeros((n, WINDOW_POINTS))
    return Windows(
        t_s=grid, lat=grid, lon=grid, sog_kn=np.zeros(n), cog_deg=np.zeros(n),
        voyage_idx=voyage_idx.astype(np.int64), mmsi=np.zeros(n, np.int64),
        n_future=np.full(n, 4, np.int64),
    )  # fmt: skip


def _two_files() -> tuple[Windows, pl.DataFrame]:
    """File A: 40 short voyages of 5 windows; file B: 6 long voyages of 50 windows."""
    a = np.repeat(np.arange(40), 5)
    b = np.repeat(np.arange(100, 106), 50)
    voyages = pl.DataFrame(
        {
            "voyage_idx": [*range(40), *range(100, 106)],
            "source": ["A"] * 40 + ["B"] * 6,
        }
    )
    return _windows(np.concatenate([a, b])), voyages


def test_the_plain_draw_holds_out_a_share_of_the_voyages() -> None:
    w, _ = _two_files()
    fit, val = split_validation(w, 0.2, seed=0)
    assert np.all(fit ^ val)
    held = np.unique(w.voyage_idx[val])
    assert held.size == round(0.2 * 46)
    for v in held:  # whole voyages
        assert val[w.voyage_idx == v].all()


@pytest.mark.parametrize("seed", range(8))
def test_each_file_holds_out_its_share_of_its_own_windows(seed: int) -> None:
    w, voyages = _two_files()
    src = window_sources(w, voyages)
    fit, val = split_validation(w, 0.2, seed, src)
    assert np.all(fit ^ val)
    # File A: 200 windows in voyages of 5, so exactly 40 held out; file B: 300 windows in
    # voyages of 50, so the nearest whole-voyage count to 60, i.e. one voyage (50).
    assert int((val & (src == "A")).sum()) == 40
    assert int((val & (src == "B")).sum()) == 50
    for v in np.unique(w.voyage_idx[val]):
        assert val[w.voyage_idx == v].all()


def test_a_file_of_one_voyage_is_never_held_out_whole() -> None:
    w = _windows(np.concatenate([np.repeat(np.arange(10), 3), np.full(30, 50)]))
    src = np.array(["A"] * 30 + ["B"] * 30)
    fit, val = split_validation(w, 0.9, seed=1, strata=src)
    assert not val[src == "B"].any()  # B's only voyage stays in the fit part
    assert fit[src == "A"].any()  # A keeps at least one voyage to fit on


def test_window_sources_and_the_preset_switch() -> None:
    w, voyages = _two_files()
    extra = _windows(np.array([5, 100_005]))  # 100_005: an augmented copy, not in the table
    assert window_sources(extra, voyages).tolist() == ["A", UNLISTED_SOURCE]
    assert window_sources(extra, voyages.clear()).tolist() == [UNLISTED_SOURCE] * 2
    preset = make_preset("full")
    assert not preset.stratify_validation
    assert validation_strata(w, voyages, preset) is None
    on = dataclasses.replace(preset, stratify_validation=True)
    assert validation_strata(w, voyages, on).tolist() == window_sources(w, voyages).tolist()
    one_file = voyages.with_columns(pl.lit("A").alias("source"))
    assert validation_strata(w, one_file, on) is None  # one file: the plain draw


@pytest.mark.parametrize("seed", range(6))
def test_recent_validation_draws_from_the_latest_voyages(seed: int) -> None:
    """50 voyages of 4 windows, voyage v ending at hour v: the validation voyages (a fifth of
    them, as the plain draw) come from the RECENT_POOL times as many latest ones, different
    ones for different seeds."""
    vid = np.repeat(np.arange(50), 4)
    w = _windows(vid)
    w.t_s[:, ORIGIN] = 3600.0 * vid + np.tile(np.arange(4), 50)  # voyage v ends at hour v
    fit, val = split_validation(w, 0.2, seed, recent=True)
    assert np.all(fit ^ val)
    held = np.unique(w.voyage_idx[val])
    assert held.size == 10  # a fifth of 50, as the plain draw
    assert held.min() >= 50 - int(RECENT_POOL * 10)  # only the 20 latest voyages
    for v in held:
        assert val[w.voyage_idx == v].all()
    draws = {tuple(np.unique(vid[split_validation(w, 0.2, s, recent=True)[1]])) for s in range(6)}
    assert len(draws) > 1


def test_recent_validation_keeps_a_voyage_to_fit_on() -> None:
    w = _windows(np.repeat(np.arange(3), 5))
    fit, val = split_validation(w, 0.9, seed=0, recent=True)
    assert fit.any() and val.any()
    one = _windows(np.zeros(5, np.int64))
    fit, val = split_validation(one, 0.2, seed=0, recent=True)
    assert fit.all() and not val.any()
