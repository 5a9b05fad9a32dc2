"""Scoring learnt actors on windows: a numpy policy wrapper and per-horizon distance errors.

Multi-hour errors come from :func:`service.core.rollout.rollout`, the same autoregressive loop the
API
runs, so a validation score here means what a forecast from the service means.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt
import torch

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H
from service.core.features import FeatureConfig, build_features, decode_action
from service.core.geodesy import FloatArray, haversine_km
from service.core.rollout import rollout, step_positions
from training.model.networks import Actor

if TYPE_CHECKING:
    import polars as pl

    from training.data.dataset import Windows

ORIGIN = HISTORY_STEPS


class TorchPolicy:
    """A PyTorch actor as a :data:`service.core.rollout.Policy`: ``[B, C, N, N]`` -> ``[B, 2]``
    km."""

    def __init__(self, actor: Actor, *, chunk: int = 4096) -> None:
        self.actor = actor
        self.chunk = chunk

    def __call__(self, maps: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Deterministic actions (the tanh mean times scale_km), computed without gradients."""
        was_training = self.actor.training
        self.actor.eval()
        out = np.empty((maps.shape[0], 2), np.float32)
        with torch.no_grad():
            for lo in range(0, maps.shape[0], self.chunk):
                x = torch.from_numpy(np.ascontiguousarray(maps[lo : lo + self.chunk]))
                out[lo : lo + self.chunk] = self.actor.mean(x).numpy()
        self.actor.train(was_training)
        return out


def horizon_errors_km(
    policy: TorchPolicy, windows: Windows, config: FeatureConfig, steps: int = MAX_HORIZON_H
) -> FloatArray:
    """``[S, steps]`` haversine errors of autoregressive forecasts; NaN where no truth exists."""
    h = ORIGIN + 1
    pred_lat, pred_lon = rollout(windows.lat[:, :h], windows.lon[:, :h], policy, config, steps)
    true_lat = windows.lat[:, h : h + steps]
    true_lon = windows.lon[:, h : h + steps]
    return haversine_km(pred_lat, pred_lon, true_lat, true_lon)


def one_step_errors_km(policy: TorchPolicy, windows: Windows, config: FeatureConfig) -> FloatArray:
    """``[S]`` haversine errors of the 1 h forecast from each window's true history."""
    h = ORIGIN + 1
    batch = build_features(windows.lat[:, :h], windows.lon[:, :h], config)
    move = decode_action(batch, policy(batch.maps), config)
    lat, lon = step_positions(windows.lat[:, ORIGIN], windows.lon[:, ORIGIN], move)
    return haversine_km(lat, lon, windows.lat[:, h], windows.lon[:, h])


def summarise_errors(errors_km: FloatArray) -> dict[str, list[float]]:
    """Per-horizon ``rmse_km``, ``mean_km``, ``median_km`` and ``n`` of ``[S, H]`` errors."""
    out: dict[str, list[float]] = {"rmse_km": [], "mean_km": [], "median_km": [], "n": []}
    for k in range(errors_km.shape[1]):
        e = errors_km[:, k]
        e = e[np.isfinite(e)]
        out["rmse_km"].append(float(np.sqrt(np.mean(e**2))) if e.size else float("nan"))
        out["mean_km"].append(float(np.mean(e)) if e.size else float("nan"))
        out["median_km"].append(float(np.median(e)) if e.size else float("nan"))
        out["n"].append(float(e.size))
    return out


def rollout_score_km(errors_km: FloatArray) -> float:
    """Validation score for early stopping: RMSE averaged over the horizons 1..H, km."""
    rmse = summarise_errors(errors_km)["rmse_km"]
    return float(np.nanmean(rmse))


#: With ``recent`` validation, the voyages are drawn from this many times as many of the most
#: recent ones (so seeds still draw different voyages).
RECENT_POOL: Final = 2.0


