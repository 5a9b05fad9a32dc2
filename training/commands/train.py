"""``vts train``: the supervised CNN (delta, warm start), CNN-PPO, and the ablations.

    vts train --data var/dataset --out var/run [--preset smoke|full] [--threads 2] [--ensemble K]

Stages, each with a progress line (samples/s, loss or mean reward, time left):
1. training windows from the train split, sampled at the preset's start offsets within the hour
   (augmentation); held-out validation voyages (``val_fraction`` of the train voyages) for early
   stopping;
2. the supervised CNN (:mod:`training.model.supervised`); ``delta_km`` = its mean 1 h error on the
   training windows;
3. CNN-PPO (:mod:`training.model.ppo`) warm-started from it, over the MDP of
   :mod:`training.model.environment`; the actor with the best validation score is kept;
4. the conv-kernel ablation (paper Fig. 9, on the supervised stage = the warm start) and the
   go-past-the-paper ablations (shorter PPO runs of equal budget per arm).

Files in ``--out``: ``actor.pt`` (the CNN-PPO actor, :func:`training.model.networks.save_actor`),
``supervised_cnn.pt`` (the supervised CNN), ``train_log.json``.

``train_log.json`` keys (read by ``vts export`` and ``vts evaluate``):
- ``preset``, ``created_at``, ``code_revision``, ``threads``, ``holdout_source`` (None, or the
  source file held out as the cross-region test set by ``--holdout-source``);
- ``dataset``: ``root``, ``manifest_sha256`` (sha256 of manifest.json), ``offsets_min``,
  ``n_fit_windows``, ``n_val_windows``, ``n_fit_voyages``, ``n_val_voyages``;
- ``feature_config``, ``network_config``, ``supervised_config``, ``ppo_config``, ``env``
  (num_envs, reward, own_predictions, augment, max_steps, scale_delta_by_horizon,
  distance_reward_floor): the hyper-parameters;
- ``correction_scale``: the shrinkage applied to the saved actor's learnt correction (the
  ``cnn_ppo`` summaries below are of the shrunk actor, ``cnn_ppo_unshrunk`` of the trained one);
- ``delta_km``: the supervised CNN's mean 1 h haversine error on the fit windows, km;
- ``supervised``: ``train_time_s``, ``best_epoch``, ``val_1h_mean_km``, ``curve`` (per epoch);
- ``ppo``: ``train_time_s``, ``env_steps``, ``best_update``, ``best_val_score_km``,
  ``reward_curve`` (paper Fig. 6: per update ``update``, ``env_steps``, ``wall_s``,
  ``mean_reward``, ``mean_error_km``, losses, ``log_std``), ``validation`` (per evaluation
  ``update``, ``score_km``);
- ``training_time_s``: ``supervised_cnn``, ``cnn_ppo`` (PPO stage only), ``cnn_ppo_total``
  (warm start + PPO), ``kernel_ablation``, ``ablations``, ``seed_repeats``, ``total`` (the whole
  command), seconds;
- ``validation`` and ``test``: per model (``cnn_ppo``, ``supervised_cnn``, ``constant_velocity``,
  ``stay_put``) the autoregressive per-horizon ``rmse_km``, ``mean_km``, ``median_km``, ``n``
  (lists over 1..4 h) on the validation voyages and on the test split (test is reported, never used
  for any choice);
- ``kernel_ablation``: list of ``c1_kernel``, ``c2_kernel``, ``params``, ``train_time_s``,
  ``val_1h_mean_km``, ``val`` and ``test`` summaries (paper Fig. 9);
- ``ablations``: ``budget_updates`` (PPO updates per arm) and ``warm_start``, ``reward``,
  ``augmentation``, ``own_predictions``, ``kl_anchor``, each ``{"main": arm of the main run,
  "arms": {"arm name": {"config", "val", "test" (summaries), "score_km", "best_update",
  "train_time_s", "final_mean_reward", "reward_curve"}}}``; the augmentation arms also hold
  ``supervised_val`` and ``supervised_test`` (the CNN with and without augmentation);
- the ablation and seed-repeat arms are scored as trained (``correction_scale`` not applied);
- ``seed_repeats``: ``shipped_seed`` and ``runs`` (per extra PPO seed an arm as above): the
  run-to-run spread of the main configuration;
- ``checkpoints``: file names of the actors in the run folder.

Seed ensemble (``--ensemble K``, the full preset's default K = 3; K = 1 is the single model
above): K gated CNN-PPO members, seeds SEED..SEED+K-1 (each a full warm start + PPO with
``Preset.member_ppo_updates`` PPO updates), each in ``OUT/member-<i>/`` with its own
``actor.pt`` and ``train_log.json`` (as above). The validation voyages of SEED are held out by
every member: the ensemble is scored and its radius calibrated on them. Each member early-stops
on validation voyages of its own, ``val_fraction`` of the remaining training voyages drawn with
the member's seed (:func:`member_data`), and fits on the rest, so that one unlucky split steers
one member, not all (its log's ``split`` holds ``validation_seed`` = its own and
``ensemble_validation_seed``). ``OUT/train_log.json`` then holds the keys above that describe the
data and configuration (from the members, who share them), and:
- ``ensemble``: ``k``, ``seeds``, ``members`` (folder names), ``combine`` (what the sidecar says,
  :data:`training.model.ensemble.COMBINES`), ``validation_seed`` (the common split's),
  ``member_validation_seeds``;
- ``delta_km``: the members' mean (``delta_km_members``: each); ``network_params``: the sum
  (``network_params_per_member``); ``ppo``: ``best_update`` (per member), ``env_steps``,
  ``train_time_s``, and member 0's ``reward_curve`` and ``validation`` (``curves_of``);
  ``checkpoints``: ``members``; ``notes`` (the PPO cut, the shared split);
- ``validation`` and ``test``: ``cnn_ppo`` = the ensemble (median of the members' moves),
  ``members`` (each member's ``cnn_ppo`` summary on the same windows), the three priors,
  ``cnn_ppo_over_best_baseline`` and ``members_over_best_baseline``; ``test.shipped_generic``
  and ``retraining_vs_shipped_generic`` for the ensemble;
- ``training_time_s``: ``data``, ``supervised``, ``cnn_ppo``, ``cnn_ppo_total`` (sums over the
  members), ``members`` (each member's total), ``ensemble_scoring``, ``total``.
``vts export --run OUT`` exports the ensemble as one graph (:mod:`training.model.ensemble`).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt
import torch

from service.core.ais import HISTORY_STEPS, MAX_HORIZON_H
from service.core.features import FeatureConfig
from service.core.geodesy import haversine_km
from service.core.kinematics import constant_velocity
from service.core.model_card import sha256_file
from service.core.state import INPUT_NAMES, STATE_NAMES, STEP_NAMES, StateBatch
from training.data.dataset import MAX_FIT_WINDOWS
from training.evaluation.scoring import (
    TorchPolicy,
    horizon_errors_km,
    rollout_score_km,
    split_validation,
    summarise_errors,
    window_sources,
)
from training.model.environment import RewardKind, VoyageEnv
from training.model.gated import (
    GatedSupervisedConfig,
    GatedTorchPolicy,
    StateVoyageEnv,
    ValidationScore,
    gated_horizon_errors_km,
    prior_policy,
    train_supervised_gated,
    window_states,
)
from training.model.networks import (
    Actor,
    ActorCritic,
    GatedActor,
    GatedActorCritic,
    GatedConfig,
    NetworkConfig,
    count_parameters,
    save_actor,
    save_gated_actor,
    with_correction_scale,
)
from training.model.ppo import PPOConfig, PPOResult, train_ppo
from training.model.supervised import SupervisedConfig, SupervisedResult, train_supervised_cnn
from training.provenance import code_revision

if TYPE_CHECKING:
    import polars as pl

    from training.data.dataset import Dataset, Windows

ORIGIN = HISTORY_STEPS


@dataclass(frozen=True)
class Preset:
    """Everything one ``vts train`` run does."""

    name: str
    feature: FeatureConfig
    network: dict[str, Any]
    supervised: SupervisedConfig
    ppo: PPOConfig
    num_envs: int
    reward: RewardKind
    own_predictions: bool
    augment: bool
    offsets_min: tuple[int, ...]
    val_fraction: float
    max_val_windows: int
    """Validation windows scored for early stopping (a fixed random subset)."""
    max_fit_windows: int | None
    """Cap on training (fit) windows, drawn uniformly at random over the windows of every fit
    voyage before any state or raster is built (None: every window)."""
    kernels: tuple[tuple[int, int], ...]
    kernel_supervised: SupervisedConfig
    ablation_updates: int
    ablation_supervised: SupervisedConfig
    balance_sources: bool = False
    """Oversample the fit windows of each source file to the count of the largest one (so the
    harbour file, ~65 % of the windows, does not set the model alone)."""
    correction_scale: float = 1.0
    """Shrinkage lambda applied to the learnt correction of the saved CNN-PPO actor after
    training (NetworkConfig.correction_scale; chosen by the cross-region worst case)."""
    gated: GatedConfig | None = None
    """The gated actor (state vector and priors beside the rasters, :mod:`training.model.gated`);
    None: the rasters-only actor of the earlier design (``network``)."""
    gated_supervised: GatedSupervisedConfig | None = None
    """The gated actor's supervised warm start."""
    seed: int = 1
    repeat_seeds: tuple[int, ...] = ()
    """Extra PPO seeds of the main configuration (reported beside the shipped one, never picked)."""
    notes: dict[str, str] = field(default_factory=dict)
    max_test_windows: int | None = None
    """Cap on the test windows the training log scores (a random subset; None: every window)."""
    ensemble: int = 1
    """Members of ``vts train``'s seed ensemble by default (``--ensemble``; 1: one model)."""
    member_ppo_updates: int | None = None
    """PPO updates per member when the ensemble has more than one (None: ``ppo``'s own)."""
    member_val_fraction: float | None = None
    """Share of the fit voyages an ensemble member keeps for its own early stopping (None:
    ``val_fraction``)."""
    stratify_validation: bool = False
    """Draw the validation voyages (the common ones and each member's) per source file, each
    file's share of its own windows (:func:`training.evaluation.scoring.split_validation`'s
    ``strata``), instead of a share of all voyages. No change on a dataset of one file."""
    recent_validation: bool = False
    """Draw the validation voyages (the common ones and each member's) from the most recent
    training voyages (``split_validation``'s ``recent``): forward validation, meant for a split
    in time. Exclusive with ``stratify_validation``."""
    thin_reports: float = 0.0
    """Share of the fit windows whose fine track is thinned to 10- or 15-minute reports before
    the state is computed (:func:`training.model.gated.thin_fine_tracks`; 0: none)."""
    reverse_voyages: bool = False
    """Add the time-reversed copy of every fit voyage's windows to the fit windows
    (:func:`training.model.augment.reversed_points`; validation and test stay as recorded)."""
    speed_warp: float = 0.0
    """Above 1: add a copy of every fit voyage sailed at another speed along the same path, one
    factor per voyage log-uniform in ``[1 / speed_warp, speed_warp]``
    (:func:`training.model.augment.warped_points`; validation and test stay as recorded)."""
    speed_warp_slower: bool = False
    """With ``speed_warp``: factors in ``[1 / speed_warp, 1]`` only (the voyages slowed down)."""
    speed_warp_replace: bool = False
    """With ``speed_warp``: train on the warped copies instead of the recorded fit voyages (as
    many windows as before, so the same time), not on both."""
    max_fit_voyages: int | None = None
    """Gated preset: train on the windows of at most this many fit voyages, drawn at random
    after the validation voyages are carved out and before :attr:`max_fit_windows` (None: every
    fit voyage). Less data rather than fewer windows of the same data: a learning curve."""


