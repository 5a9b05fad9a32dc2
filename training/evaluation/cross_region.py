"""Cross-region score of CNN-PPO: train on two tracktable files, test on every voyage of the third.

    python -m training.evaluation.cross_region --data var/dataset --runs var --out
    reports/cnn-ppo-cross-region
        [--train] [--threads 1]

With ``--train`` it first runs ``vts train --preset full --skip-ablations --holdout-source S``
into ``RUNS/run-cross-S`` for each source file S; it then reads those runs' ``train_log.json``
and writes the per-horizon test RMSE / mean of CNN-PPO, the supervised CNN, constant velocity and
stay-put, with CNN-PPO's margin over the best kinematic baseline, to ``OUT.json`` and ``OUT.md``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from training.commands.train import (
    add_override_arguments,
    apply_overrides,
    json_ready,
    make_preset,
    run_training,
)

METHODS = ("cnn_ppo", "supervised_cnn", "constant_velocity", "stay_put")


def summarise(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per held-out source: test summaries and CNN-PPO's RMSE relative to the best kinematic."""
    out: dict[str, Any] = {}
    for source, log in runs.items():
        test = log["test"]
        best_kin = [
            min(test["constant_velocity"]["rmse_km"][k], test["stay_put"]["rmse_km"][k])
            for k in range(4)
        ]
        out[source] = {
            "n_fit_windows": log["dataset"]["n_fit_windows"],
            "n_test_windows": log["dataset"]["n_test_windows"],
            "delta_km": log["delta_km"],
            "ppo_best_update": log["ppo"]["best_update"],
            "test": {m: test[m] for m in METHODS},
            "cnn_ppo_vs_best_kinematic_rmse": [
                test["cnn_ppo"]["rmse_km"][k] / best_kin[k] - 1.0 for k in range(4)
            ],
        }
    return out


def shrinkage_table(
    data: Path, run_dirs: dict[str, Path], scales: list[float], threads: int = 1
) -> dict[str, Any]:
    """Each rotation's trained actor re-scored on its held-out file with other shrinkages.

    ``run_dirs`` maps a held-out source to its run folder. Returns, per correction_scale, the
    per-source test RMSE and its ratio to the best kinematic baseline, and the worst case over
    sources and horizons (the selection criterion of NetworkConfig.correction_scale).
    """
    import torch

    from training.commands.train import _baseline_summaries, _load_windows
    from training.data.dataset import load_dataset
    from training.evaluation.scoring import TorchPolicy, horizon_errors_km, summarise_errors
    from training.model.networks import load_actor, with_correction_scale

    torch.set_num_threads(threads)
    ds = load_dataset(data)
    out: dict[str, Any] = {}
    for source, run_dir in run_dirs.items():
        log = json.loads((run_dir / "train_log.json").read_text())
        preset = make_preset(log["preset"])
        _, _, _, test = _load_windows(ds, preset, source)
        actor, _ = load_actor(run_dir / "actor.pt")
        base = _baseline_summaries(test)
        best = [
            min(base["constant_velocity"]["rmse_km"][k], base["stay_put"]["rmse_km"][k])
            for k in range(4)
        ]
        for lam in scales:
            policy = TorchPolicy(with_correction_scale(actor, lam))
            rmse = summarise_errors(horizon_errors_km(policy, test, preset.feature))["rmse_km"]
            row = out.setdefault(f"{lam:g}", {"sources": {}})
            row["sources"][source] = {
                "rmse_km": rmse,
                "vs_best_kinematic": [rmse[k] / best[k] - 1.0 for k in range(4)],
            }
    for row in out.values():
        row["worst_vs_best_kinematic"] = max(
            max(r["vs_best_kinematic"]) for r in row["sources"].values()
        )
    return out