def split_validation(
    windows: Windows,
    fraction: float,
    seed: int,
    strata: npt.NDArray[np.str_] | None = None,
    recent: bool = False,
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Boolean masks ``(fit, validation)`` holding out ``fraction`` of the voyages (not windows).

    ``recent``: the same number of voyages as the plain draw, drawn only from the
    ``RECENT_POOL`` times as many most recent ones (by their last window's origin); never every
    voyage. On a split in time, validation then looks like the test's future rather than the
    whole training period (forward validation). Exclusive with ``strata``.

    ``strata``: ``[S]`` a label per window (its source file, say; a voyage has one). Then each
    stratum holds out whole voyages worth ``fraction`` of *its own windows*: its voyages in a
    random order, up to the one whose windows bring the count nearest the share, never all of
    them. Every stratum is then in the validation part in its share of the windows, whatever
    the lengths of the voyages drawn (a plain draw of 20 % of the voyages gave one ensemble
    member 5 % Virginia Beach windows and another 54 %, of a 42 % share:
    ``benchmarks/bench_validation_composition.py``).
    """
    rng = np.random.default_rng(seed)
    if recent:
        assert strata is None, "recent validation does not stratify"
        return _recent_validation(windows, fraction, rng)
    if strata is None:
        voyages = np.unique(windows.voyage_idx)
        n_val = max(1, round(fraction * voyages.size)) if voyages.size > 1 else 0
        held = rng.choice(voyages, size=n_val, replace=False) if n_val else np.array([], np.int64)
        val = np.isin(windows.voyage_idx, held)
        return ~val, val
    labels = np.asarray(strata)
    assert labels.shape == (len(windows),), f"one stratum per window, got {labels.shape}"
    held_parts = []
    for label in np.unique(labels):
        voyages, counts = np.unique(windows.voyage_idx[labels == label], return_counts=True)
        if voyages.size < 2:
            continue
        order = rng.permutation(voyages.size)
        target = fraction * counts.sum()
        cum = np.cumsum(counts[order])
        # Take the first k voyages of the order, k the count whose windows come nearest the share.
        k = int(np.argmin(np.abs(cum - target))) + 1
        held_parts.append(voyages[order[: min(k, voyages.size - 1)]])
    held = np.concatenate(held_parts) if held_parts else np.array([], np.int64)
    val = np.isin(windows.voyage_idx, held)
    return ~val, val


def _recent_validation(
    windows: Windows, fraction: float, rng: np.random.Generator
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """:func:`split_validation` with ``recent``."""
    voyages, inverse = np.unique(windows.voyage_idx, return_inverse=True)
    if voyages.size < 2:
        none = np.zeros(len(windows), bool)
        return ~none, none
    last = np.full(voyages.size, -np.inf)
    np.maximum.at(last, inverse, windows.t_s[:, ORIGIN])
    n_val = min(max(1, round(fraction * voyages.size)), voyages.size - 1)
    newest = np.argsort(-last, kind="stable")
    pool = newest[: max(n_val, round(RECENT_POOL * n_val))]
    held = voyages[rng.choice(pool, size=n_val, replace=False)]
    val = np.isin(windows.voyage_idx, held)
    return ~val, val


#: :func:`window_sources`' label of a window whose voyage the table does not list (an augmented
#: copy of a fit voyage: reversed or speed-warped, with an offset voyage index).
UNLISTED_SOURCE = "(augmented copies)"


def window_sources(windows: Windows, voyages: pl.DataFrame) -> npt.NDArray[np.str_]:
    """``[S]`` the source file of each window's voyage (``voyages``: ``voyage_idx``, ``source``),
    :data:`UNLISTED_SOURCE` where the voyage is not in the table."""
    index = voyages.get_column("voyage_idx").to_numpy()
    if index.size == 0:
        return np.full(len(windows), UNLISTED_SOURCE)
    order = np.argsort(index)
    sorted_index = index[order]
    source = voyages.get_column("source").to_numpy().astype(str)[order]
    pos = np.clip(np.searchsorted(sorted_index, windows.voyage_idx), 0, index.size - 1)
    found = sorted_index[pos] == windows.voyage_idx
    return np.asarray(np.where(found, source[pos], UNLISTED_SOURCE), dtype=str)
