"""Judged errors of the CNN-PPO against stay-put, split by what the vessel did in its last hour.

    python benchmarks/bench_moved_or_still.py --root var/rotev \\
        --rotations holdout-NYHarbor_2020_12_first_week --seeds 0,3,6 \\
        --out reports/evidence-gate/moved-or-still

Reads what ``python -m training.evaluation.cross_region --root ROOT`` wrote: each rotation's
``judged.pkl``, ``forecasts-stay-put.npz`` and ``forecasts/cnn-ppo-seed-S.npz`` (``--before``:
a second root with the same replay, e.g. the design a change is measured against). The forecasts
are split by the vessel's last hour: **moved** (its hourly history's last step is 1 km or more)
or **still** (under 1 km). For each class and horizon it writes the RMSE of the model and of
stay-put, and the class's share of the difference of the two mean squared errors over all the
rotation's forecasts (the part of the ratio to stay-put that class accounts for). Where a model
loses to stay-put, this says whether on the vessels that sat or on those under way.
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_forecast_changes import _judged, errors_km  # noqa: E402
from service.core.geodesy import haversine_km  # noqa: E402

#: A last hourly step of at least this many km is "moved".
MOVED_KM = 1.0


@functools.cache
def classes(root: Path, rotation: str) -> dict[str, Any]:
    """The moved / still masks of a rotation's judged forecasts and stay-put's errors (read
    once per root and rotation, for all its seeds)."""
    judged = _judged(root / rotation / "judged.pkl")
    s = judged.samples
    last = haversine_km(s.hist_lat[:, -2], s.hist_lon[:, -2], s.hist_lat[:, -1], s.hist_lon[:, -1])
    stay = errors_km(np.load(root / rotation / "forecasts-stay-put.npz"), s)
    return {"samples": s, "moved": last >= MOVED_KM, "stay": stay}


def split(root: Path, rotation: str, seed: int) -> dict[str, Any]:
    """One root, rotation and seed: per class the RMSE of model and stay-put by horizon."""
    c = classes(root, rotation)
    e = errors_km(np.load(root / rotation / f"forecasts/cnn-ppo-seed-{seed}.npz"), c["samples"])
    stay, n = c["stay"], len(e)
    out: dict[str, Any] = {"n": n}
    for name, mask in (("moved", c["moved"]), ("still", ~c["moved"])):
        out[name] = {
            "n": int(mask.sum()),
            "model_rmse_km": np.sqrt((e[mask] ** 2).mean(axis=0)).round(3).tolist(),
            "stay_put_rmse_km": np.sqrt((stay[mask] ** 2).mean(axis=0)).round(3).tolist(),
            "mse_difference_share_km2": ((e[mask] ** 2 - stay[mask] ** 2).sum(axis=0) / n)
            .round(3)
            .tolist(),
        }
    out["model_rmse_km"] = np.sqrt((e**2).mean(axis=0)).round(3).tolist()
    out["stay_put_rmse_km"] = np.sqrt((stay**2).mean(axis=0)).round(3).tolist()
    return out


def fmt(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--before", type=Path, default=None)
    parser.add_argument("--rotations", required=True)
    parser.add_argument("--seeds", default="0,3,6")
    parser.add_argument("--out", type=Path, required=True)
    ns = parser.parse_args(argv)
    roots = [("before", ns.before), ("after", ns.root)] if ns.before else [("model", ns.root)]
    rows: list[dict[str, Any]] = []
    for rotation in ns.rotations.split(","):
        for seed in (int(x) for x in ns.seeds.split(",")):
            for label, root in roots:
                rows.append(
                    {
                        "rotation": rotation,
                        "seed": seed,
                        "design": label,
                        "root": str(root),
                        **split(root, rotation, seed),
                    }
                )
    command = "python benchmarks/bench_moved_or_still.py " + shlex.join(argv or sys.argv[1:])
    lines = [
        "# Judged errors against stay-put, by what the vessel did in its last hour",
        "",
        f"`{command}`: **moved** = the last hourly step of the vessel's history is "
        f">= {MOVED_KM:g} km, **still** = under it. RMSE km at 1 / 2 / 3 / 4 h; *share* = the "
        "class's part of (model MSE - stay-put MSE) over all the rotation's forecasts, km² "
        "(the classes' shares add up to the whole difference).",
        "",
        "| rotation | seed | design | class | forecasts | model RMSE km | stay-put RMSE km "
        "| share km² |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        for name in ("moved", "still"):
            c = r[name]
            lines.append(
                f"| {r['rotation']} | {r['seed']} | {r['design']} | {name} | {c['n']} | "
                f"{fmt(c['model_rmse_km'])} | {fmt(c['stay_put_rmse_km'])} | "
                f"{fmt(c['mse_difference_share_km2'])} |"
            )
    text = "\n".join(lines) + "\n"
    ns.out.parent.mkdir(parents=True, exist_ok=True)
    ns.out.with_suffix(".md").write_text(text)
    ns.out.with_suffix(".json").write_text(json.dumps({"command": command, "rows": rows}, indent=1))
    print(text)


if __name__ == "__main__":
    main()
