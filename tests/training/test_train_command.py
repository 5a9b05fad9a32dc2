"""``vts train`` pieces: the presets and the windows each stage sees (validation, cross-region)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from tests.training.cnn_ppo_data import build_dataset
from training.commands.train import (
    _load_windows,
    add_arguments,
    apply_overrides,
    json_ready,
    make_preset,
)
from training.data.dataset import Dataset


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


def test_balance_sources_oversamples_every_file_to_the_largest(dataset: Dataset) -> None:
    # Without the full preset's window cap (it subsamples after balancing, on large sets only).
    uncapped = dataclasses.replace(make_preset("full"), max_fit_windows=None)
    preset = dataclasses.replace(uncapped, balance_sources=True)
    plain, _, val, _ = _load_windows(dataset, uncapped)
    fit, _, val_b, _ = _load_windows(dataset, preset)
    source_of = dict(dataset.points.select("voyage_idx", "source").unique().iter_rows())
    before = np.unique([source_of[int(v)] for v in plain.voyage_idx], return_counts=True)
    after = np.unique([source_of[int(v)] for v in fit.voyage_idx], return_counts=True)
    assert list(after[0]) == list(before[0]) and len(after[0]) > 1
    assert set(after[1]) == {before[1].max()}
    assert set(fit.voyage_idx) == set(plain.voyage_idx)  # oversampled, nothing new or lost
    assert len(val_b) == len(val)


def test_override_options_change_only_what_is_given() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    full = make_preset("full")
    same = apply_overrides(full, parser.parse_args([]))
    assert same == full
    args = parser.parse_args(
        ["--straightness-power", "4", "--correction-scale", "0.5", "--anchor-coef", "0"]
    )
    changed = apply_overrides(full, args)
    assert changed.network["straightness_power"] == 4.0
    assert changed.correction_scale == 0.5 and changed.ppo.anchor_coef == 0.0
    assert changed.network["prior_gate"] == full.network["prior_gate"]
    assert apply_overrides(full, parser.parse_args(["--speed-warp", "1.3"])).speed_warp == 1.3
    assert apply_overrides(full, parser.parse_args(["--speed-warp", "0"])).speed_warp == 0.0
    with pytest.raises(SystemExit, match="--speed-warp must be 0"):
        apply_overrides(full, parser.parse_args(["--speed-warp", "0.8"]))
    longer = apply_overrides(full, parser.parse_args(["--warm-start-epochs", "24"]))
    assert longer.gated_supervised is not None and full.gated_supervised is not None
    assert longer.gated_supervised.epochs_per_round == 24
    assert dataclasses.replace(longer.gated_supervised, epochs_per_round=6) == full.gated_supervised
    with pytest.raises(SystemExit, match="must be 1 or more"):
        apply_overrides(full, parser.parse_args(["--warm-start-epochs", "0"]))
    rasters = make_preset("rasters-only")
    with pytest.raises(SystemExit, match="needs the gated preset"):
        apply_overrides(rasters, parser.parse_args(["--warm-start-epochs", "2"]))


def test_evidence_gate_option_sets_the_gated_network_or_says_why_not() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    full = make_preset("full")
    # the full preset's gate carries the evidence term on the holding priors, as a boost only
    assert full.gated is not None and full.gated.evidence_gate == 10.0
    assert full.gated.evidence_hold_only and full.gated.evidence_boost_only
    assert full.gated.evidence_steps == 4
    off = apply_overrides(full, parser.parse_args(["--evidence-gate", "0"]))
    assert off.gated is not None and off.gated.evidence_gate == 0.0
    assert dataclasses.replace(off.gated, evidence_gate=10.0) == full.gated  # nothing else
    smoke = make_preset("smoke")
    assert smoke.gated is not None and smoke.gated.evidence_gate == 0.0  # off unless asked
    on = apply_overrides(smoke, parser.parse_args(["--evidence-gate", "5"]))
    assert on.gated is not None and on.gated.evidence_gate == 5.0
    # asked for, it is the full preset's form
    assert on.gated.evidence_hold_only and on.gated.evidence_boost_only
    with pytest.raises(SystemExit, match="--evidence-gate must be 0"):
        apply_overrides(full, parser.parse_args(["--evidence-gate", "-1"]))
    with pytest.raises(SystemExit, match="--evidence-gate must be 0"):
        apply_overrides(full, parser.parse_args(["--evidence-gate", "nan"]))
    with pytest.raises(SystemExit, match="keeps the network"):
        apply_overrides(full, parser.parse_args(["--evidence-gate", "10", "--init", "m.onnx"]))
    with pytest.raises(SystemExit, match="needs the gated preset"):
        apply_overrides(make_preset("rasters-only"), parser.parse_args(["--evidence-gate", "10"]))
