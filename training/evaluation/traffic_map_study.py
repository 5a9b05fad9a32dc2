"""What the traffic map's channels buy, measured on the New York week split in time.

    python -m training.evaluation.traffic_map_study --data var/dataset \\
        --out reports/traffic-map-study [--seeds 0,1,2] [--epochs 40] [--split ny-time|voyage] \\
        [--state]

Split (``ny-time``, default): the NY file's points before 80 % of its time span train, the rest
test (the evaluation's ``time-NYHarbor`` cut); windows at every 15 min start offset, each wholly on
one side. ``voyage``: all three files with the dataset's own voyage-level split. Validation:
20 % of the training voyages, held out; every choice (patch span, early stopping) is made on them,
never on the test windows.

One small CNN, trained from scratch per arm and seed with the same optimiser, predicts the 1-4 h
displacement from the origin directly (per horizon a learnt blend of constant velocity and
stay-put plus a correction, in the vessel's motion frame; not an autoregressive rollout), from

* ``rasters``: the 10 hourly displacement rasters (16 x 16, the shipped features) only;
* ``rasters+map``: the same plus the 5 traffic-map channels of the patch around the origin;
  training and validation windows see out-of-fold maps (5 folds of voyages: never their own
  voyage), test windows the map of every training voyage;
* the same, with the map's channels zeroed for half of each batch's windows (map dropout), so the
  network learns what to do where there is no map; every map arm is also scored on the test
  windows with its map channels zeroed (a vessel outside coverage);
* ``rasters+map (leaky)``: the map of every training voyage for the training windows too, to show
  what a model fitted on its own traces learns.

The patch span (55.56 km = the rasters', or 20 km) is chosen on validation; the dropout and leaky
arms use the chosen one. ``--state`` gives every arm the gated model's evidence as well: the state
vector of :func:`service.core.state.state_vector` (current velocity, turn, straightness,
back-test errors) beside the rasters and dead reckoning from the current velocity as a second
prior (the leaky arms are skipped).

Reports RMSE (haversine km) at 1-4 h on validation and test for each arm (mean and spread over
seeds), with constant velocity and stay-put on the same windows, for all test windows and for those
whose origin lies in a mapped cell. Writes ``OUT.json`` and prints it.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl
import torch
from torch import nn

from service.core.ais import MAX_HORIZON_H
from service.core.features import FeatureConfig, build_features, from_frame, to_frame
from service.core.geodesy import from_local_km, haversine_km, to_local_km
from service.core.state import state_vector
from service.core.traffic_map import TrafficMap
from training.data.dataset import ORIGIN, Windows, load_dataset, make_windows, window_fine_tracks
from training.data.traffic import out_of_fold_maps
from training.evaluation.scoring import split_validation

NY = "NYHarbor_2020_12_first_week"
TIME_FRACTION = 0.8
OFFSETS_MIN = (0, 15, 30, 45)
FEATURES = FeatureConfig(grid_n=16, encoding="bilinear", frame="motion", prior="constant_velocity")
#: Output scale of the network's correction (km).
OUT_SCALE_KM = 10.0


@dataclass(frozen=True)
class Part:
    """Model inputs and truth of one set of windows."""

    windows: Windows
    maps: npt.NDArray[np.float32]
    """[S, 10, N, N] displacement rasters."""
    heading: npt.NDArray[np.float64]
    prior_km: npt.NDArray[np.float64]
    """[S, 2] last hourly move (right, forward)."""
    target_rf: npt.NDArray[np.float64]
    """[S, 4, 2] true displacement from the origin at 1-4 h (right, forward) km; NaN if none."""
    state: npt.NDArray[np.float32] | None = None
    """[S, 17] the gated model's state vector (:func:`service.core.state.state_vector`)."""
    dr_rf: npt.NDArray[np.float64] | None = None
    """[S, 4, 2] dead reckoning from the current velocity at 1-4 h (right, forward) km."""