#: The gated network of the full preset: the gate's evidence term on stay-put and the centroid,
#: a boost where their back-test in the vessel's window beat both moving priors'
#: (GatedConfig.evidence_gate / evidence_hold_only / evidence_boost_only).
EVIDENCE_W0: Final = 10.0
EVIDENCE_RECIPE: Final = GatedConfig(
    evidence_gate=EVIDENCE_W0, evidence_hold_only=True, evidence_boost_only=True
)


def make_preset(name: str) -> Preset:
    """The ``smoke`` (seconds, CI) or ``full`` (<= 20 min on 2 cores) preset."""
    # Chosen by reports/feature-study.md (validation voyages): N = 16 is as accurate as 32 and
    # about three times cheaper per ONNX call.
    feature = FeatureConfig(
        grid_n=16, encoding="bilinear", frame="motion", prior="constant_velocity"
    )
    gated_feature = dataclasses.replace(feature, prior="none")
    if name == "smoke":
        sup = SupervisedConfig(epochs=2, max_steps_per_epoch=3, batch_size=64, patience=2)
        return Preset(
            name="smoke",
            feature=gated_feature,
            gated=GatedConfig(
                c1_channels=4, c2_channels=8, hidden=16, state_hidden=16, fuse_hidden=16
            ),
            gated_supervised=GatedSupervisedConfig(
                rounds=1, epochs_per_round=1, batch_size=64, max_steps_per_epoch=3
            ),
            network={"c1_channels": 4, "c2_channels": 8, "hidden": 16},
            supervised=sup,
            ppo=PPOConfig(
                total_updates=2, num_steps=4, num_minibatches=2, update_epochs=1, eval_every=1
            ),
            num_envs=16,
            reward="distance",
            own_predictions=True,
            augment=True,
            offsets_min=(0, 30),
            val_fraction=0.2,
            max_val_windows=200,
            max_fit_windows=2000,
            max_test_windows=2000,
            kernels=((3, 2), (5, 3)),
            kernel_supervised=SupervisedConfig(epochs=1, max_steps_per_epoch=2, batch_size=64),
            ablation_updates=1,
            repeat_seeds=(2,),
            ablation_supervised=sup,
        )
    if name in ("full", "rasters-only"):
        sup = SupervisedConfig(epochs=25, patience=4, batch_size=256, learning_rate=1e-3)
        gated = name == "full"
        return Preset(
            name=name,
            # The gated actor (issue 8): every start offset at a 15-minute stride.
            feature=gated_feature if gated else feature,
            # The evidence term on the holding priors, as a boost only (issue 8; adopted on
            # 2026-12-24 at -2.48 % and -2.21 % mean RMSE over the rotations at seeds 0, 3, 6
            # and 1, 4, 7: reports/evidence-gate/README.md).
            gated=ablated(EVIDENCE_RECIPE, UNUSED_INPUTS) if gated else None,
            gated_supervised=GatedSupervisedConfig() if gated else None,
            # No source balancing. With an early design it helped US coastal held out (test
            # RMSE / best baseline 1.04 -> 0.85 at 1 h) and wrecked New York held out (1.43 /
            # 1.77 / 2.04 / 2.23: Virginia Beach's moving ships oversampled); with this design
            # it changes neither beyond the seed spread (+0.35 % over the rotations,
            # reports/balanced-sources-cross-region.md), so `--balance-sources` stays an option.
            balance_sources=False,
            # Straightness of the last 10 h sets how much of the constant-velocity prior is kept,
            # and the learnt correction is shrunk to 0 after training: both chosen by the worst
            # leave-one-region-out case (reports/cnn-ppo-cross-region.md), p = 8 over 2 and 4,
            # lambda = 0 over 0.25 / 0.5 / 1 (the correction learnt in two regions made the
            # third worse at every p tried).
            network={"prior_gate": True, "straightness_steps": 10, "straightness_power": 8.0},
            correction_scale=0.0,
            supervised=sup,
            ppo=PPOConfig(
                total_updates=100,
                num_steps=8,
                num_minibatches=4,
                update_epochs=2,
                learning_rate=3e-4,
                anchor_coef=0.5,
                critic_warmup_updates=5,
                eval_every=5,
            ),
            num_envs=128,
            reward="distance",
            own_predictions=True,
            augment=True,
            offsets_min=(0, 15, 30, 45) if gated else (0, 20, 40),
            val_fraction=0.2,
            max_val_windows=3000,
            # Bounded for retraining on a season (training.data.dataset.MAX_FIT_WINDOWS).
            max_fit_windows=MAX_FIT_WINDOWS if gated else None,
            max_test_windows=5000 if gated else None,
            kernels=((2, 2), (3, 2), (3, 3), (5, 3)),
            kernel_supervised=SupervisedConfig(epochs=6, patience=2, batch_size=256),
            ablation_updates=50,
            ablation_supervised=sup,
            repeat_seeds=(2, 3),
            # Issue 8: a seed ensemble of 3 gated CNN-PPO members (their mean move) against the
            # seed spread of one model; PPO cut from 100 to 20 updates per member (it changed the
            # single model's validation RMSE by < 0.5 %) so 3 members fit vts train's 20 min on 2
            # cores (one member with 30 updates: 410 s at load 5-6, warm start 222 s).
            ensemble=3 if gated else 1,
            member_ppo_updates=20 if gated else None,
        )
    raise ValueError(f"unknown preset {name!r}; use 'smoke', 'full' or 'rasters-only'")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vts train``."""
    parser.add_argument("--data", type=Path, default=Path("var/dataset"), help="prepared dataset")
    parser.add_argument("--out", type=Path, default=Path("var/run"), help="run folder to write")
    parser.add_argument("--preset", choices=("smoke", "full", "rasters-only"), default="full")
    parser.add_argument(
        "--split",
        choices=("voyage", "time"),
        default="voyage",
        help="voyage: the dataset's own train/test split column; time: test = the windows whose "
        "origin lies in the last 20 %% of the time span, train = those that end before it",
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of every stage (default 1)")
    parser.add_argument(
        "--ablate",
        action="append",
        default=[],
        metavar="INPUT",
        help="hold a state input (service.core.state.STATE_NAMES, a group: velocity, speeds, "
        "turn_rate, straightness, backtest) or 'rasters' at zero; repeatable",
    )
    parser.add_argument(
        "--inputs",
        choices=("preset", "all"),
        default="preset",
        help="preset: the preset's network leaves out UNUSED_INPUTS (chosen by "
        "leave-one-file-out validation; none in the full preset); all: every state input",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument(
        "--max-fit-windows",
        type=int,
        default=None,
        metavar="N",
        help="cap on training windows (random over all fit voyages; full preset "
        f"{MAX_FIT_WINDOWS}): the warm start's time grows with it",
    )
    parser.add_argument(
        "--max-fit-voyages",
        type=int,
        default=None,
        metavar="N",
        help="gated presets: train on the windows of at most N fit voyages drawn at random "
        "(default: all; a learning curve's less data, benchmarks/bench_learning_curve.py)",
    )
    parser.add_argument(
        "--max-test-windows",
        type=int,
        default=None,
        metavar="N",
        help="cap on the test windows scored in the training log (full preset 5000)",
    )
    parser.add_argument(
        "--ensemble",
        type=int,
        default=None,
        metavar="K",
        help="seed ensemble: K gated CNN-PPO members (seeds SEED..SEED+K-1) into OUT/member-<i>/, "
        "exported as one graph whose move is the members' median (default: the preset's; 1 = one "
        "model in OUT, as before)",
    )
    parser.add_argument(
        "--member-validation",
        choices=("own", "shared"),
        default="own",
        help="what an ensemble member early-stops on: validation voyages of its own carved out of "
        "the training voyages (default), or the common validation voyages (the ensembles before; "
        "each member then fits on every training voyage)",
    )
    parser.add_argument(
        "--init",
        type=Path,
        default=None,
        metavar="MODEL.onnx",
        help="fine-tune an exported model (e.g. the shipped models/cnn_ppo_actor.onnx) instead of "
        "training from scratch: member i starts from its member i, the starting weights stay a "
        "checkpoint early stopping may keep, and the log compares the result with that model",
    )
    parser.add_argument(
        "--skip-ablations", action="store_true", help="train the main model only (development)"
    )
    parser.add_argument(
        "--traffic-map",
        action="store_true",
        help="retraining on one's own waters: the regional traffic map of the training part as "
        "extra raster channels (out-of-fold maps, map dropout 0.5); vts export ships the map",
    )
    parser.add_argument(
        "--prior-gate",
        action="store_true",
        help="actor with the learnt constant-velocity / stay-put gate (NetworkConfig.prior_gate)",
    )
    parser.add_argument(
        "--holdout-source",
        default=None,
        help="cross-region: train on the other source files, test on every voyage of this one",
    )
    add_override_arguments(parser)


def add_override_arguments(parser: argparse.ArgumentParser) -> None:
    """Options that change a preset's prior, shrinkage and KL anchor (experiments)."""
    parser.add_argument(
        "--straightness-steps", type=int, default=None, help="NetworkConfig.straightness_steps"
    )
    parser.add_argument(
        "--straightness-power", type=float, default=None, help="NetworkConfig.straightness_power"
    )
    parser.add_argument(
        "--correction-scale",
        type=float,
        default=None,
        help="shrinkage of the learnt correction applied after training (Preset.correction_scale)",
    )
    parser.add_argument(
        "--anchor-coef", type=float, default=None, help="PPO's KL anchor to the supervised CNN"
    )
    parser.add_argument(
        "--no-prior-gate", action="store_true", help="actor without the learnt prior gate"
    )
    parser.add_argument(
        "--balance-sources", action="store_true", help="oversample fit windows per source file"
    )
    parser.add_argument(
        "--speed-warp",
        type=float,
        default=None,
        metavar="F",
        help="train on the fit voyages sailed at speeds 1/F..F (Preset.speed_warp; 0: off)",
    )
    parser.add_argument(
        "--warm-start-epochs",
        type=int,
        default=None,
        metavar="N",
        help="gated preset: passes over each warm-start round's samples "
        "(GatedSupervisedConfig.epochs_per_round; full preset 6), each round still stopping "
        "after its patience without a better validation score",
    )
    parser.add_argument(
        "--evidence-gate",
        type=float,
        default=None,
        metavar="W",
        help="gated preset: the gate's evidence term starts at W (GatedConfig.evidence_gate): "
        "stay-put's and the centroid's logits get w times how much better their back-test in the "
        "vessel's window was than the better moving prior's, w learnt per step; 0: off (the "
        "design before 2026-12-24). Default: 10 with the full preset, off with smoke "
        "(reports/evidence-gate/README.md)",
    )


