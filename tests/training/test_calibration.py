"""Split-conformal ``radius90_km``: the quantile rule, and coverage on held-back real voyages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.core.ais import HISTORY_STEPS
from service.core.uncertainty import radius90_km, situation_of
from tests.training.cnn_ppo_data import build_dataset
from training.data.dataset import make_windows
from training.evaluation.calibration import (
    POOLINGS,
    calibrate,
    conformal_quantile,
    kinematic_forecasts,
    pooled_quantile,
    window_errors_km,
)


def test_conformal_quantile_is_the_finite_sample_rank() -> None:
    # n = 9: rank ceil(10 * 0.9) = 9, the largest; n = 19: rank 18.
    assert conformal_quantile(np.arange(1.0, 10.0)) == 9.0
    assert conformal_quantile(np.arange(1.0, 20.0)) == 18.0
    # n = 8: rank 9 > 8, no finite radius at 90 %.
    assert conformal_quantile(np.arange(1.0, 9.0)) is None
    assert conformal_quantile([np.nan, 1.0, 2.0], coverage=0.5) == 2.0


def test_pooled_quantile_weights_files_as_asked() -> None:
    # A large file of small scores and a small file of large ones.
    big = np.linspace(0.01, 1.0, 900)
    small = np.linspace(1.01, 5.0, 100)
    scores = np.concatenate([big, small])
    groups = np.array(["big"] * 900 + ["small"] * 100)
    pooled = pooled_quantile(scores, groups, coverage=0.9, pooling="windows", min_n=40)
    # every window once: the big file's 90 % sets it (rank 901 of 1000: the small file's first)
    assert pooled == conformal_quantile(scores) == small[0]
    worst = pooled_quantile(scores, groups, coverage=0.9, pooling="worst", min_n=40)
    assert worst == conformal_quantile(small)
    files = pooled_quantile(scores, groups, coverage=0.9, pooling="files", min_n=40)
    assert files is not None and pooled < files < worst
    # equal weights: half the mass is the big file (its 900 / 901 < 1), the rest must come from
    # the small file, so the radius covers the small file at about 80 %
    cover = np.mean(small <= files)
    assert 0.79 <= cover <= 0.82
    # the equal-mixture rule holds: each file's finite-sample share, averaged, reaches 90 %
    share = np.mean([np.sum(big <= files) / 901, np.sum(small <= files) / 101])
    assert share >= 0.9
    # a file under min_n is not a file of its own; with one file left it is the pooled rule
    lone = pooled_quantile(scores, groups, coverage=0.9, pooling="worst", min_n=200)
    assert lone == pooled
    assert pooled_quantile(scores, None, coverage=0.9, pooling="files", min_n=40) == pooled
    # NaN scores are dropped with their group
    with_nan = np.concatenate([scores, [np.nan]])
    g_nan = np.concatenate([groups, ["small"]])
    assert pooled_quantile(with_nan, g_nan, coverage=0.9, pooling="worst", min_n=40) == worst


@pytest.fixture(scope="module")
def windows(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    ds = build_dataset(tmp_path_factory.mktemp("calibration"))
    return make_windows(ds.points)


def test_radius_covers_held_back_voyages_at_90_percent(windows) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(7)
    voyages = np.unique(windows.voyage_idx)
    held = rng.choice(voyages, size=voyages.size // 2, replace=False)
    test_mask = np.isin(windows.voyage_idx, held)
    fit, test = windows.subset(~test_mask), windows.subset(test_mask)
    table = calibrate(None, fit)
    assert {"constant-velocity", "stay-put"} <= set(table.methods)
    assert "dead-reckoning" not in table.methods  # tracktable has no SOG/COG
    hist_h = np.full(len(test), HISTORY_STEPS)
    situation = situation_of(test.lat[:, :11], test.lon[:, :11], hist_h, test.sog_kn)
    for method, (lat, lon) in kinematic_forecasts(test, 4).items():
        if method not in table.methods:
            continue
        radius = radius90_km(
            table,
            method,
            situation,
            lat,
            lon,
            test.lat[:, HISTORY_STEPS],
            test.lon[:, HISTORY_STEPS],
        )
        assert np.all(np.diff(radius, axis=1) >= 0), "radius must not shrink with the horizon"
        errors = window_errors_km(test, lat, lon)
        for k in range(4):
            ok = np.isfinite(errors[:, k])
            coverage = float(np.mean(errors[ok, k] <= radius[ok, k]))
            assert 0.82 <= coverage <= 0.97, (method, k + 1, coverage)
        # Situation cells make it sharper than one radius for all: stopped vessels get less.
        stopped = situation.speed_km_h < 1.0
        assert radius[stopped, 0].mean() < table.methods[method].radius90_km[0]


def test_table_round_trips_through_a_sidecar(windows, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from service.core.model_card import ModelCard

    table = calibrate(None, windows.subset(np.arange(400)))
    card = ModelCard.model_validate(
        {
            "version": "v",
            "onnx_file": "m.onnx",
            "onnx_sha256": "0" * 64,
            "opset": 17,
            "features": {},
            "action": {"scale_km": 1.0},
        }
    )
    assert card.calibration is None  # a sidecar without the table still loads
    card.calibration = table
    card.save(tmp_path / "m.json")
    assert ModelCard.load(tmp_path / "m.json").calibration == table


def test_the_committed_model_carries_its_radius_table() -> None:
    from service.config import DEFAULT_MODEL_PATH
    from service.core.model_card import ModelCard, sidecar_path

    if not DEFAULT_MODEL_PATH.is_file():
        pytest.skip("no committed model yet")
    table = ModelCard.load(sidecar_path(DEFAULT_MODEL_PATH)).calibration
    assert table is not None, "calibrate it: python -m training.evaluation.calibration"
    assert {"cnn-ppo", "constant-velocity", "stay-put"} <= set(table.methods)
    # Format 2: the normalised radius for the model and the fallbacks (vts export writes it).
    assert table.format_version == 2
    assert {"cnn-ppo", "constant-velocity", "stay-put"} <= set(table.normalised)


def test_calibrate_writes_format_2_on_the_default_or_the_sharpest_evidence(windows) -> None:  # type: ignore[no-untyped-def]
    from service.core.uncertainty import DEFAULT_EVIDENCE, EVIDENCE

    default = calibrate(None, windows)
    assert default.format_version == 2
    assert DEFAULT_EVIDENCE == ("reach_straight",)
    assert {f.evidence for f in default.normalised.values()} == {"reach_straight"}
    table = calibrate(None, windows, evidence=EVIDENCE)
    for method, fit in table.normalised.items():
        assert set(fit.candidates_mean_radius_km) == set(EVIDENCE), method
        best = min(fit.candidates_mean_radius_km, key=fit.candidates_mean_radius_km.__getitem__)
        assert fit.evidence == best
        assert len(fit.quantile) == 4 and all(q > 0 for q in fit.quantile)
    # Without the normalised fit: the format-1 table, identical to the format-2 table's cells.
    old = calibrate(None, windows, normalised=False)
    assert old.format_version == 1 and old.normalised == {}
    assert old.methods == table.methods


def test_calibrate_pools_the_source_files_as_asked(windows) -> None:  # type: ignore[no-untyped-def]
    # two halves of the windows as two "files"
    groups = np.where(np.arange(len(windows)) % 2 == 0, "a", "b")
    fits = {p: calibrate(None, windows, groups=groups, pooling=p) for p in POOLINGS}
    for p, table in fits.items():
        assert table.source["pooling"] == p
    plain = calibrate(None, windows)
    assert plain.source["pooling"] == "windows"
    for method, fit in fits["windows"].normalised.items():
        assert fit.quantile == plain.normalised[method].quantile, method
        worst = fits["worst"].normalised[method].quantile
        # the worst file's own quantile is never below the pooled one's
        assert all(w >= q - 1e-12 for w, q in zip(worst, fit.quantile, strict=True)), method
    # the cell table does not depend on the pooling
    assert fits["worst"].methods == plain.methods


def test_calibrate_caps_the_windows_it_forecasts(windows) -> None:  # type: ignore[no-untyped-def]
    seen: list[int] = []

    def forecaster(w):  # type: ignore[no-untyped-def]
        seen.append(len(w))
        return kinematic_forecasts(w, 4)["stay-put"]

    table = calibrate(forecaster, windows, max_windows=300)
    assert seen == [300] and table.source["windows"] == 300
    assert table.source["windows_available"] == len(windows) > 300
    assert calibrate(forecaster, windows, max_windows=None).source["windows"] == len(windows)
