"""``vts train`` on a dataset with more windows than the preset's caps trains and scores on the
caps: the windows are capped before any state or raster is built, and the log states the caps."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import training.commands.train as train_cmd
from tests.training.cnn_ppo_data import build_dataset
from training.commands.train import (
    add_arguments,
    make_preset,
    prepare_gated_data,
    run_gated_training,
)

torch.set_num_threads(1)


def test_the_full_preset_is_capped_above_the_bundled_set() -> None:
    full = make_preset("full")
    assert full.max_fit_windows is not None and full.max_test_windows is not None
    assert full.max_fit_windows >= 5313  # the bundled set's fit windows: unchanged by the cap


def test_windows_over_the_cap_are_dropped_before_their_states_are_built(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ds = build_dataset(tmp_path)
    preset = dataclasses.replace(
        make_preset("smoke"), max_fit_windows=60, max_val_windows=20, max_test_windows=25
    )
    built: list[int] = []
    real = train_cmd.window_states

    def counting(points: Any, windows: Any, config: Any, **kw: Any) -> Any:
        built.append(len(windows))
        return real(points, windows, config, **kw)

    monkeypatch.setattr(train_cmd, "window_states", counting)
    data = prepare_gated_data(ds.root, preset, None, "voyage")
    assert (len(data.fit), len(data.val), len(data.test)) == (60, 20, 25)
    assert built == [60, 20, 25]  # states only for the kept windows
    caps = data.split_info["caps"]
    assert caps["after"] == {"fit": 60, "val": 20, "test": 25}
    assert all(caps["before"][k] > caps["after"][k] for k in ("fit", "val", "test"))
    assert len(set(data.fit.voyage_idx.tolist())) > 5  # drawn across voyages, not one voyage

    monkeypatch.setattr(train_cmd, "window_states", real)
    log = run_gated_training(ds.root, tmp_path / "run", preset, threads=1, compare_generic=False)
    assert log["dataset"]["n_fit_windows"] == 60 and log["dataset"]["n_test_windows"] == 25
    assert log["split"]["caps"]["max_fit_windows"] == 60
    assert log["test"]["cnn_ppo"]["n"][0] <= 25


def test_a_voyage_cap_trains_on_every_window_of_fewer_voyages(tmp_path: Path) -> None:
    ds = build_dataset(tmp_path)
    preset = dataclasses.replace(
        make_preset("smoke"), max_fit_windows=None, max_val_windows=20, max_test_windows=25
    )
    whole = prepare_gated_data(ds.root, preset, None, "voyage")
    capped = prepare_gated_data(
        ds.root, dataclasses.replace(preset, max_fit_voyages=7), None, "voyage"
    )
    kept = set(capped.fit.voyage_idx.tolist())
    assert len(kept) == 7 < len(set(whole.fit.voyage_idx.tolist()))
    assert kept <= set(whole.fit.voyage_idx.tolist())  # drawn from the fit voyages only
    # every window of the drawn voyages, not a thinner sample of them
    assert len(capped.fit) == int(np.isin(whole.fit.voyage_idx, sorted(kept)).sum())
    assert len(capped.val) == len(whole.val) and len(capped.test) == len(whole.test)
    caps = capped.split_info["caps"]
    assert caps["max_fit_voyages"] == 7 and caps["fit_voyages"]["after"] == 7
    assert caps["fit_voyages"]["before"] == len(set(whole.fit.voyage_idx.tolist()))


def test_the_voyage_cap_is_refused_where_it_would_be_ignored() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--preset", "rasters-only", "--max-fit-voyages", "3"])
    with pytest.raises(SystemExit, match="needs the gated preset"):
        train_cmd.run(args)
    with pytest.raises(SystemExit, match="at least 1"):
        train_cmd.run(parser.parse_args(["--max-fit-voyages", "0"]))