def with_inputs(preset: Preset, inputs: str) -> Preset:
    """``preset`` whose network reads every state input (``inputs="all"``) or the preset's own
    (``"preset"``: without :data:`UNUSED_INPUTS`)."""
    if inputs == "preset" or preset.gated is None:
        return preset
    if inputs != "all":
        raise SystemExit(f"vts train: unknown --inputs {inputs!r}; use preset or all")
    return dataclasses.replace(preset, gated=dataclasses.replace(preset.gated, ablate_state=()))


def apply_overrides(preset: Preset, args: argparse.Namespace) -> Preset:
    """``preset`` with the options of :func:`add_override_arguments` that were given."""
    network = dict(preset.network)
    if getattr(args, "prior_gate", False):
        network["prior_gate"] = True
    if args.no_prior_gate:
        network["prior_gate"] = False
    if args.straightness_steps is not None:
        network["straightness_steps"] = args.straightness_steps
    if args.straightness_power is not None:
        network["straightness_power"] = args.straightness_power
    ppo = preset.ppo
    if args.anchor_coef is not None:
        ppo = dataclasses.replace(ppo, anchor_coef=args.anchor_coef)
    scale = preset.correction_scale if args.correction_scale is None else args.correction_scale
    balance = preset.balance_sources or args.balance_sources
    warp = preset.speed_warp if args.speed_warp is None else args.speed_warp
    if warp != 0.0 and warp <= 1.0:
        raise SystemExit(f"vts train: --speed-warp must be 0 (off) or above 1, got {warp}")
    gated = preset.gated
    evidence = getattr(args, "evidence_gate", None)
    if evidence is not None:
        if gated is None:
            raise SystemExit("vts train: --evidence-gate needs the gated preset (full or smoke)")
        if not (math.isfinite(evidence) and evidence >= 0.0):
            raise SystemExit(f"vts train: --evidence-gate must be 0 (off) or above, got {evidence}")
        if getattr(args, "init", None) is not None:
            raise SystemExit(
                "vts train: --evidence-gate with --init: a fine-tuned model keeps the network of "
                "the model it starts from"
            )
        gated = dataclasses.replace(
            gated,
            evidence_gate=float(evidence),
            # asked for with any preset, the term takes the full preset's form
            evidence_hold_only=EVIDENCE_RECIPE.evidence_hold_only,
            evidence_boost_only=EVIDENCE_RECIPE.evidence_boost_only,
        )
    warm = preset.gated_supervised
    epochs = getattr(args, "warm_start_epochs", None)
    if epochs is not None:
        if warm is None:
            raise SystemExit("vts train: --warm-start-epochs needs the gated preset")
        if epochs < 1:
            raise SystemExit(f"vts train: --warm-start-epochs must be 1 or more, got {epochs}")
        warm = dataclasses.replace(warm, epochs_per_round=epochs)
    return dataclasses.replace(
        preset,
        gated=gated,
        gated_supervised=warm,
        network=network,
        ppo=ppo,
        correction_scale=scale,
        balance_sources=balance,
        speed_warp=warp,
    )


def _log(message: str) -> None:
    stamp = dt.datetime.now(dt.UTC).strftime("%H:%M:%S")
    print(f"[{stamp}] {message}", flush=True)


def _baseline_summaries(windows: Windows) -> dict[str, Any]:
    """Stay-put and constant-velocity summaries on ``windows`` (reference numbers)."""
    h = ORIGIN + 1
    true_lat = windows.lat[:, h:]
    true_lon = windows.lon[:, h:]
    cv_lat, cv_lon = constant_velocity(windows.lat[:, :h], windows.lon[:, :h], MAX_HORIZON_H)
    sp_lat = np.repeat(windows.lat[:, ORIGIN : ORIGIN + 1], MAX_HORIZON_H, axis=1)
    sp_lon = np.repeat(windows.lon[:, ORIGIN : ORIGIN + 1], MAX_HORIZON_H, axis=1)
    return {
        "constant_velocity": summarise_errors(haversine_km(cv_lat, cv_lon, true_lat, true_lon)),
        "stay_put": summarise_errors(haversine_km(sp_lat, sp_lon, true_lat, true_lon)),
    }


@dataclass
class Context:
    """Data shared by the stages of one run."""

    preset: Preset
    fit: Windows
    fit_plain: Windows
    val: Windows
    test: Windows
    network: NetworkConfig


def _network(preset: Preset, **overrides: Any) -> NetworkConfig:
    kw = {**preset.network, **overrides}
    return NetworkConfig(
        in_channels=preset.feature.channels,
        grid_n=preset.feature.grid_n,
        span_km=preset.feature.span_km,
        **kw,
    )


def _score(actor: Actor, windows: Windows, config: FeatureConfig) -> dict[str, Any]:
    return summarise_errors(horizon_errors_km(TorchPolicy(actor), windows, config))


def _run_ppo(
    ctx: Context,
    warm: Actor | None,
    delta_km: float,
    *,
    updates: int,
    reward: RewardKind,
    own_predictions: bool,
    augment: bool,
    fit: Windows | None = None,
    label: str,
    seed: int | None = None,
    anchor_coef: float | None = None,
) -> PPOResult:
    preset = ctx.preset
    agent = ActorCritic(ctx.network)
    if warm is not None:
        agent.warm_start(warm)
    env = VoyageEnv(
        fit if fit is not None else ctx.fit,
        preset.feature,
        delta_km,
        num_envs=preset.num_envs,
        reward=reward,
        own_predictions=own_predictions,
        augment=augment,
        seed=preset.seed if seed is None else seed,
    )
    cfg = dataclasses.replace(
        preset.ppo,
        total_updates=updates,
        seed=preset.seed if seed is None else seed,
        # No warm start, no reference policy to stay near.
        anchor_coef=(preset.ppo.anchor_coef if anchor_coef is None else anchor_coef)
        if warm is not None
        else 0.0,
    )

    def score(actor: Actor) -> float:
        return rollout_score_km(horizon_errors_km(TorchPolicy(actor), ctx.val, preset.feature))

    return train_ppo(
        agent,
        env,
        cfg,
        score_fn=score,
        reference=warm if cfg.anchor_coef > 0 else None,
        log=lambda m: _log(f"[{label}] {m}"),
    )


def _arm(ctx: Context, result: PPOResult, config: dict[str, Any]) -> dict[str, Any]:
    val = _score(result.best_actor, ctx.val, ctx.preset.feature)
    test = _score(result.best_actor, ctx.test, ctx.preset.feature)
    return {
        "config": config,
        "val": val,
        "test": test,
        "score_km": result.best_score_km,
        "best_update": result.best_update,
        "train_time_s": result.train_time_s,
        "final_mean_reward": result.curve[-1]["mean_reward"] if result.curve else None,
        "reward_curve": [
            {"update": r["update"], "mean_reward": r["mean_reward"]} for r in result.curve
        ],
    }


def _load_windows(
    ds: Dataset, preset: Preset, holdout_source: str | None = None
) -> tuple[Windows, Windows, Windows, Windows]:
    """``(fit, fit without offsets, val, test)`` windows.

    With ``holdout_source`` (cross-region): every voyage of the other source files trains (both
    splits), and every voyage of that file is the test set.
    """
    import polars as pl

    from training.data.dataset import make_windows, windows_at_offsets

    if holdout_source is None:
        train_points = ds.points.filter(pl.col("split") == "train")
        plain, test = ds.train, ds.test
    else:
        sources = set(ds.points.get_column("source").unique().to_list())
        assert holdout_source in sources, f"unknown source {holdout_source!r}; have {sources}"
        train_points = ds.points.filter(pl.col("source") != holdout_source)
        plain = make_windows(train_points)
        test = make_windows(ds.points.filter(pl.col("source") == holdout_source))
    offsets = preset.offsets_min if preset.augment else (0,)
    train = windows_at_offsets(train_points, offsets) if len(offsets) > 1 else plain
    fit_mask, val_mask = split_validation(train, preset.val_fraction, preset.seed)
    fit = train.subset(fit_mask)
    # Validation: every window (all start offsets) of the held-out voyages.
    held = np.unique(train.voyage_idx[val_mask])
    val = train.subset(val_mask)
    fit_plain = plain.subset(~np.isin(plain.voyage_idx, held))
    rng = np.random.default_rng(preset.seed)
    if preset.balance_sources:
        fit = _balance_sources(fit, ds.voyages, rng)
    if len(val) > preset.max_val_windows:
        val = val.subset(np.sort(rng.choice(len(val), preset.max_val_windows, replace=False)))
    if preset.max_fit_windows is not None and len(fit) > preset.max_fit_windows:
        fit = fit.subset(np.sort(rng.choice(len(fit), preset.max_fit_windows, replace=False)))
        fit_plain = fit_plain.subset(
            np.sort(
                rng.choice(
                    len(fit_plain), min(len(fit_plain), preset.max_fit_windows), replace=False
                )
            )
        )
    return fit, fit_plain, val, test


