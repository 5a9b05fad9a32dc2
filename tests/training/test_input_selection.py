"""Input selection out of region: the scores, the choice, the scope's base dataset, and the preset
the choice lands in (the shipped network does not read the turn rate; ``--inputs all`` does)."""

from __future__ import annotations

import json
import math

import pytest

from service.core.state import INPUT_NAMES
from training.commands.train import UNUSED_INPUTS, ablated, make_preset
from training.evaluation import rotation_train
from training.evaluation.cross_region import NEW_YORK, Rotation, write_rotation_dataset
from training.evaluation.input_selection import (
    FULL,
    MARGIN,
    arm_scores,
    choose,
    scope_name,
    write_scope_base,
)
from training.model.networks import GatedConfig

from .test_cross_region import SOURCES, write_base


def test_score_is_the_mean_log_ratio_over_folds_and_horizons() -> None:
    folds = {
        "a": {FULL: [1.0, 2.0, 3.0, 4.0], "x": [0.9, 1.8, 2.7, 3.6], "y": [1.0, 2.0, 3.0, 4.0]},
        "b": {FULL: [2.0, 2.0, 2.0, 2.0], "x": [2.2, 2.2, 2.2, 2.2], "y": [1.0, 2.0, 3.0, 4.0]},
    }
    scores = arm_scores(folds, ["x", "y", "z"])
    assert scores["x"] == pytest.approx((4 * math.log(0.9) + 4 * math.log(1.1)) / 8)
    assert scores["y"] == pytest.approx(sum(math.log(v / 2.0) for v in (1.0, 2.0, 3.0, 4.0)) / 8)
    assert "z" not in scores  # an arm missing from the folds is not scored


def test_an_input_stays_unless_dropping_it_pays_by_the_margin() -> None:
    assert choose({}) == FULL
    assert choose({"a": -MARGIN / 2, "b": +0.1}) == FULL
    assert choose({"a": -MARGIN * 1.5, "b": -MARGIN * 2}) == "b"


def test_scope_base_keeps_only_its_files_and_splits_like_any_base(tmp_path) -> None:
    base = write_base(tmp_path)
    keep = [NEW_YORK, SOURCES[2]]
    out = write_scope_base(base, keep, tmp_path / scope_name(keep) / "base")
    import polars as pl

    assert sorted(pl.read_parquet(out / "points.parquet")["source"].unique()) == sorted(keep)
    assert sorted(pl.read_parquet(out / "voyages.parquet")["source"].unique()) == sorted(keep)
    assert json.loads((out / "manifest.json").read_text())["scope"]["sources"] == sorted(keep)
    split = write_rotation_dataset(out, Rotation("h", "holdout", NEW_YORK), tmp_path / "rot")
    assert set(split.points.filter(pl.col("split") == "train")["source"]) == {SOURCES[2]}
    with pytest.raises(SystemExit, match="lacks"):
        write_scope_base(base, ["nowhere"], tmp_path / "other")


def test_full_preset_leaves_out_exactly_the_unused_inputs() -> None:
    """Three seeds found no removal that pays (reports/input-selection-seeds.md): the full
    preset reads every input; the mechanism stays for a choice that does."""
    preset = make_preset("full")
    assert preset.gated is not None
    unused = [INPUT_NAMES[i] for i in preset.gated.ablate_state]
    assert UNUSED_INPUTS == () and unused == []
    assert ablated(GatedConfig(), UNUSED_INPUTS).ablate_state == preset.gated.ablate_state
    assert ablated(GatedConfig(), ("turn_rate",)).ablate_state == (INPUT_NAMES.index("turn_right"),)
    # the rotation harness follows the preset unless told to read every input
    assert rotation_train.preset_for("full", 0).gated.ablate_state == preset.gated.ablate_state
    assert rotation_train.preset_for("reduced", 0, "all").gated.ablate_state == ()


def test_rotation_train_overrides_number_fields_of_the_gated_config_only() -> None:
    config = rotation_train.preset_for("reduced", 0).gated
    got = rotation_train.gated_overrides(config, ["dropout=0.3", "state_hidden=32"])
    assert (got.dropout, got.state_hidden) == (0.3, 32)
    assert got.ablate_state == config.ablate_state  # the preset's inputs stay
    # yes/no fields take 0/1 or true/false
    on = rotation_train.gated_overrides(config, ["evidence_hold_only=1", "ablate_rasters=false"])
    assert on.evidence_hold_only is True and on.ablate_rasters is False
    for bad in ("dropout", "nonsense=1", "ablate_rasters=yes", "ablate_state=1"):
        with pytest.raises(SystemExit, match="--gated"):
            rotation_train.gated_overrides(config, [bad])


def test_vts_train_inputs_all_reads_every_input_and_refuses_to_fine_tune_with_it() -> None:
    import argparse
    from pathlib import Path

    from training.commands.train import check_init, with_inputs

    full = make_preset("full")
    assert with_inputs(full, "preset") is full
    assert with_inputs(full, "all").gated.ablate_state == ()
    with pytest.raises(SystemExit, match="--inputs"):
        with_inputs(full, "some")
    args = argparse.Namespace(ablate=[], traffic_map=False, inputs="all")
    with pytest.raises(SystemExit, match="keeps the inputs of the model it starts from"):
        check_init(Path("models/cnn_ppo_actor.onnx"), full, args)
