"""The evaluation's PNG figures (paper Figs. 6-10, the judged replay and the cross-region score).

Every figure is drawn from the evaluation document and the methods' forecasts; nothing here
computes a number the JSON does not hold, except the trajectory panels' local-km coordinates.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from service.core.geodesy import haversine_km, to_local_km
from training.evaluation.comparison import MethodRun, SampleSet

#: Methods drawn in the trajectory panels (when they have forecasts), with their colours.
TRAJECTORY_METHODS = ("CNN-PPO", "CNN (supervised)", "constant velocity", "Kalman CV", "stay-put")
#: Error quantiles of CNN-PPO's 4 h forecast at which the trajectory samples are taken.
TRAJECTORY_QUANTILES = (0.25, 0.5, 0.75, 0.9)


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: One colour per method across every figure (CNN-PPO alone in red).
COLOURS = {
    "CNN-PPO": "tab:red",
    "CNN (supervised)": "tab:purple",
    "BP": "tab:brown",
    "LSTM": "tab:pink",
    "GCN": "tab:olive",
    "Transformer": "tab:cyan",
    "Kalman CV": "tab:green",
    "polynomial": "gold",
    "grey GM(1,1)": "darkkhaki",
    "stay-put": "tab:gray",
    "constant velocity": "tab:blue",
    "dead reckoning": "black",
    "dead reckoning (current velocity)": "dimgray",
    "prior gate": "darkred",
    "service API (deployed)": "tab:orange",
}


def _style(name: str) -> dict[str, Any]:
    colour = COLOURS.get(name, "lightgray")
    if name == "CNN-PPO":
        return {"color": colour, "linewidth": 2.5, "marker": "o", "zorder": 5}
    dashed = name in ("stay-put", "constant velocity", "Kalman CV", "dead reckoning")
    return {"color": colour, "linewidth": 1.3, "marker": ".", "linestyle": "--" if dashed else "-"}


def horizon_figure(
    tables: Mapping[str, Sequence[Mapping[str, float]]], title: str, path: Path
) -> Path:
    """RMSE, mean and median distance (km) by horizon, one line per method."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), sharex=True)
    for ax, key, label in zip(
        axes, ("rmse_km", "mean_km", "median_km"), ("RMSE", "mean", "median"), strict=True
    ):
        for name, rows in tables.items():
            hours = [r["horizon_h"] for r in rows]
            ax.plot(hours, [r[key] for r in rows], label=name, **_style(name))
        ax.set_xlabel("horizon (h)")
        ax.set_ylabel(f"{label} distance error (km)")
        ax.set_xticks([1, 2, 3, 4])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)


def cost_figure(methods: Mapping[str, Mapping[str, Any]], path: Path) -> Path | None:
    """Training time (s) and single-forecast latency (ms) of the neural models (paper Fig. 8)."""
    names = [n for n, m in methods.items() if m["family"] == "neural"]
    if not names:
        return None
    fit = np.nan_to_num([float(methods[n]["fit_seconds"] or np.nan) for n in names])
    lat = np.nan_to_num([float(methods[n]["latency_ms"] or np.nan) for n in names])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    colours = ["tab:red" if n == "CNN-PPO" else "tab:blue" for n in names]
    axes[0].bar(names, fit, color=colours)
    axes[0].set_ylabel("training time (s, log scale)")
    if np.all(fit > 0):
        axes[0].set_yscale("log")
    axes[1].bar(names, lat, color=colours)
    axes[1].set_ylabel("one 4 h forecast, one vessel (ms, 1 thread)")
    for ax in axes:
        ax.tick_params(axis="x", rotation=30)
        ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def reward_figure(curve: Sequence[Mapping[str, Any]], path: Path) -> Path | None:
    """PPO mean reward and mean 1-step error per update (paper Fig. 6)."""
    if not curve:
        return None
    x_key = "env_steps" if "env_steps" in curve[0] else "update"
    x = [c.get(x_key) for c in curve]
    fig, ax = plt.subplots(figsize=(8, 4.2))
    reward = np.array([c.get("mean_reward") for c in curve], np.float64)
    ax.plot(x, reward, color="tab:red", alpha=0.35, label="mean reward per update")
    window = min(10, len(reward))
    smooth = np.convolve(reward, np.ones(window) / window, mode="valid")
    ax.plot(x[window - 1 :], smooth, color="tab:red", label=f"{window}-update moving mean")
    ax.set_xlabel(x_key.replace("_", " "))
    ax.set_ylabel("mean reward per step")
    ax.legend(loc="lower right", fontsize=8)
    if "mean_error_km" in curve[0]:
        ax2 = ax.twinx()
        ax2.plot(x, [c.get("mean_error_km") for c in curve], color="tab:blue", alpha=0.3)
        ax2.set_ylabel("mean error of the sampled actions (km)", color="tab:blue")
    ax.grid(alpha=0.3)
    ax.set_title("CNN-PPO training: reward curve")
    return _save(fig, path)