def write_markdown(doc: dict[str, Any], path: Path) -> None:
    """The cross-region table as Markdown."""
    lines = [
        "# CNN-PPO cross-region: train on two tracktable files, test on the third",
        "",
        f"Command: `{doc['command']}`. Each rotation trains the supervised CNN and CNN-PPO of the "
        "full preset (no ablations) on every voyage of the other two files and tests on every "
        "voyage of the held-out file. Autoregressive haversine RMSE at 1 / 2 / 3 / 4 h, km; "
        "the last column is CNN-PPO's RMSE relative to the better of constant velocity and "
        "stay-put at each horizon (negative: CNN-PPO is better).",
        "",
        "| held-out file | test windows | CNN-PPO | supervised CNN | constant velocity | "
        "stay-put | CNN-PPO vs best kinematic |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for source, row in doc["rotations"].items():
        t = row["test"]

        def fmt(m: str, t: dict[str, Any] = t) -> str:
            return " / ".join(f"{x:.2f}" for x in t[m]["rmse_km"])

        rel = " / ".join(f"{100 * x:+.0f} %" for x in row["cnn_ppo_vs_best_kinematic_rmse"])
        lines.append(
            f"| {source} | {row['n_test_windows']} | {fmt('cnn_ppo')} | {fmt('supervised_cnn')} "
            f"| {fmt('constant_velocity')} | {fmt('stay_put')} | {rel} |"
        )
    if doc.get("shrinkage"):
        lines += [
            "",
            "Shrinkage of the learnt correction (NetworkConfig.correction_scale, applied after "
            "training) re-scored on each rotation's held-out file; CNN-PPO vs best kinematic "
            "at 1 / 2 / 3 / 4 h:",
            "",
            "| correction_scale | " + " | ".join(doc["rotations"]) + " | worst |",
            "| --- | " + " | ".join("---" for _ in doc["rotations"]) + " | --- |",
        ]
        for lam, row in doc["shrinkage"].items():
            cells = [
                " / ".join(f"{100 * x:+.0f}" for x in row["sources"][s]["vs_best_kinematic"])
                for s in doc["rotations"]
            ]
            worst = 100 * row["worst_vs_best_kinematic"]
            lines.append(f"| {lam} | " + " | ".join(cells) + f" | {worst:+.0f} % |")
    if doc.get("experiments"):
        lines += [
            "",
            "## What was tried (same three rotations, full preset, one seed each)",
            "",
            "| run | change | "
            + " | ".join(doc["rotations"])
            + " | worst | in-region validation score, km |",
            "| --- | --- | " + " | ".join("---" for _ in doc["rotations"]) + " | --- | --- |",
        ]
        for tag, ex in doc["experiments"].items():
            cells = [
                " / ".join(f"{100 * x:+.0f}" for x in ex["vs_best_kinematic"].get(s, []))
                for s in doc["rotations"]
            ]
            val = ex.get("in_region_val_score_km")
            val_txt = f"{val:.3f}" if isinstance(val, float) else "not run"
            lines.append(
                f"| {tag} | {ex['change']} | "
                + " | ".join(cells)
                + f" | {100 * ex['worst']:+.0f} % | {val_txt} |"
            )
    lines += ["", doc.get("conclusion", ""), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--runs", type=Path, default=Path("var"))
    parser.add_argument("--out", type=Path, default=Path("reports/cnn-ppo-cross-region"))
    parser.add_argument("--train", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--conclusion", default="")
    parser.add_argument(
        "--tag", default="", help="run folders RUNS/run-cross{TAG}-S (experiments side by side)"
    )
    parser.add_argument(
        "--shrink-grid",
        default="",
        help="comma-separated correction_scale values to re-score each rotation's actor with",
    )
    parser.add_argument(
        "--experiments",
        default="",
        help="JSON file of earlier experiments ({run: {change, vs_best_kinematic, worst, ...}})",
    )
    add_override_arguments(parser)
    args = parser.parse_args()
    preset = apply_overrides(make_preset("full"), args)
    import polars as pl

    sources = sorted(
        pl.read_parquet(args.data / "points.parquet", columns=["source"])
        .get_column("source")
        .unique()
        .to_list()
    )
    if args.train:
        for source in sources:
            run_training(
                args.data,
                args.runs / f"run-cross{args.tag}-{source}",
                preset,
                threads=args.threads,
                skip_ablations=True,
                holdout_source=source,
            )
    runs = {
        s: json.loads((args.runs / f"run-cross{args.tag}-{s}" / "train_log.json").read_text())
        for s in sources
    }
    doc = {
        "command": "python -m training.evaluation.cross_region --data var/dataset --runs var "
        "--train",
        "code_revision": {s: log.get("code_revision") for s, log in runs.items()},
        "rotations": summarise(runs),
        "conclusion": args.conclusion,
    }
    if args.experiments:
        doc["experiments"] = json.loads(Path(args.experiments).read_text())
    if args.shrink_grid:
        scales = [float(x) for x in args.shrink_grid.split(",")]
        dirs = {s: args.runs / f"run-cross{args.tag}-{s}" for s in sources}
        doc["shrinkage"] = shrinkage_table(args.data, dirs, scales, args.threads)
        for lam, row in doc["shrinkage"].items():
            print(f"correction_scale {lam}: worst {100 * row['worst_vs_best_kinematic']:+.1f} %")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(json_ready(doc), indent=1) + "\n")
    write_markdown(doc, args.out.with_suffix(".md"))
    print(args.out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
