"""``vts train`` pieces: the presets and the windows each stage sees (validation, cross-region)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.training.cnn_ppo_data import build_dataset
from training.commands.train import _load_windows, json_ready, make_preset
from training.dataset import Dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return build_dataset(tmp_path_factory.mktemp("train_cmd"))


def test_validation_voyages_are_held_out_of_the_fit_windows(dataset: Dataset) -> None:
    fit, fit_plain, val, test = _load_windows(dataset, make_preset("full"))
    assert not set(fit.voyage_idx) & set(val.voyage_idx)
    assert not set(fit_plain.voyage_idx) & set(val.voyage_idx)
    assert set(fit.voyage_idx) | set(val.voyage_idx) == set(dataset.train.voyage_idx)
    assert len(fit) > 2 * len(fit_plain)  # three start offsets per hour
    assert len(test) == len(dataset.test)


def test_holdout_source_trains_on_the_other_files_only(dataset: Dataset) -> None:
    import polars as pl

    held = "VirginiaBeach_2020_06_04_to_06_filtered"
    fit, _, val, test = _load_windows(dataset, make_preset("full"), held)
    source_of = dict(dataset.points.select("voyage_idx", "source").unique().iter_rows())
    assert {source_of[int(v)] for v in test.voyage_idx} == {held}
    assert held not in {source_of[int(v)] for v in np.concatenate([fit.voyage_idx, val.voyage_idx])}
    n_held = dataset.points.filter(pl.col("source") == held).get_column("voyage_idx").n_unique()
    assert len(np.unique(test.voyage_idx)) <= n_held


def test_presets_and_strict_json(tmp_path: Path) -> None:
    smoke, full = make_preset("smoke"), make_preset("full")
    assert smoke.ppo.total_updates < full.ppo.total_updates
    assert full.feature.grid_n == 16 and full.feature.frame == "motion"
    with pytest.raises(ValueError):
        make_preset("huge")
    assert json_ready({"a": [float("nan"), 1.0], "b": float("inf")}) == {
        "a": [None, 1.0],
        "b": None,
    }