def make_part(windows: Windows, points: pl.DataFrame | None = None) -> Part:
    """Inputs and truth; with ``points``, also the gated model's state and dead reckoning."""
    lat, lon = windows.lat, windows.lon
    fb = build_features(lat[:, : ORIGIN + 1], lon[:, : ORIGIN + 1], FEATURES)
    e, n = to_local_km(
        lat[:, ORIGIN, None], lon[:, ORIGIN, None], lat[:, ORIGIN + 1 :], lon[:, ORIGIN + 1 :]
    )
    target = to_frame(np.stack([e, n], axis=-1), fb.heading)
    if points is None:
        return Part(windows, fb.maps, fb.heading, fb.prior_km, target)
    fine_lat, fine_lon = window_fine_tracks(points, windows)
    st = state_vector(fine_lat, fine_lon, windows.sog_kn, windows.cog_deg, fb.heading)
    k = np.arange(1, MAX_HORIZON_H + 1, dtype=np.float64)[None, :, None]
    dr_rf = k * to_frame(st.dr_move_en_km, fb.heading)[:, None, :]
    state = np.ascontiguousarray(st.values, np.float32)
    return Part(windows, fb.maps, fb.heading, fb.prior_km, target, state, dr_rf)


def windows_of(points: pl.DataFrame) -> Windows:
    return Windows.concat([make_windows(points, offset_min=m) for m in OFFSETS_MIN])


