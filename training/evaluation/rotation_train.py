"""``vts train`` / ``vts export`` for the rotations of :mod:`training.evaluation.cross_region`,
with an optional reduced training budget so that 4 rotations x 3 seeds plus ablations fit on a
shared 2-core machine.

    python -m training.evaluation.rotation_train train --data D --out R --seed S
        [--ablate NAME ...] [--budget full|reduced] [--threads 1] [--ensemble K]
        [--init MODEL.onnx] [--inputs preset|all]
    python -m training.evaluation.rotation_train export --run R --out M      (= vts export)
    python -m training.evaluation.rotation_train export --run R0 --run R1 --run R2 --out M

``--budget full`` is ``vts train --preset full`` itself. ``reduced`` keeps everything that
decides the model (inputs, architecture, priors, reward, stride, validation split) and cuts only
the optimisation budget (:data:`REDUCED`): fewer warm-start rounds and epochs, fewer PPO updates
and at most :data:`REDUCED_MAX_FIT_WINDOWS` fit windows. The cross-region report names the budget.
Pass it to the harness as ``--vts "python -m training.evaluation.rotation_train"``.

``--init MODEL.onnx`` fine-tunes an exported model as ``vts train --init`` does (the
retraining-on-one's-own-waters arm of the time split: the model of the rotation that held the
same file out, fine-tuned on the file's earlier part).

``--inputs all`` trains on every state input, ``preset`` (default) leaves out the full preset's
``UNUSED_INPUTS`` as ``vts train`` does: a rotation gets the input set chosen by the
leave-one-file-out validation nested inside it (:mod:`training.evaluation.input_selection`).

``--ensemble K`` (default 1: one model, as before) trains a seed ensemble as ``vts train
--ensemble K`` does (members seeds S..S+K-1 in ``R/member-<i>/`` on one validation split, each
with the budget's PPO updates, at most the full preset's ``member_ppo_updates``); ``export --run
R`` then writes the ensemble as one graph. Several ``--run`` folders of single runs (the harness's
``run-s0``, ``run-s1``, ``run-s2``) export as one ensemble too.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: What the reduced budget changes (everything else is the full preset).
REDUCED: dict[str, Any] = {
    "warm_start_rounds": 2,
    "warm_start_epochs_per_round": 3,
    "ppo_total_updates": 20,
    "max_fit_windows": 8000,
    "max_val_windows": 1000,
}
REDUCED_MAX_FIT_WINDOWS = REDUCED["max_fit_windows"]


def preset_for(budget: str, seed: int, inputs: str = "preset") -> Any:
    """The full preset, or the full preset with :data:`REDUCED`'s budget, with ``seed``; with
    ``inputs="all"`` its network reads every state input (no ``UNUSED_INPUTS``)."""
    from training.commands.train import make_preset, with_inputs

    preset = with_inputs(make_preset("full"), inputs)
    assert preset.gated is not None
    if budget == "reduced":
        assert preset.gated_supervised is not None, "the reduced budget is for the gated actor"
        preset = dataclasses.replace(
            preset,
            gated_supervised=dataclasses.replace(
                preset.gated_supervised,
                rounds=REDUCED["warm_start_rounds"],
                epochs_per_round=REDUCED["warm_start_epochs_per_round"],
            ),
            ppo=dataclasses.replace(preset.ppo, total_updates=REDUCED["ppo_total_updates"]),
            max_fit_windows=REDUCED["max_fit_windows"],
            max_val_windows=REDUCED["max_val_windows"],
            notes={**preset.notes, "budget": f"reduced for the rotations: {REDUCED}"},
        )
    else:
        assert budget == "full", f"unknown budget {budget!r}"
    return dataclasses.replace(preset, seed=seed)


def gated_overrides(config: Any, items: Sequence[str]) -> Any:
    """``config`` (a GatedConfig) with ``FIELD=VALUE`` items applied (numbers, and 0/1 or
    true/false for yes/no fields)."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"rotation_train: --gated {item!r}: not FIELD=VALUE of GatedConfig")
        current = getattr(config, name)
        if isinstance(current, bool):
            if value not in ("0", "1", "true", "false"):
                raise SystemExit(f"rotation_train: --gated {name} takes 0/1 or true/false")
            changes[name] = value in ("1", "true")
            continue
        if not isinstance(current, int | float):
            raise SystemExit(f"rotation_train: --gated {name} is not a number or yes/no field")
        changes[name] = type(current)(value)
    return dataclasses.replace(config, **changes)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "export":
        from service.cli import main as vts_main

        sys.argv = ["vts", *args]
        return int(vts_main() or 0)
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("command", choices=("train",))
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ablate", action="append", default=[])
    parser.add_argument("--budget", choices=("full", "reduced"), default="reduced")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--ensemble", type=int, default=1, metavar="K")
    parser.add_argument("--member-validation", choices=("own", "shared"), default="own")
    parser.add_argument("--member-val-fraction", type=float, default=None)
    parser.add_argument("--min-warm-epochs", type=int, default=None)
    parser.add_argument("--stratify-validation", action="store_true")
    parser.add_argument(
        "--recent-validation",
        action="store_true",
        help="validation voyages from the most recent training voyages (Preset.recent_validation)",
    )
    parser.add_argument("--balance-sources", action="store_true")
    parser.add_argument(
        "--weight-average",
        action="store_true",
        help="the warm start returns the mean of its epochs' weights past min_epochs "
        "(GatedSupervisedConfig.weight_average)",
    )
    parser.add_argument(
        "--worst-group-validation",
        action="store_true",
        help="early stopping on the worst source file's validation ratio (val_metric worst_ratio)",
    )
    parser.add_argument(
        "--gate-logit-centre",
        choices=("mean", "bias"),
        default=None,
        help="what the gate-logit penalty pulls towards (GatedSupervisedConfig.gate_logit_centre)",
    )
    parser.add_argument("--init", type=Path, default=None, metavar="MODEL.onnx")
    parser.add_argument(
        "--inputs",
        choices=("preset", "all"),
        default="preset",
        help="preset: the full preset's inputs (train.UNUSED_INPUTS not read); all: every input "
        "(a rotation whose nested input selection kept the full set)",
    )
    parser.add_argument("--thin-reports", type=float, default=None, metavar="SHARE")
    parser.add_argument("--reverse-voyages", action="store_true")
    parser.add_argument("--speed-warp", type=float, default=None, metavar="MAX_FACTOR")
    parser.add_argument("--speed-warp-replace", action="store_true")
    parser.add_argument("--speed-warp-slower", action="store_true")
    parser.add_argument(
        "--gated",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a GatedConfig field of the preset (a float or int), e.g. dropout=0.3",
    )
    ns = parser.parse_args(args)
    from training.commands.train import run_gated_ensemble, run_gated_training

    preset = preset_for(ns.budget, ns.seed, ns.inputs)
    if ns.min_warm_epochs is not None:
        assert preset.gated_supervised is not None
        warm = dataclasses.replace(preset.gated_supervised, min_epochs=ns.min_warm_epochs)
        preset = dataclasses.replace(preset, gated_supervised=warm)
    if ns.gated:
        preset = dataclasses.replace(preset, gated=gated_overrides(preset.gated, ns.gated))
    if ns.reverse_voyages:
        preset = dataclasses.replace(preset, reverse_voyages=True)
    if ns.stratify_validation:
        preset = dataclasses.replace(preset, stratify_validation=True)
    if ns.recent_validation:
        if ns.stratify_validation:
            raise SystemExit(
                "rotation_train: --recent-validation and --stratify-validation exclude each other"
            )
        preset = dataclasses.replace(preset, recent_validation=True)
    if ns.balance_sources:
        preset = dataclasses.replace(preset, balance_sources=True)
    if ns.gate_logit_centre is not None:
        assert preset.gated_supervised is not None
        warm = dataclasses.replace(preset.gated_supervised, gate_logit_centre=ns.gate_logit_centre)
        preset = dataclasses.replace(preset, gated_supervised=warm)
    if ns.weight_average:
        assert preset.gated_supervised is not None
        warm = dataclasses.replace(preset.gated_supervised, weight_average=True)
        preset = dataclasses.replace(preset, gated_supervised=warm)
    if ns.worst_group_validation:
        assert preset.gated_supervised is not None
        warm = dataclasses.replace(preset.gated_supervised, val_metric="worst_ratio")
        preset = dataclasses.replace(preset, gated_supervised=warm)
    if ns.speed_warp is not None:
        if ns.speed_warp != 0.0 and ns.speed_warp <= 1.0:
            raise SystemExit(
                f"rotation_train: --speed-warp must be 0 or above 1, got {ns.speed_warp}"
            )
        preset = dataclasses.replace(preset, speed_warp=ns.speed_warp)
    if ns.speed_warp_slower:
        preset = dataclasses.replace(preset, speed_warp_slower=True)
    if ns.speed_warp_replace:
        preset = dataclasses.replace(preset, speed_warp_replace=True)
    if ns.thin_reports is not None:
        preset = dataclasses.replace(preset, thin_reports=ns.thin_reports)
    if ns.member_val_fraction is not None:
        preset = dataclasses.replace(preset, member_val_fraction=ns.member_val_fraction)
    init = []
    if ns.init is not None:
        from training.model.ensemble import load_onnx_members

        init = load_onnx_members(ns.init)[0]
    if ns.ensemble > 1:
        run_gated_ensemble(
            ns.data,
            ns.out,
            preset,
            ns.ensemble,
            threads=ns.threads,
            ablate=ns.ablate,
            member_validation=ns.member_validation,
            init=init,
            init_from=ns.init,
        )
    else:
        run_gated_training(
            ns.data,
            ns.out,
            preset,
            threads=ns.threads,
            ablate=ns.ablate,
            init=init[0] if init else None,
            init_from=ns.init,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