def kernel_figure(rows: Sequence[Mapping[str, Any]], path: Path) -> Path | None:
    """Validation (and test) 1 h error per conv-kernel pair (paper Fig. 9)."""
    if not rows:
        return None
    labels = [
        f"C1 {r.get('c1_kernel')}x{r.get('c1_kernel')}\nC2 {r.get('c2_kernel')}x"
        f"{r.get('c2_kernel')}"
        for r in rows
    ]
    val = [r.get("val_1h_mean_km") or np.nan for r in rows]
    fig, ax = plt.subplots(figsize=(8, 4.2))
    xs = np.arange(len(rows))
    ax.bar(xs - 0.2, val, 0.4, label="validation, mean 1 h error")
    test = [((r.get("test") or {}).get("rmse_km") or [np.nan])[0] for r in rows]
    if np.isfinite(test).any():
        ax.bar(xs + 0.2, test, 0.4, label="test, 1 h RMSE")
    ax.set_xticks(xs, labels)
    ax.set_ylabel("km")
    ax.legend(loc="lower right")
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Conv-kernel ablation (supervised stage)")
    return _save(fig, path)


def trajectory_figure(runs: Sequence[MethodRun], samples: SampleSet, path: Path) -> Path | None:
    """History, truth and forecasts 1-4 h of test samples at fixed error quantiles of CNN-PPO
    (paper Fig. 10); coordinates in km east/north of the origin."""
    by_name = {r.name: r for r in runs}
    model = by_name.get("CNN-PPO")
    if model is None or samples.name not in model.forecasts or len(samples) == 0:
        return None
    lat, lon = model.forecasts[samples.name]
    err4 = haversine_km(lat[:, -1], lon[:, -1], samples.true_lat[:, -1], samples.true_lon[:, -1])
    order = np.argsort(err4)
    picks = [int(order[min(len(order) - 1, int(q * len(order)))]) for q in TRAJECTORY_QUANTILES]
    fig, axes = plt.subplots(1, len(picks), figsize=(4.4 * len(picks), 4.6))
    for ax, i, q in zip(np.atleast_1d(axes), picks, TRAJECTORY_QUANTILES, strict=True):
        la0, lo0 = samples.hist_lat[i, -1], samples.hist_lon[i, -1]

        def local(la: Any, lo: Any, la0: float = la0, lo0: float = lo0) -> tuple[Any, Any]:
            return to_local_km(la0, lo0, la, lo)

        hx, hy = local(samples.hist_lat[i], samples.hist_lon[i])
        ax.plot(hx, hy, "-", color="k", alpha=0.35, label="history (10 h)")
        tx, ty = local(np.r_[la0, samples.true_lat[i]], np.r_[lo0, samples.true_lon[i]])
        ax.plot(tx, ty, "-o", color="k", label="truth 1-4 h")
        for name in TRAJECTORY_METHODS:
            run = by_name.get(name)
            if run is None or samples.name not in run.forecasts:
                continue
            pla, plo = run.forecasts[samples.name]
            px, py = local(np.r_[la0, pla[i]], np.r_[lo0, plo[i]])
            ax.plot(px, py, "--.", color=COLOURS[name], label=name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (km)")
        ax.set_ylabel("north (km)")
        ax.set_title(f"CNN-PPO 4 h error quantile {q:.2f}: {err4[i]:.1f} km", fontsize=9)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    return _save(fig, path)


def cross_region_figure(cross: Mapping[str, Any], path: Path) -> Path | None:
    """1 h and 4 h distance RMSE per held-out region and method."""
    rotations = [r for r in cross.get("rotations", []) if "table" in r]
    if not rotations:
        return None
    methods = list(rotations[0]["table"])
    fig, axes = plt.subplots(1, len(rotations), figsize=(5.5 * len(rotations), 4.6))
    for ax, rot in zip(np.atleast_1d(axes), rotations, strict=True):
        xs = np.arange(len(methods))
        for k, (h, off) in enumerate(((1, -0.2), (4, 0.2))):
            vals = [rot["table"].get(m, [{}] * 4)[h - 1].get("rmse_km", np.nan) for m in methods]
            ax.bar(xs + off, vals, 0.4, label=f"{h} h", color=("tab:blue", "tab:orange")[k])
        ax.set_xticks(xs, methods, rotation=60, ha="right", fontsize=8)
        ax.set_ylabel("distance RMSE (km)")
        ax.set_title(f"test on {rot['test_source']}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    np.atleast_1d(axes)[0].legend()
    return _save(fig, path)


def write_figures(
    doc: Mapping[str, Any],
    runs: Sequence[MethodRun],
    sets: Mapping[str, SampleSet],
    folder: Path,
) -> list[Path]:
    """Every figure the document has data for; returns their paths."""
    out: list[Path | None] = []
    tables = doc["tables"]
    if "test" in tables:
        out.append(
            horizon_figure(
                tables["test"],
                "Test voyages: autoregressive error by horizon (identical samples)",
                folder / "fig7_horizon_errors.png",
            )
        )
    if "replay" in tables:
        out.append(
            horizon_figure(
                tables["replay"],
                "Judged protocol: raw test-voyage reports replayed, error by horizon",
                folder / "replay_horizon_errors.png",
            )
        )
    out.append(cost_figure(doc["methods"], folder / "fig8_training_time_latency.png"))
    log = doc.get("train_log", {})
    out.append(reward_figure(log.get("reward_curve", []), folder / "fig6_reward_curve.png"))
    out.append(kernel_figure(log.get("kernel_ablation", []), folder / "fig9_kernel_ablation.png"))
    if "test" in sets:
        out.append(trajectory_figure(runs, sets["test"], folder / "fig10_trajectories.png"))
    if "cross_region" in doc:
        out.append(cross_region_figure(doc["cross_region"], folder / "cross_region.png"))
    return [p for p in out if p is not None]