class Net(nn.Module):
    """Small CNN: rasters (+ map channels) and the last move -> per horizon 1-4 h a softmax over
    the priors (constant velocity, optionally lane following) and stay-put, plus a correction
    (right, forward): ``move_k = sum_p w_kp * prior_kp + correction_k``."""

    def __init__(
        self, in_channels: int, grid_n: int, n_priors: int = 1, state_dim: int = 0
    ) -> None:
        super().__init__()
        self.n_priors = n_priors
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, 16, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            width = self.conv(torch.zeros(1, in_channels, grid_n, grid_n)).shape[1]
        extra = 2 * 4 * n_priors + state_dim
        self.head = nn.Sequential(
            nn.Linear(width + extra, 64), nn.ReLU(), nn.Linear(64, (n_priors + 1 + 2) * 4)
        )

    def forward(
        self, x: torch.Tensor, priors: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[B, 4, 2]`` displacement at 1-4 h (right, forward) km; priors ``[B, P, 4, 2]``."""
        b = x.shape[0]
        parts = [self.conv(x), priors.reshape(b, -1) / OUT_SCALE_KM]
        if state is not None:
            parts.append(state)
        z = self.head(torch.cat(parts, dim=1))
        z = z.view(b, 4, self.n_priors + 3)
        w = torch.softmax(z[..., : self.n_priors + 1], dim=-1)[..., : self.n_priors]  # [B, 4, P]
        blend = (w[..., None] * priors.permute(0, 2, 1, 3)).sum(dim=2)
        return blend + z[..., self.n_priors + 1 :] * OUT_SCALE_KM


def cv_rf(part: Part) -> npt.NDArray[np.float64]:
    """Constant velocity's 1-4 h displacement (right, forward)."""
    k = np.arange(1, MAX_HORIZON_H + 1, dtype=np.float64)
    out: npt.NDArray[np.float64] = k[None, :, None] * part.prior_km[:, None, :]
    return out


def errors_km(part: Part, pred_rf: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """[S, 4] haversine error of predicted displacements (NaN where no truth)."""
    w = part.windows
    en = from_frame(pred_rf, part.heading)
    lat0 = np.repeat(w.lat[:, ORIGIN, None], 4, axis=1)
    lon0 = np.repeat(w.lon[:, ORIGIN, None], 4, axis=1)
    plat, plon = from_local_km(lat0, lon0, en[..., 0], en[..., 1])
    err = haversine_km(plat, plon, w.lat[:, ORIGIN + 1 :], w.lon[:, ORIGIN + 1 :])
    return np.where(np.isfinite(w.lat[:, ORIGIN + 1 :]), err, np.nan)


def rmse(err: npt.NDArray[np.float64]) -> list[float]:
    return [float(np.sqrt(np.nanmean(err[:, k] ** 2))) for k in range(err.shape[1])]


def train_net(
    x_fit: npt.NDArray[np.float32],
    pri_fit: npt.NDArray[np.float32],
    fit: Part,
    x_val: npt.NDArray[np.float32],
    pri_val: npt.NDArray[np.float32],
    val: Part,
    *,
    seed: int,
    epochs: int,
    map_dropout: float = 0.0,
) -> tuple[Net, int]:
    """Train on ``fit``, keep the epoch with the best mean validation RMSE.

    ``map_dropout``: share of each batch's windows whose map channels (10 onward) are zeroed, so
    the network learns what to do where there is no map.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    state_dim = 0 if fit.state is None else fit.state.shape[1]
    net = Net(x_fit.shape[1], x_fit.shape[2], pri_fit.shape[1], state_dim)
    sf = None if fit.state is None else torch.from_numpy(fit.state)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    xf = torch.from_numpy(x_fit)
    pf = torch.from_numpy(pri_fit)
    resid = fit.target_rf
    mask = torch.from_numpy(np.isfinite(resid).astype(np.float32))
    tf = torch.from_numpy(np.nan_to_num(resid).astype(np.float32))
    best, best_state, best_epoch, since = np.inf, None, 0, 0
    for epoch in range(epochs):
        net.train()
        order = rng.permutation(len(fit.windows))
        for i in range(0, order.size, 256):
            b = torch.from_numpy(order[i : i + 256])
            xb = xf[b]
            if map_dropout > 0:
                drop = torch.from_numpy(rng.random(b.numel()) < map_dropout)
                xb = xb.clone()
                xb[drop, 10:] = 0.0
            out = net(xb, pf[b], None if sf is None else sf[b])
            loss = nn.functional.huber_loss(out, tf[b], reduction="none", delta=2.0) * mask[b]
            loss = loss.sum() / mask[b].sum().clamp(min=1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
        score = float(np.mean(rmse(errors_km(val, predict(net, x_val, pri_val, val.state)))))
        if score < best:
            best, best_epoch, since = score, epoch, 0
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            since += 1
            if since >= 6:
                break
    assert best_state is not None
    net.load_state_dict(best_state)
    return net, best_epoch


def predict(
    net: Net,
    x: npt.NDArray[np.float32],
    priors: npt.NDArray[np.float32],
    state: npt.NDArray[np.float32] | None = None,
) -> npt.NDArray[np.float64]:
    net.eval()
    with torch.no_grad():
        st = None if state is None else torch.from_numpy(state)
        out = net(torch.from_numpy(x), torch.from_numpy(priors), st)
    return out.numpy().astype(np.float64)


def stack_priors(*priors: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
    """``[S, P, 4, 2]`` float32 of ``[S, 4, 2]`` prior displacements."""
    return np.ascontiguousarray(np.stack(priors, axis=1).astype(np.float32))


def stack(part: Part, patches: npt.NDArray[np.float32] | None) -> npt.NDArray[np.float32]:
    if patches is None:
        return np.ascontiguousarray(part.maps)
    return np.ascontiguousarray(np.concatenate([part.maps, patches], axis=1))


def summary(values: list[list[float]]) -> dict[str, list[float]]:
    arr = np.asarray(values)
    return {"mean": arr.mean(axis=0).round(3).tolist(), "std": arr.std(axis=0).round(3).tolist()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--out", type=Path, default=Path("reports/traffic-map-study"))
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--spans", default="55.56,20")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--state",
        action="store_true",
        help="give every arm the gated model's state vector (service.core.state) and dead "
        "reckoning from the current velocity as a second prior; no leaky arms",
    )
    parser.add_argument(
        "--split",
        choices=("ny-time", "voyage"),
        default="ny-time",
        help="ny-time: the NY week split in time (default); voyage: every file, the dataset's "
        "own voyage-level split",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    seeds = [int(s) for s in args.seeds.split(",")]
    spans = [float(s) for s in args.spans.split(",")]
    started = time.perf_counter()

    points = load_dataset(args.data).points
    cut: int | None = None
    if args.split == "ny-time":
        points = points.filter(pl.col("source") == NY)
        t = points.get_column("t_s").to_numpy()
        cut = int(t.min() + TIME_FRACTION * (t.max() - t.min()))
        before = points.filter(pl.col("t_s") < cut).with_columns(pl.lit("train").alias("split"))
        after = points.filter(pl.col("t_s") >= cut).with_columns(pl.lit("test").alias("split"))
    else:
        before = points.filter(pl.col("split") == "train")
        after = points.filter(pl.col("split") == "test")
    train_w, test_w = windows_of(before), windows_of(after)
    fit_mask, val_mask = split_validation(train_w, 0.2, seed=0)
    use = (before, after) if args.state else (None, None)
    fit, val, test = (
        make_part(train_w.subset(fit_mask), use[0]),
        make_part(train_w.subset(val_mask), use[0]),
        make_part(test_w, use[1]),
    )

    def base(part: Part) -> list[npt.NDArray[np.float64]]:
        """The priors every arm blends: constant velocity, and dead reckoning with ``--state``."""
        return [cv_rf(part)] + ([] if part.dr_rf is None else [part.dr_rf])

    oof = out_of_fold_maps(before, n_folds=5, seed=0)
    full: TrafficMap = oof.full
    covered = full.covers(test.windows.lat[:, ORIGIN], test.windows.lon[:, ORIGIN])

    def patches(part: Part, how: str, span: float) -> npt.NDArray[np.float32]:
        w = part.windows
        lat, lon = w.lat[:, ORIGIN], w.lon[:, ORIGIN]
        if how == "oof":
            return oof.patch(w.voyage_idx, lat, lon, part.heading, span_km=span)
        return full.patch(lat, lon, part.heading, span_km=span)

    def lane_rf(part: Part, how: str) -> npt.NDArray[np.float64]:
        """Lane following's 1-4 h displacement (right, forward), own speed from the last hour."""
        w = part.windows
        lat, lon = w.lat[:, ORIGIN], w.lon[:, ORIGIN]
        vel_en = from_frame(part.prior_km, part.heading)  # km in the last hour = km/h
        moves = np.zeros((len(w), MAX_HORIZON_H, 2))
        fold = oof.fold_of(w.voyage_idx) if how == "oof" else np.full(len(w), -1)
        for k in np.unique(fold):
            rows = np.flatnonzero(fold == k)
            tmap = full if k < 0 else oof.maps[int(k)]
            moves[rows] = tmap.follow_lanes(lat[rows], lon[rows], vel_en[rows])
        out: npt.NDArray[np.float64] = to_frame(moves, part.heading)
        return out

    lane_val, lane_test = lane_rf(val, "oof"), lane_rf(test, "full")

    result: dict[str, Any] = {
        "command": f"python -m training.evaluation.traffic_map_study --data {args.data} "
        f"--out {args.out} --seeds {args.seeds} --epochs {args.epochs} --spans {args.spans} "
        f"--split {args.split}" + (" --state" if args.state else ""),
        "state": args.state,
        "split": args.split,
        "cut_s": cut,
        "windows": {"fit": len(fit.windows), "val": len(val.windows), "test": len(test.windows)},
        "test_origin_in_map": float(covered.mean()),
        "test_windows_outside_map": int((~covered).sum()),
        "test_voyages": int(np.unique(test.windows.voyage_idx).size),
        "map_cells": full.n_cells,
        "baselines": {},
        "arms": {},
    }
    for name, pv, pt in [
        ("constant_velocity", cv_rf(val), cv_rf(test)),
        ("stay_put", 0.0 * cv_rf(val), 0.0 * cv_rf(test)),
        ("lane_following", lane_val, lane_test),
    ] + (
        [("dead_reckoning_current_velocity", val.dr_rf, test.dr_rf)]
        if val.dr_rf is not None and test.dr_rf is not None
        else []
    ):
        result["baselines"][name] = {
            "val": rmse(errors_km(val, pv)),
            "test": rmse(errors_km(test, pt)),
            "test_in_map": rmse(errors_km(test, pt)[covered]),
        }

    def run_arm(
        name: str, how: str | None, span: float | None, drop: float = 0.0, lane: bool = False
    ) -> float:
        """Train and score one arm over the seeds; returns its mean validation RMSE."""
        if args.state:
            name = name.replace("rasters", "rasters+state", 1)
        if lane:
            lane_fit = lane_rf(fit, "oof" if how != "leaky" else "full")
            pf = stack_priors(*base(fit), lane_fit)
            pv = stack_priors(*base(val), lane_val if how != "leaky" else lane_rf(val, "full"))
            pt = stack_priors(*base(test), lane_test)
        else:
            pf, pv, pt = (
                stack_priors(*base(fit)),
                stack_priors(*base(val)),
                stack_priors(*base(test)),
            )
        runs: dict[str, list[list[float]]] = {"val": [], "test": [], "in": [], "out": [], "z": []}
        epochs_used = []
        for seed in seeds:
            if how is None or span is None:
                xf, xv, xt = stack(fit, None), stack(val, None), stack(test, None)
            else:
                assert span is not None
                fit_how = "oof" if how == "oof" else "full"
                xf = stack(fit, patches(fit, fit_how, span))
                xv = stack(val, patches(val, fit_how, span))
                xt = stack(test, patches(test, "full", span))
            net, best_epoch = train_net(
                xf, pf, fit, xv, pv, val, seed=seed, epochs=args.epochs, map_dropout=drop
            )
            epochs_used.append(best_epoch)
            runs["val"].append(rmse(errors_km(val, predict(net, xv, pv, val.state))))
            err = errors_km(test, predict(net, xt, pt, test.state))
            runs["test"].append(rmse(err))
            runs["in"].append(rmse(err[covered]))
            runs["out"].append(rmse(err[~covered]))
            if xt.shape[1] > 10:
                zeroed = xt.copy()
                zeroed[:, 10:] = 0.0
                runs["z"].append(rmse(errors_km(test, predict(net, zeroed, pt, test.state))))
        arm: dict[str, Any] = {
            "in_channels": xt.shape[1],
            "lane_prior": lane,
            "map_dropout": drop,
            "best_epochs": epochs_used,
            "val": summary(runs["val"]),
            "test": summary(runs["test"]),
            "test_in_map": summary(runs["in"]),
        }
        if (~covered).sum() >= 20:
            arm["test_outside_map"] = summary(runs["out"])
        if runs["z"]:
            arm["test_map_zeroed"] = summary(runs["z"])
        result["arms"][name] = arm
        print(name, json.dumps(arm), flush=True)
        return float(np.mean(arm["val"]["mean"]))

    run_arm("rasters", None, None)
    val_of_span = {span: run_arm(f"rasters+map span {span:g} km", "oof", span) for span in spans}
    best_span = min(val_of_span, key=val_of_span.__getitem__)
    result["chosen_span_km"] = best_span
    run_arm(f"rasters+map span {best_span:g} km, map dropout 0.5", "oof", best_span, drop=0.5)
    if not args.state:
        run_arm(f"rasters+map (leaky) span {best_span:g} km", "leaky", best_span)
    run_arm("rasters + lane-following prior", "oof", None, lane=True)
    if not args.state:
        run_arm("rasters + lane-following prior (leaky)", "leaky", None, lane=True)
    result["wall_s"] = round(time.perf_counter() - started, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
