"""Choosing a statistical baseline's hyper-parameters on the training windows.

Every candidate is scored on the same training windows that have all four future hours, by the
mean over horizons of the distance RMSE, the quantity the evaluation reports. A deterministic
subsample keeps the search fast; the test windows are never looked at.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from service.core.ais import MAX_HORIZON_H
from service.core.geodesy import FloatArray, haversine_km
from training.baselines.base import future, history

if TYPE_CHECKING:
    from training.data.dataset import Windows

P = TypeVar("P")

#: At most this many training windows score each candidate.
MAX_TUNING_SAMPLES = 20_000


def tuning_windows(train: Windows, seed: int = 0) -> Windows:
    """Training windows with every future hour, subsampled deterministically."""
    full = np.flatnonzero(np.asarray(train.n_future) >= MAX_HORIZON_H)
    if len(full) > MAX_TUNING_SAMPLES:
        full = np.sort(np.random.default_rng(seed).choice(full, MAX_TUNING_SAMPLES, replace=False))
    return train.subset(full)


def mean_horizon_rmse_km(pred_lat: FloatArray, pred_lon: FloatArray, windows: Windows) -> float:
    """Mean over horizons 1..H of the distance RMSE (km); NaN forecasts count as failures."""
    true_lat, true_lon = future(windows, pred_lat.shape[1])
    err = haversine_km(pred_lat, pred_lon, true_lat, true_lon)
    if not np.all(np.isfinite(err)):
        return float("inf")
    return float(np.mean(np.sqrt(np.mean(err**2, axis=0))))


def grid_search(
    candidates: Sequence[P],
    forecast: Callable[[P, FloatArray, FloatArray], tuple[FloatArray, FloatArray]],
    train: Windows,
) -> tuple[P, dict[str, float]]:
    """The candidate with the lowest :func:`mean_horizon_rmse_km` on the tuning windows, and the
    score (km) of every candidate keyed by its ``repr``."""
    assert candidates, "grid_search needs at least one candidate"
    windows = tuning_windows(train)
    assert len(windows) > 0, "no training window has all future hours: cannot tune"
    lat, lon = history(windows)
    scores = {repr(c): mean_horizon_rmse_km(*forecast(c, lat, lon), windows) for c in candidates}
    best = min(candidates, key=lambda c: scores[repr(c)])
    return best, scores