def _balance_sources(windows: Windows, voyages: Any, rng: np.random.Generator) -> Windows:
    """``windows`` with each source file's windows oversampled (with replacement, on top of one
    copy of each) to the count of the largest source."""
    src = window_sources(windows, voyages)
    names, counts = np.unique(src, return_counts=True)
    target = int(counts.max())
    parts = []
    for name, count in zip(names, counts, strict=True):
        idx = np.flatnonzero(src == name)
        extra = rng.choice(idx, target - int(count), replace=True) if count < target else idx[:0]
        parts.append(np.concatenate([idx, extra]))
    return windows.subset(np.sort(np.concatenate(parts)).astype(np.int64))


def run_training(
    data: Path,
    out: Path,
    preset: Preset,
    *,
    threads: int,
    skip_ablations: bool = False,
    holdout_source: str | None = None,
) -> dict[str, Any]:
    """Run every stage of ``vts train``; returns (and writes) the training log."""
    from training.data.dataset import load_dataset

    t_start = time.perf_counter()
    torch.set_num_threads(threads)
    torch.manual_seed(preset.seed)
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(data)
    fit, fit_plain, val, test = _load_windows(ds, preset, holdout_source)
    network = _network(preset)
    ctx = Context(preset=preset, fit=fit, fit_plain=fit_plain, val=val, test=test, network=network)
    _log(
        f"windows: fit {len(fit)} (offsets {preset.offsets_min if preset.augment else (0,)}), "
        f"val {len(val)}, test {len(test)}; network {count_parameters(Actor(network)):,} params"
    )
    log: dict[str, Any] = {
        "preset": preset.name,
        "created_at": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        "code_revision": code_revision(),
        "threads": threads,
        "holdout_source": holdout_source,
        "dataset": {
            "root": str(data),
            "manifest_sha256": sha256_file(data / "manifest.json"),
            "offsets_min": list(preset.offsets_min if preset.augment else (0,)),
            "balance_sources": preset.balance_sources,
            "n_fit_windows": len(fit),
            "n_val_windows": len(val),
            "n_test_windows": len(test),
            "n_fit_voyages": int(np.unique(fit.voyage_idx).size),
            "n_val_voyages": int(np.unique(val.voyage_idx).size),
        },
        "feature_config": preset.feature.to_dict(),
        "network_config": network.to_dict(),
        "network_params": count_parameters(Actor(network)),
        "supervised_config": preset.supervised.to_dict(),
        "ppo_config": preset.ppo.to_dict(),
        "env": {
            "num_envs": preset.num_envs,
            "reward": preset.reward,
            "own_predictions": preset.own_predictions,
            "augment": preset.augment,
            "max_steps": MAX_HORIZON_H,
            "scale_delta_by_horizon": True,
            "distance_reward_floor": -300.0,
        },
        "checkpoints": {"actor": "actor.pt", "supervised": "supervised_cnn.pt"},
    }

    # ---- supervised CNN: delta and warm start
    sup: SupervisedResult = train_supervised_cnn(
        fit,
        preset.supervised,
        feature_config=preset.feature,
        network_config=network,
        val_windows=val,
        log=_log,
    )
    delta = sup.delta_km
    _log(
        f"supervised CNN: delta = {delta:.3f} km (mean 1 h error on the fit windows), "
        f"{sup.train_time_s:.0f} s"
    )
    log["delta_km"] = delta
    log["supervised"] = {
        "train_time_s": sup.train_time_s,
        "best_epoch": sup.best_epoch,
        "val_1h_mean_km": sup.val_error_km,
        "curve": sup.curve,
    }
    save_actor(
        out / "supervised_cnn.pt",
        sup.actor,
        {"feature_config": preset.feature.to_dict(), "delta_km": delta},
    )

    # ---- CNN-PPO
    def run_main_ppo(label: str, seed: int | None = None) -> PPOResult:
        """The main configuration's PPO run from the supervised warm start."""
        return _run_ppo(
            ctx,
            sup.actor,
            delta,
            updates=preset.ppo.total_updates,
            reward=preset.reward,
            own_predictions=preset.own_predictions,
            augment=preset.augment,
            label=label,
            seed=seed,
        )

    ppo = run_main_ppo("cnn-ppo")
    _log(
        f"CNN-PPO: best validation {ppo.best_score_km:.3f} km at update {ppo.best_update}, "
        f"{ppo.train_time_s:.0f} s"
    )
    trained = ppo.best_actor
    shipped = with_correction_scale(trained, preset.correction_scale)
    log["correction_scale"] = preset.correction_scale
    log["network_config"] = shipped.config.to_dict()  # the saved actor's, shrinkage included
    log["ppo"] = {
        "train_time_s": ppo.train_time_s,
        "env_steps": ppo.env_steps,
        "best_update": ppo.best_update,
        "best_val_score_km": ppo.best_score_km,
        "reward_curve": ppo.curve,
        "validation": ppo.validation,
    }
    save_actor(
        out / "actor.pt",
        shipped,
        {"feature_config": preset.feature.to_dict(), "delta_km": delta},
    )
    log["training_time_s"] = {
        "supervised_cnn": sup.train_time_s,
        "cnn_ppo": ppo.train_time_s,
        "cnn_ppo_total": sup.train_time_s + ppo.train_time_s,
    }
    log["validation"] = {
        "cnn_ppo": _score(shipped, val, preset.feature),
        "cnn_ppo_unshrunk": _score(trained, val, preset.feature),
        "supervised_cnn": _score(sup.actor, val, preset.feature),
        **_baseline_summaries(val),
    }
    log["test"] = {
        "cnn_ppo": _score(shipped, test, preset.feature),
        "cnn_ppo_unshrunk": _score(trained, test, preset.feature),
        "supervised_cnn": _score(sup.actor, test, preset.feature),
        **_baseline_summaries(test),
    }
    for split in ("validation", "test"):
        rows = {m: [round(x, 2) for x in s["rmse_km"]] for m, s in log[split].items()}
        _log(f"{split} RMSE km 1..4 h: {rows}")
    _write(out, log, t_start)

    if skip_ablations:
        return log

    # ---- conv-kernel ablation (paper Fig. 9) on the supervised stage
    t0 = time.perf_counter()
    kernels = []
    for c1, c2 in preset.kernels:
        net = _network(preset, c1_kernel=c1, c2_kernel=c2)
        res = train_supervised_cnn(
            fit,
            preset.kernel_supervised,
            feature_config=preset.feature,
            network_config=net,
            val_windows=val,
        )
        row = {
            "c1_kernel": c1,
            "c2_kernel": c2,
            "params": count_parameters(res.actor),
            "train_time_s": res.train_time_s,
            "val_1h_mean_km": res.val_error_km,
            "val": _score(res.actor, val, preset.feature),
            "test": _score(res.actor, test, preset.feature),
        }
        kernels.append(row)
        _log(
            f"kernel C1 {c1}x{c1} C2 {c2}x{c2}: val 1 h {res.val_error_km:.3f} km, "
            f"{res.train_time_s:.0f} s"
        )
    log["kernel_ablation"] = kernels
    log["training_time_s"]["kernel_ablation"] = time.perf_counter() - t0
    _write(out, log, t_start)

    # ---- go-past-the-paper ablations, equal PPO budget per arm
    t0 = time.perf_counter()
    n_up = preset.ablation_updates
    base_cfg = {
        "reward": preset.reward,
        "own_predictions": preset.own_predictions,
        "augment": preset.augment,
        "warm_start": True,
    }

    def arm(label: str, changes: dict[str, Any], **ppo: Any) -> dict[str, Any]:
        """One ablation arm: the main configuration with ``changes``, equal PPO budget."""
        settings = {**base_cfg, **changes}
        warm = ppo.pop("warm", sup.actor)
        result = _run_ppo(
            ctx,
            warm if settings["warm_start"] else None,
            delta,
            updates=n_up,
            reward=settings["reward"],
            own_predictions=settings["own_predictions"],
            augment=settings["augment"],
            label=f"ablation {label}",
            **ppo,
        )
        return _arm(ctx, result, settings)

    base = arm("main", {})
    other_reward: RewardKind = "binary" if preset.reward == "distance" else "distance"
    scratch = arm("scratch", {"warm_start": False})
    rew = arm(other_reward, {"reward": other_reward})
    teacher = arm("teacher", {"own_predictions": not preset.own_predictions})
    # Augmentation off: no reflections, no start offsets, for the CNN and for PPO.
    sup_plain = train_supervised_cnn(
        fit_plain,
        dataclasses.replace(preset.ablation_supervised, augment=False),
        feature_config=preset.feature,
        network_config=network,
        val_windows=val,
    )
    plain = arm("no-augment", {"augment": False}, warm=sup_plain.actor, fit=fit_plain)
    plain["supervised_val"] = _score(sup_plain.actor, val, preset.feature)
    plain["supervised_test"] = _score(sup_plain.actor, test, preset.feature)
    base_aug = dict(base)
    base_aug["supervised_val"] = log["validation"]["supervised_cnn"]
    base_aug["supervised_test"] = log["test"]["supervised_cnn"]
    anchor = arm("no-anchor", {"anchor_coef": 0.0}, anchor_coef=0.0)
    own_name = "own_predictions" if preset.own_predictions else "teacher_forcing"
    other_name = "teacher_forcing" if preset.own_predictions else "own_predictions"
    log["ablations"] = {
        "budget_updates": n_up,
        "warm_start": {"main": "warm", "arms": {"warm": base, "scratch": scratch}},
        "reward": {"main": preset.reward, "arms": {preset.reward: base, other_reward: rew}},
        "augmentation": {
            "main": "on" if preset.augment else "off",
            "arms": {"on": base_aug, "off": plain},
        },
        "own_predictions": {"main": own_name, "arms": {own_name: base, other_name: teacher}},
        "kl_anchor": {
            "main": f"anchor {preset.ppo.anchor_coef}",
            "arms": {f"anchor {preset.ppo.anchor_coef}": base, "anchor 0": anchor},
        },
    }
    for name, ab in log["ablations"].items():
        if isinstance(ab, dict):
            scores = {arm: round(a["score_km"], 3) for arm, a in ab["arms"].items()}
            _log(f"ablation {name}: validation score (km, mean RMSE 1-4 h) {scores}")
    log["training_time_s"]["ablations"] = time.perf_counter() - t0
    _write(out, log, t_start)

    # ---- the main configuration with other PPO seeds (same warm start): run-to-run spread
    t0 = time.perf_counter()
    repeats = {}
    for seed in preset.repeat_seeds:
        res = run_main_ppo(f"seed {seed}", seed=seed)
        repeats[str(seed)] = _arm(ctx, res, {"seed": seed})
    if repeats:
        log["seed_repeats"] = {
            "shipped_seed": preset.seed,
            "note": "same supervised warm start; the environment and PPO seeds differ",
            "runs": repeats,
        }
        log["training_time_s"]["seed_repeats"] = time.perf_counter() - t0
        _write(out, log, t_start)
    return log


def json_ready(value: Any) -> Any:
    """``value`` with NaN and infinities replaced by None (strict JSON)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _write(out: Path, log: dict[str, Any], t_start: float) -> None:
    log.setdefault("training_time_s", {})["total"] = time.perf_counter() - t_start
    text = json.dumps(json_ready(log), indent=1, allow_nan=False)
    (out / "train_log.json").write_text(text + "\n")


#: State inputs the full preset's network does not read (held at zero in training and in the
#: exported graph; the service still computes them, the graph's ``state`` input is unchanged).
#: None: by leave-one-file-out validation over the three tracktable files at three seeds
#: (reports/input-selection-seeds.md) no candidate removal pays (the turn rate +0.2 %, the speeds
#: +1.0 %, both +2.6 %, with the straightness +2.8 % mean RMSE). A one-seed selection had left
#: the turn rate out (reports/input-selection.md); three seeds showed that choice was noise.
UNUSED_INPUTS: tuple[str, ...] = ()

#: ``--ablate`` groups: one name for several state columns.
ABLATION_GROUPS: dict[str, tuple[str, ...]] = {
    "velocity": ("velocity_right", "velocity_forward"),
    "speeds": ("speed", "cv_speed", "velocity_cv_gap"),
    "turn_rate": ("turn_right",),
    "straightness": ("straightness_3h", "straightness_10h"),
    "backtest": tuple(n for n in STATE_NAMES if n.startswith("backtest_")),
    "step": STEP_NAMES,
}


def ablated(config: GatedConfig, names: Sequence[str]) -> GatedConfig:
    """``config`` with the named inputs held at zero (``rasters``, a state column or a group)."""
    columns: list[int] = list(config.ablate_state)
    rasters = config.ablate_rasters
    for name in names:
        if name == "rasters":
            rasters = True
            continue
        members = ABLATION_GROUPS.get(name, (name,))
        for member in members:
            if member not in INPUT_NAMES:
                raise SystemExit(
                    f"vts train: unknown --ablate {name!r}; use rasters, a group "
                    f"({', '.join(ABLATION_GROUPS)}) or one of {', '.join(INPUT_NAMES)}"
                )
            columns.append(INPUT_NAMES.index(member))
    return dataclasses.replace(
        config, ablate_state=tuple(sorted(set(columns))), ablate_rasters=rasters
    )


def _gated_windows(
    ds: Dataset, preset: Preset, holdout_source: str | None, split: str
) -> tuple[Windows, Windows, Windows, dict[str, Any]]:
    """``(fit, val, test, split description)`` of a gated run.

    ``split="voyage"``: the dataset's split column (or ``holdout_source``'s file as the test set),
    train windows at every start offset of the preset. ``split="time"``: every voyage's windows;
    test = origins in the last 20 % of the time span (1 h stride, as judged), train = windows
    that end before the cut. Validation voyages are carved out of the train windows either way.
    """
    from training.data.dataset import split_windows

    train, test, info = split_windows(ds, preset.offsets_min, split, holdout_source)
    strata = validation_strata(train, ds.voyages, preset)
    if strata is not None:
        info["stratified_validation"] = sorted(set(strata.tolist()))
    if preset.recent_validation:
        info["recent_validation"] = True
    fit_mask, val_mask = split_validation(
        train, preset.val_fraction, preset.seed, strata, recent=preset.recent_validation
    )
    fit, val = train.subset(fit_mask), train.subset(val_mask)
    rng = np.random.default_rng(preset.seed)
    if preset.balance_sources:
        fit = _balance_sources(fit, ds.voyages, rng)
    before = {"fit": len(fit), "val": len(val), "test": len(test)}
    if len(val) > preset.max_val_windows:
        val = val.subset(np.sort(rng.choice(len(val), preset.max_val_windows, replace=False)))
    fit_voyages = np.unique(fit.voyage_idx)
    if preset.max_fit_voyages is not None and fit_voyages.size > preset.max_fit_voyages:
        kept = rng.choice(fit_voyages, preset.max_fit_voyages, replace=False)
        fit = fit.subset(np.isin(fit.voyage_idx, kept))
    if preset.max_fit_windows is not None and len(fit) > preset.max_fit_windows:
        fit = fit.subset(np.sort(rng.choice(len(fit), preset.max_fit_windows, replace=False)))
    if preset.max_test_windows is not None and len(test) > preset.max_test_windows:
        test = test.subset(np.sort(rng.choice(len(test), preset.max_test_windows, replace=False)))
    info["caps"] = {
        "max_fit_voyages": preset.max_fit_voyages,
        "fit_voyages": {
            "before": int(fit_voyages.size),
            "after": int(np.unique(fit.voyage_idx).size),
        },
        "max_fit_windows": preset.max_fit_windows,
        "max_val_windows": preset.max_val_windows,
        "max_test_windows": preset.max_test_windows,
        "before": before,
        "after": {"fit": len(fit), "val": len(val), "test": len(test)},
    }
    return fit, val, test, info


def validation_strata(
    windows: Windows, voyages: pl.DataFrame, preset: Preset
) -> npt.NDArray[np.str_] | None:
    """The source file of each window where ``preset.stratify_validation`` and the windows come
    from more than one file (else None: a plain draw of the voyages)."""
    if not preset.stratify_validation:
        return None
    sources = window_sources(windows, voyages)
    return sources if np.unique(sources).size > 1 else None


def _gated_baselines(
    windows: Windows, states: StateBatch, feature: FeatureConfig
) -> dict[str, Any]:
    """Constant velocity, dead reckoning (current velocity) and stay-put through the same
    rollout as the model, from the same states."""
    names = ("constant_velocity", "dead_reckoning", "stay_put")
    return {
        name: summarise_errors(gated_horizon_errors_km(prior_policy(k), windows, states, feature))
        for k, name in enumerate(names)
    }


def _ratios(model: dict[str, Any], baselines: dict[str, Any]) -> list[float]:
    """Per horizon: the model's RMSE over the best of the three kinematic baselines'."""
    best = np.min([baselines[n]["rmse_km"] for n in baselines], axis=0)
    return [float(x) for x in np.asarray(model["rmse_km"]) / best]


#: The committed generic model: what a retraining is compared with unless it fine-tunes another.
SHIPPED_MODEL = Path(__file__).resolve().parents[2] / "models" / "cnn_ppo_actor.onnx"


def _shipped_generic(
    windows: Windows, states: StateBatch, feature: FeatureConfig, path: Path = SHIPPED_MODEL
) -> dict[str, Any] | None:
    """The generic model at ``path`` (default the committed one, ``models/``; ``vts train
    --init``'s model when given) on ``windows``, if it is a gated actor with the same features;
    None otherwise (what retraining is compared with)."""
    from service.core.model_card import sidecar_path
    from service.predictor import OnnxPolicy

    if not path.is_file() or not sidecar_path(path).is_file():
        return None
    try:
        policy = OnnxPolicy(path)
    except Exception as exc:  # a model the service cannot load says nothing about retraining
        _log(f"not compared with {path}: the service cannot load it ({exc})")
        return None
    if policy.state_input is None or policy.feature_config != feature:
        return None
    errs = gated_horizon_errors_km(policy.act, windows, states, feature)
    return {"version": policy.version, **summarise_errors(errs)}


@dataclass
class GatedData:
    """The windows and states of a gated run (shared by the members of an ensemble)."""

    ds: Dataset
    fit: Windows
    val: Windows
    test: Windows
    fit_s: StateBatch
    val_s: StateBatch
    test_s: StateBatch
    split_info: dict[str, Any]
    split_seed: int
    """The seed of the validation split and of the window subsets."""


def with_reversed_voyages(
    points: Any, fit: Windows, fit_s: StateBatch, preset: Preset
) -> tuple[Windows, StateBatch]:
    """``fit`` and its states followed by the windows and states of its voyages reversed in time
    (``Preset.reverse_voyages``)."""
    from training.model.augment import reversed_points

    return with_extra_voyages(reversed_points(points, fit.voyage_idx), fit, fit_s, preset)


def with_warped_voyages(
    points: Any, fit: Windows, fit_s: StateBatch, preset: Preset
) -> tuple[Windows, StateBatch]:
    """``fit`` and its states followed by the windows and states of its voyages sailed at another
    speed (``Preset.speed_warp``: one log-uniform factor per voyage, drawn with the seed); warped
    windows with an hourly move beyond 30 kn (what the service would reject) are left out."""
    from service.core.ais import MAX_STEP_KM
    from training.model.augment import warp_factors, warped_points

    voyages = np.unique(fit.voyage_idx)
    factors = warp_factors(
        voyages, preset.speed_warp, preset.seed, slower_only=preset.speed_warp_slower
    )
    extra = warped_points(points, voyages, factors)

    def plausible(w: Windows) -> npt.NDArray[np.bool_]:
        hop = haversine_km(w.lat[:, :-1], w.lon[:, :-1], w.lat[:, 1:], w.lon[:, 1:])
        ok: npt.NDArray[np.bool_] = ~np.any(np.nan_to_num(hop, nan=0.0) > MAX_STEP_KM, axis=1)
        return ok

    return with_extra_voyages(
        extra, fit, fit_s, preset, keep=plausible, replace=preset.speed_warp_replace
    )


def with_extra_voyages(
    extra_points: Any,
    fit: Windows,
    fit_s: StateBatch,
    preset: Preset,
    keep: Callable[[Windows], npt.NDArray[np.bool_]] | None = None,
    replace: bool = False,
) -> tuple[Windows, StateBatch]:
    """``fit`` and its states followed by the windows (``keep``: those it accepts) and states of
    the per-minute ``extra_points`` (augmented copies of fit voyages); ``replace``: the copies'
    windows instead of ``fit``, at most as many as ``fit`` holds (drawn with the seed), so the
    training costs what it did."""
    from training.data.dataset import Windows, windows_at_offsets
    from training.model.gated import window_states

    more = windows_at_offsets(extra_points, preset.offsets_min)
    if keep is not None and len(more):
        more = more.subset(keep(more))
    if len(more) == 0:
        return fit, fit_s
    if replace and len(more) > len(fit):
        pick = np.random.default_rng(preset.seed).choice(len(more), len(fit), replace=False)
        more = more.subset(np.sort(pick))
    more_s = window_states(extra_points, more, preset.feature)
    if replace:
        return more, more_s
    both = Windows.concat([fit, more])
    return both, StateBatch.concat([fit_s, more_s])


def prepare_gated_data(
    data: Path, preset: Preset, holdout_source: str | None, split: str
) -> GatedData:
    """Load ``data`` and build the fit / validation / test windows and states of ``preset``
    (validation voyages drawn with ``preset.seed``)."""
    from training.data.dataset import load_dataset

    ds = load_dataset(data)
    fit, val, test, split_info = _gated_windows(ds, preset, holdout_source, split)
    if len(fit) == 0 or len(val) == 0:
        raise SystemExit(
            f"vts train: {data} gives {len(fit)} training and {len(val)} validation windows "
            "(a window needs 10 h of track behind its origin and 1 h ahead; vts prepare keeps "
            "voyages of 12 h or more): prepare more or longer tracks"
        )
    thin = (np.random.default_rng(preset.seed + 7919), preset.thin_reports)
    fit_s = window_states(ds.points, fit, preset.feature, thin=thin)
    val_s, test_s = (window_states(ds.points, w, preset.feature) for w in (val, test))
    return GatedData(ds, fit, val, test, fit_s, val_s, test_s, split_info, preset.seed)


def run_gated_training(
    data: Path,
    out: Path,
    preset: Preset,
    *,
    threads: int,
    holdout_source: str | None = None,
    split: str = "voyage",
    ablate: Sequence[str] = (),
    traffic_map: bool = False,
    prepared: GatedData | None = None,
    compare_generic: bool = True,
    init: GatedActor | None = None,
    init_from: Path | None = None,
) -> dict[str, Any]:
    """``vts train`` for the gated actor: windows and states, the supervised warm start (delta),
    PPO fine-tuning with the paper's reward, scores on validation and test; writes
    ``actor.pt``, ``supervised.pt`` and ``train_log.json`` in ``out``. ``traffic_map``: the
    map's patches as extra raster channels (:mod:`training.data.traffic_windows`).
    ``prepared``: windows and states built already (an ensemble member: the ensemble's split,
    whatever ``preset.seed``); ``compare_generic``: score the committed model (``init_from``
    when given) on the test set. ``init``: the warm start fine-tunes this actor (a member of the
    graph ``init_from``, :func:`training.model.ensemble.load_onnx_members`) instead of a new one,
    with its network sizes."""
    assert preset.gated is not None and preset.gated_supervised is not None
    assert init is None or not (ablate or traffic_map), "a fine-tuned actor keeps its inputs"
    t_start = time.perf_counter()
    torch.set_num_threads(threads)
    torch.manual_seed(preset.seed)
    out.mkdir(parents=True, exist_ok=True)
    feature = preset.feature
    shared = prepared is not None
    if prepared is None:
        prepared = prepare_gated_data(data, preset, holdout_source, split)
    assert not (shared and traffic_map), "ensemble members take no traffic map"
    ds, split_info = prepared.ds, dict(prepared.split_info)
    fit, val, test = prepared.fit, prepared.val, prepared.test
    fit_s, val_s, test_s = prepared.fit_s, prepared.val_s, prepared.test_s
    if shared:
        split_info["validation_seed"] = prepared.split_seed
    if (preset.reverse_voyages or preset.speed_warp > 1.0) and traffic_map:
        _log("reversed and speed-warped voyages are not added with a traffic map (recorded only)")
    if preset.reverse_voyages and len(fit) and not traffic_map:
        fit, fit_s = with_reversed_voyages(ds.points, fit, fit_s, preset)
        split_info["reversed_fit_windows"] = len(fit) - len(prepared.fit)
    if preset.speed_warp > 1.0 and len(fit) and not traffic_map:
        before = len(fit)
        fit, fit_s = with_warped_voyages(ds.points, fit, fit_s, preset)
        split_info["warped_fit_windows"] = (
            len(fit) if preset.speed_warp_replace else len(fit) - before
        )
        split_info["speed_warp"] = {
            "max_factor": preset.speed_warp,
            "slower_only": preset.speed_warp_slower,
            "replace": preset.speed_warp_replace,
        }
    gated = ablated(preset.gated, ablate)
    gated = dataclasses.replace(
        gated, in_channels=feature.channels, grid_n=feature.grid_n, span_km=feature.span_km
    )
    if init is not None:
        gated = init.config
    sup_config = dataclasses.replace(preset.gated_supervised, seed=preset.seed)
    tm = None
    if traffic_map:
        from training.data.traffic_windows import MIRROR_NEGATE, build_run_maps

        tm = build_run_maps(
            ds.points,
            (fit.voyage_idx, val.voyage_idx, test.voyage_idx),
            out,
            grid_n=feature.grid_n,
            span_km=feature.span_km,
            split=split,
            holdout_source=holdout_source,
            cut_s=split_info.get("cut_s"),
            seed=preset.seed,
        )
        negate = tuple(gated.in_channels + c for c in MIRROR_NEGATE)
        gated = dataclasses.replace(gated, in_channels=gated.in_channels + len(tm.info["channels"]))
        sup_config = dataclasses.replace(sup_config, mirror_negate_channels=negate)
        _log(f"traffic map: {tm.info['cells']} cells, channels {tm.info['channels']}")
    _log(
        f"windows: fit {len(fit)} (offsets {preset.offsets_min}), val {len(val)}, test "
        f"{len(test)}; split {split_info}; ablate {list(ablate) or 'none'}"
    )
    log: dict[str, Any] = {
        "preset": preset.name,
        "model": "gated",
        "created_at": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        "code_revision": code_revision(),
        "threads": threads,
        "seed": preset.seed,
        "holdout_source": holdout_source,
        "split": split_info,
        "ablate": list(ablate),
        "unused_inputs": [INPUT_NAMES[c] for c in gated.ablate_state],
        "dataset": {
            "root": str(data),
            "manifest_sha256": sha256_file(data / "manifest.json"),
            "offsets_min": list(preset.offsets_min),
            "n_fit_windows": len(fit),
            "n_val_windows": len(val),
            "n_test_windows": len(test),
            "n_fit_voyages": int(np.unique(fit.voyage_idx).size),
            "n_val_voyages": int(np.unique(val.voyage_idx).size),
            "n_test_voyages": int(np.unique(test.voyage_idx).size),
            "velocity_from_sog_fraction": {
                "fit": float(fit_s.from_sog.mean()) if len(fit) else None,
                "test": float(test_s.from_sog.mean()) if len(test) else None,
            },
        },
        "feature_config": feature.to_dict(),
        "gated_config": gated.to_dict(),
        "state_names": list(INPUT_NAMES),
        "network_params": count_parameters(GatedActor(gated)),
        "supervised_config": preset.gated_supervised.to_dict(),
        "ppo_config": preset.ppo.to_dict(),
        "init_from": None if init_from is None else str(init_from),
        "env": {
            "num_envs": preset.num_envs,
            "reward": preset.reward,
            "own_predictions": True,
            "augment": False,
            "max_steps": MAX_HORIZON_H,
            "scale_delta_by_horizon": True,
        },
        "checkpoints": {"actor": "actor.pt", "supervised": "supervised.pt"},
    }
    if tm is not None:
        log["traffic_map"] = tm.info

    # ---- supervised warm start: delta
    val_groups = window_sources(val, ds.voyages) if sup_config.val_metric == "worst_ratio" else None
    if val_groups is not None and np.unique(val_groups).size < 2:
        val_groups = None  # one file: the warm start's ratio over all, PPO's RMSE as usual
    if val_groups is not None:
        log["validation_groups"] = {g: int((val_groups == g).sum()) for g in np.unique(val_groups)}
    sup = train_supervised_gated(
        fit,
        fit_s,
        sup_config,
        gated=gated,
        feature_config=feature,
        val=val,
        val_states=val_s,
        log=_log,
        fit_patches=None if tm is None else tm.fit,
        val_patches=None if tm is None else tm.val,
        init=init,
        val_groups=val_groups,
    )
    delta = sup.delta_km
    _log(
        f"warm start: delta = {delta:.3f} km, val {sup.val_score_km:.3f} km, "
        f"{sup.train_time_s:.0f} s"
    )
    save_gated_actor(out / "supervised.pt", sup.actor, {"feature_config": feature.to_dict()})
    log["delta_km"] = delta
    log["supervised"] = {
        "train_time_s": sup.train_time_s,
        "val_score_km": sup.val_score_km,
        "curve": sup.curve,
    }

    # ---- PPO fine-tuning (the paper's reward at delta, own predictions fed back)
    agent = GatedActorCritic(gated)
    agent.warm_start(sup.actor)
    env = StateVoyageEnv(
        fit,
        fit_s,
        feature,
        delta,
        num_envs=preset.num_envs,
        reward=preset.reward,
        own_predictions=True,
        seed=preset.seed,
        map_patches=None if tm is None else tm.fit,
        map_channels=0 if tm is None else len(tm.info["channels"]),
    )
    cfg = dataclasses.replace(preset.ppo, seed=preset.seed)

    # PPO's checkpoints are scored by RMSE (km), unless the warm start's metric is the worst
    # group's ratio, which then picks them too.
    ppo_score = ValidationScore(
        "worst_ratio" if val_groups is not None else "rmse",
        val,
        val_s,
        feature,
        None if tm is None else tm.val,
        val_groups,
    )

    def score(actor: Any) -> float:
        return ppo_score(GatedTorchPolicy(actor))

    ppo = train_ppo(
        agent,  # type: ignore[arg-type]
        env,
        cfg,
        score_fn=score,
        reference=sup.actor if cfg.anchor_coef > 0 else None,  # type: ignore[arg-type]
        log=lambda m: _log(f"[cnn-ppo] {m}"),
    )
    actor = ppo.best_actor
    assert isinstance(actor, GatedActor)
    actor.eval()
    _log(
        f"CNN-PPO: best validation {ppo.best_score_km:.3f} km at update {ppo.best_update} "
        f"(0 = the warm start), {ppo.train_time_s:.0f} s"
    )
    save_gated_actor(
        out / "actor.pt", actor, {"feature_config": feature.to_dict(), "delta_km": delta}
    )
    log["ppo"] = {
        "train_time_s": ppo.train_time_s,
        "env_steps": ppo.env_steps,
        "best_update": ppo.best_update,
        "best_val_score_km": ppo.best_score_km,
        "reward_curve": ppo.curve,
        "validation": ppo.validation,
    }
    if init is not None:
        # neither the warm start nor PPO found better weights on validation than the start's
        log["kept_init"] = bool(
            sup.val_score_km == sup.curve[0]["val_score_km"] and ppo.best_update == 0
        )
        moved = "kept" if log["kept_init"] else "moved off"
        _log(f"fine-tuning: {moved} the starting weights on validation")
    log["training_time_s"] = {
        "supervised": sup.train_time_s,
        "cnn_ppo": ppo.train_time_s,
        "cnn_ppo_total": sup.train_time_s + ppo.train_time_s,
    }
    for name, windows, states in (("validation", val, val_s), ("test", test, test_s)):
        mp = None if tm is None else (tm.val if name == "validation" else tm.test)
        block = {
            "cnn_ppo": summarise_errors(
                gated_horizon_errors_km(
                    GatedTorchPolicy(actor), windows, states, feature, MAX_HORIZON_H, mp
                )
            ),
            "supervised": summarise_errors(
                gated_horizon_errors_km(
                    GatedTorchPolicy(sup.actor), windows, states, feature, MAX_HORIZON_H, mp
                )
            ),
            **_gated_baselines(windows, states, feature),
        }
        base = {k: block[k] for k in ("constant_velocity", "dead_reckoning", "stay_put")}
        block["cnn_ppo_over_best_baseline"] = _ratios(block["cnn_ppo"], base)
        if tm is not None and name == "test":  # every vessel outside the map's coverage
            block["cnn_ppo_map_zeroed"] = summarise_errors(
                gated_horizon_errors_km(
                    GatedTorchPolicy(actor), windows, states, feature, MAX_HORIZON_H, tm.test_zeroed
                )
            )
        log[name] = block
        rows = {
            m: [round(x, 2) for x in v["rmse_km"]] for m, v in block.items() if isinstance(v, dict)
        }
        _log(
            f"{name} RMSE km 1..4 h: {rows}; CNN-PPO / best baseline "
            f"{[round(r, 3) for r in block['cnn_ppo_over_best_baseline']]}"
        )
    if preset.notes:
        log["notes"] = dict(preset.notes)
    generic = (
        _shipped_generic(test, test_s, feature, init_from or SHIPPED_MODEL)
        if compare_generic
        else None
    )
    if generic is not None:
        base = {k: log["test"][k] for k in ("constant_velocity", "dead_reckoning", "stay_put")}
        generic["over_best_baseline"] = _ratios(generic, base)
        log["test"]["shipped_generic"] = generic
        gain = np.asarray(log["test"]["cnn_ppo"]["rmse_km"]) / np.asarray(generic["rmse_km"])
        log["retraining_vs_shipped_generic"] = [float(x) for x in gain]
        _log(
            f"retrained / shipped generic model ({generic['version']}) test RMSE 1..4 h: "
            f"{[round(float(x), 3) for x in gain]}"
        )
    _write(out, log, t_start)
    return log


def member_preset(preset: Preset, index: int, k: int) -> Preset:
    """Member ``index`` of a ``k``-member ensemble: seed ``preset.seed + index``, and PPO cut to
    ``preset.member_ppo_updates`` when ``k > 1`` (never raised above the preset's own)."""
    ppo = preset.ppo
    if k > 1 and preset.member_ppo_updates is not None:
        updates = min(ppo.total_updates, preset.member_ppo_updates)
        ppo = dataclasses.replace(ppo, total_updates=updates)
    return dataclasses.replace(preset, seed=preset.seed + index, ppo=ppo)


def member_data(prepared: GatedData, preset: Preset, seed: int) -> GatedData:
    """An ensemble member's own data: early-stopping voyages (``preset.member_val_fraction``,
    else ``preset.val_fraction``, of the voyages of ``prepared.fit``, drawn with ``seed``, at
    most ``preset.max_val_windows`` windows) and the rest of ``prepared.fit`` to fit on; the
    test windows and the split description are ``prepared``'s. ``prepared.val`` (the common
    split) stays unseen."""
    fraction = preset.member_val_fraction or preset.val_fraction
    strata = validation_strata(prepared.fit, prepared.ds.voyages, preset)
    fit_mask, val_mask = split_validation(
        prepared.fit, fraction, seed, strata, recent=preset.recent_validation
    )
    fit_idx, val_idx = np.flatnonzero(fit_mask), np.flatnonzero(val_mask)
    if val_idx.size > preset.max_val_windows:
        rng = np.random.default_rng(seed)
        val_idx = np.sort(rng.choice(val_idx, preset.max_val_windows, replace=False))
    info = {
        **prepared.split_info,
        "ensemble_validation_seed": prepared.split_seed,
        "member_validation": {
            "seed": seed,
            "fraction": fraction,
            "n_fit_windows": int(fit_idx.size),
            "n_val_windows": int(val_idx.size),
            "n_val_voyages": int(np.unique(prepared.fit.voyage_idx[val_idx]).size),
            "stratified": strata is not None,
        },
    }
    return GatedData(
        prepared.ds,
        prepared.fit.subset(fit_idx),
        prepared.fit.subset(val_idx),
        prepared.test,
        prepared.fit_s.subset(fit_idx),
        prepared.fit_s.subset(val_idx),
        prepared.test_s,
        info,
        seed,
    )


def run_gated_ensemble(
    data: Path,
    out: Path,
    preset: Preset,
    k: int,
    *,
    threads: int,
    holdout_source: str | None = None,
    split: str = "voyage",
    ablate: Sequence[str] = (),
    member_validation: str = "own",
    init: Sequence[GatedActor] = (),
    init_from: Path | None = None,
) -> dict[str, Any]:
    """``vts train --ensemble K``: ``k`` gated CNN-PPO members (seeds ``preset.seed`` ..
    ``preset.seed + k - 1``, each a full warm start + PPO run into ``out/member-<i>/``, each
    early-stopping on validation voyages of its own, :func:`member_data`), then the ensemble
    (the median of the members' moves, ``DEFAULT_COMBINE``) scored on the common validation voyages
    (drawn with ``preset.seed``, held out by every member) and on test; writes
    ``out/train_log.json`` (the module docstring). ``member_validation="shared"``: every member
    early-stops on the common validation voyages and fits on all of ``prepared.fit`` (the
    ensembles before per-member splits; kept to measure what the split buys). ``init``: the
    actors of the exported graph ``init_from`` (``vts train --init``,
    :func:`training.model.ensemble.load_onnx_members`); member ``i`` fine-tunes ``init[i]``
    (modulo its size), and the retrained ensemble is compared with that graph on test."""
    from training.model.ensemble import (
        COMBINES,
        DEFAULT_COMBINE,
        MEMBER_DIR,
        EnsembleActor,
    )
    from training.model.networks import load_gated_actor

    assert k >= 2, "an ensemble has at least two members (k = 1 is run_gated_training)"
    assert member_validation in ("own", "shared"), member_validation
    combine = DEFAULT_COMBINE
    t_start = time.perf_counter()
    torch.set_num_threads(threads)
    out.mkdir(parents=True, exist_ok=True)
    feature = preset.feature
    prepared = prepare_gated_data(data, preset, holdout_source, split)
    t_data = time.perf_counter() - t_start
    assert bool(init) == (init_from is not None), "init and init_from go together"
    names = [MEMBER_DIR.format(i=i) for i in range(k)]
    logs: list[dict[str, Any]] = []
    for i, name in enumerate(names):
        member = member_preset(preset, i, k)
        own = member_data(prepared, preset, member.seed) if member_validation == "own" else prepared
        _log(
            f"ensemble member {i + 1}/{k}: seed {member.seed}, {member.ppo.total_updates} "
            f"updates, {len(own.fit)} fit / {len(own.val)} own validation windows"
        )
        logs.append(
            run_gated_training(
                data,
                out / name,
                member,
                threads=threads,
                holdout_source=holdout_source,
                split=split,
                ablate=ablate,
                prepared=own,
                compare_generic=False,
                init=init[i % len(init)] if init else None,
                init_from=init_from,
            )
        )
        _log(
            f"ensemble member {i + 1}/{k}: {logs[-1]['training_time_s']['total']:.0f} s, "
            f"own validation RMSE 1..4 h "
            f"{[round(x, 3) for x in logs[-1]['validation']['cnn_ppo']['rmse_km']]}"
        )
    t_score = time.perf_counter()
    actors = [load_gated_actor(out / n / "actor.pt")[0] for n in names]
    ensemble = EnsembleActor(actors, combine).eval()
    first = logs[0]
    log: dict[str, Any] = {
        "preset": preset.name,
        "model": "gated",
        "ensemble": {
            "k": k,
            "seeds": [lg["seed"] for lg in logs],
            "members": names,
            "combine": COMBINES[combine],
            "validation_seed": prepared.split_seed,
            "member_validation": member_validation,
            "member_validation_seeds": [lg["split"]["validation_seed"] for lg in logs],
        },
        "created_at": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        "code_revision": code_revision(),
        "threads": threads,
        "seed": preset.seed,
        "holdout_source": holdout_source,
        "split": prepared.split_info,
        "ablate": list(ablate),
        "dataset": {
            **first["dataset"],
            "n_fit_windows": len(prepared.fit),
            "n_val_windows": len(prepared.val),
            "n_fit_voyages": int(np.unique(prepared.fit.voyage_idx).size),
            "n_val_voyages": int(np.unique(prepared.val.voyage_idx).size),
            "members": [lg["split"].get("member_validation") for lg in logs],
        },
        "feature_config": first["feature_config"],
        "gated_config": first["gated_config"],
        "state_names": first["state_names"],
        "network_params": sum(int(lg["network_params"]) for lg in logs),
        "network_params_per_member": first["network_params"],
        "supervised_config": first["supervised_config"],
        "ppo_config": first["ppo_config"],
        "init_from": first["init_from"],
        "kept_init": [lg.get("kept_init") for lg in logs] if init_from is not None else None,
        "env": first["env"],
        "delta_km": float(np.mean([lg["delta_km"] for lg in logs])),
        "delta_km_members": [lg["delta_km"] for lg in logs],
        "ppo": {
            "best_update": [lg["ppo"]["best_update"] for lg in logs],
            "env_steps": sum(int(lg["ppo"]["env_steps"]) for lg in logs),
            "train_time_s": sum(lg["ppo"]["train_time_s"] for lg in logs),
            # member 0's curves (vts evaluate draws them; each member's are in its own log)
            "reward_curve": first["ppo"]["reward_curve"],
            "validation": first["ppo"]["validation"],
            "curves_of": names[0],
        },
        "checkpoints": {"members": [f"{n}/actor.pt" for n in names]},
        "notes": {
            **preset.notes,
            "ensemble": f"{k} members, {COMBINES[combine]}; "
            + (
                "each member early-stops on validation voyages of its own (drawn with its seed "
                "from the training voyages); "
                if member_validation == "own"
                else "every member early-stops on the common validation voyages; "
            )
            + f"the common validation voyages (seed {prepared.split_seed}) are held out by all "
            "and score the ensemble; delta_km is the members' mean",
        },
    }
    if first["ppo_config"]["total_updates"] != preset.ppo.total_updates:
        log["notes"]["ppo_updates"] = (
            f"PPO cut to {first['ppo_config']['total_updates']} updates per member (the single "
            f"model's {preset.ppo.total_updates}) to keep {k} members within vts train's 20 min "
            "on 2 cores; PPO changed the single model's validation RMSE by < 0.5 %"
        )
    for name, windows, states in (
        ("validation", prepared.val, prepared.val_s),
        ("test", prepared.test, prepared.test_s),
    ):
        # the members scored these windows in their own logs, except the common validation
        # voyages when each member early-stopped on voyages of its own
        own_val = name == "validation" and member_validation == "own"
        if own_val:
            members = [
                summarise_errors(
                    gated_horizon_errors_km(
                        GatedTorchPolicy(a), windows, states, feature, MAX_HORIZON_H
                    )
                )
                for a in actors
            ]
            baselines = _gated_baselines(windows, states, feature)
        else:
            members = [lg[name]["cnn_ppo"] for lg in logs]
            baselines = {
                b: first[name][b] for b in ("constant_velocity", "dead_reckoning", "stay_put")
            }
        block: dict[str, Any] = {
            "cnn_ppo": summarise_errors(
                gated_horizon_errors_km(
                    GatedTorchPolicy(ensemble),  # type: ignore[arg-type]
                    windows,
                    states,
                    feature,
                    MAX_HORIZON_H,
                )
            ),
            "members": members,
            **baselines,
        }
        base = {b: block[b] for b in ("constant_velocity", "dead_reckoning", "stay_put")}
        block["cnn_ppo_over_best_baseline"] = _ratios(block["cnn_ppo"], base)
        block["members_over_best_baseline"] = [_ratios(m, base) for m in block["members"]]
        log[name] = block
        _log(
            f"ensemble {name} RMSE km 1..4 h: {[round(x, 2) for x in block['cnn_ppo']['rmse_km']]} "
            f"(members {[[round(x, 2) for x in m['rmse_km']] for m in block['members']]}); "
            f"/ best baseline {[round(r, 3) for r in block['cnn_ppo_over_best_baseline']]}"
        )
    generic = _shipped_generic(prepared.test, prepared.test_s, feature, init_from or SHIPPED_MODEL)
    if generic is not None:
        base = {b: log["test"][b] for b in ("constant_velocity", "dead_reckoning", "stay_put")}
        generic["over_best_baseline"] = _ratios(generic, base)
        log["test"]["shipped_generic"] = generic
        gain = np.asarray(log["test"]["cnn_ppo"]["rmse_km"]) / np.asarray(generic["rmse_km"])
        log["retraining_vs_shipped_generic"] = [float(x) for x in gain]
    times = [lg["training_time_s"] for lg in logs]
    log["training_time_s"] = {
        "data": t_data,
        "supervised": sum(t["supervised"] for t in times),
        "cnn_ppo": sum(t["cnn_ppo"] for t in times),
        "cnn_ppo_total": sum(t["cnn_ppo_total"] for t in times),
        "members": [t["total"] for t in times],
        "ensemble_scoring": time.perf_counter() - t_score,
    }
    _write(out, log, t_start)
    return log


def check_init(path: Path, preset: Preset, args: argparse.Namespace) -> list[GatedActor]:
    """``vts train --init``: the exported graph's actors, once the graph is known to fit
    this run (a gated preset, its features and state columns, no ablation or traffic map).

    Raises:
        SystemExit: with what does not fit.
    """
    from training.model.ensemble import load_onnx_members

    where = f"vts train --init {path}"
    if (
        preset.gated is None
        or args.ablate
        or getattr(args, "traffic_map", False)
        or getattr(args, "inputs", "preset") != "preset"
    ):
        raise SystemExit(
            f"{where}: needs the gated preset, and no --ablate, --inputs or --traffic-map "
            "(a fine-tuned model keeps the inputs of the model it starts from)"
        )
    actors, card = load_onnx_members(path)
    if card.feature_config != preset.feature:
        raise SystemExit(
            f"{where}: the model's features {card.features} are not this preset's "
            f"{preset.feature.to_dict()}"
        )
    columns = None if card.state_input is None else [c.name for c in card.state_input.columns]
    if columns != list(INPUT_NAMES):
        raise SystemExit(f"{where}: the model's state columns {columns} are not {INPUT_NAMES}")
    return actors


def run(args: argparse.Namespace) -> int:
    """Entry point of ``vts train``: 0 on success, 2 (with a one-line message) when the data or
    the starting model is not usable."""
    from service.errors import VtsError

    try:
        return _run(args)
    except VtsError as exc:
        print(f"vts train: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    inputs = getattr(args, "inputs", "preset")
    preset = with_inputs(apply_overrides(make_preset(args.preset), args), inputs)
    if args.seed is not None:
        preset = dataclasses.replace(preset, seed=args.seed)
    for name in ("max_fit_windows", "max_test_windows", "max_fit_voyages"):
        value = getattr(args, name, None)
        if value is not None:
            if value < 1:
                raise SystemExit(f"vts train: --{name.replace('_', '-')} must be at least 1")
            preset = dataclasses.replace(preset, **{name: value})
    if preset.max_fit_voyages is not None and preset.gated is None:
        raise SystemExit("vts train: --max-fit-voyages needs the gated preset (full or smoke)")
    k = preset.ensemble if args.ensemble is None else args.ensemble
    if k < 1:
        raise SystemExit(f"vts train: --ensemble must be at least 1, got {k}")
    init_from: Path | None = getattr(args, "init", None)
    init = check_init(init_from, preset, args) if init_from is not None else None
    if k > 1:
        if preset.gated is None or getattr(args, "traffic_map", False):
            raise SystemExit("vts train: --ensemble needs the gated preset and no --traffic-map")
        log = run_gated_ensemble(
            args.data,
            args.out,
            preset,
            k,
            threads=args.threads,
            holdout_source=args.holdout_source,
            split=args.split,
            ablate=args.ablate,
            member_validation=args.member_validation,
            init=init or (),
            init_from=init_from,
        )
        _log(f"wrote {args.out / 'train_log.json'} in {log['training_time_s']['total']:.0f} s")
        return 0
    if preset.gated is not None:
        log = run_gated_training(
            args.data,
            args.out,
            preset,
            threads=args.threads,
            holdout_source=args.holdout_source,
            split=args.split,
            ablate=args.ablate,
            traffic_map=getattr(args, "traffic_map", False),
            init=init[0] if init else None,
            init_from=init_from,
        )
        _log(f"wrote {args.out / 'train_log.json'} in {log['training_time_s']['total']:.0f} s")
        return 0
    if args.split != "voyage" or args.ablate or getattr(args, "traffic_map", False):
        raise SystemExit(
            "vts train: --split time, --ablate and --traffic-map need the gated preset"
        )
    log = run_training(
        args.data,
        args.out,
        preset,
        threads=args.threads,
        skip_ablations=args.skip_ablations,
        holdout_source=args.holdout_source,
    )
    _log(f"wrote {args.out / 'train_log.json'} in {log['training_time_s']['total']:.0f} s")
    return 0
