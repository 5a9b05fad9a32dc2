"""``vts evaluate`` end to end: every method on identical samples, the judged replay, the
cross-region rotation, the training log's curves, then the JSON, Markdown and figures.

Sample sets (each identical for every method):

- ``test``: the split's test windows with all four future hours (the 1-4 h tables, paper
  Fig. 7);
- ``test_1h``: every test window with its next hour (paper Table 1, 1 h only);
- ``replay``: the DESIGN's judged protocol on the raw reports of the test voyages
  (:mod:`training.evaluation.replay`);
- ``cross:<source>``: windows of one tracktable file, every method fitted on the other two.

The split is the run's (its ``train_log.json``; :func:`training.data.dataset.split_windows`, the
one ``vts train`` draws): the dataset's test voyages, a held-out file, or a time split (test =
origins after the cut, the replay's forecasts too). Baselines are fitted on that split's training
windows at the run's start offsets within the hour (at most ``--max-train-windows``, drawn at
random), never on test windows.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from service.core.features import FeatureConfig
from service.core.geodesy import haversine_km
from service.core.model_card import sha256_file
from service.errors import DataFormatError
from service.predictor import OnnxPolicy
from training.baselines import (
    NeuralForecaster,
    NeuralTrainConfig,
    classical_baselines,
    neural_baselines,
)
from training.baselines.prior_gate import DeadReckoningFixes, PriorGate, PriorGateConfig
from training.baselines.supervised_cnn import SupervisedCNN
from training.data.cleaning import CleaningConfig
from training.data.dataset import (
    MAX_FIT_WINDOWS,
    Dataset,
    Windows,
    load_dataset,
    random_subset,
    split_windows,
)
from training.data.prepare import manifest_reading
from training.data.readers import read_traj, tracktable_sources
from training.evaluation.comparison import (
    PAPER_KM,
    PUBLISHED_DEAD_RECKONING_KM_1H,
    FitCache,
    MethodRun,
    MethodSpec,
    PolicyForecaster,
    SampleSet,
    comparisons,
    run_method,
    table,
)
from training.evaluation.replay import replay_samples
from training.evaluation.scoring import TorchPolicy
from training.model.networks import NetworkConfig, load_actor
from training.model.supervised import SupervisedConfig
from training.provenance import code_revision

MODEL_NAME = "CNN-PPO"
#: The replay's row for what the API itself answers (CNN-PPO or its fallback) under the
#: deployed window rules.
API_NAME = "service API (deployed)"
#: What CNN-PPO must beat (DESIGN, issue 3), in the order the verdict lists them.
MUST_BEAT = (
    "stay-put",
    "constant velocity",
    "dead reckoning",
    "dead reckoning (current velocity)",
    "Kalman CV",
    "prior gate",
    "CNN (supervised)",
)
TRAINING_DIR = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class EvaluationConfig:
    """What one ``vts evaluate`` run does."""

    data: Path
    """Prepared dataset (``vts prepare``)."""
    model: Path
    """The exported ONNX actor (its sidecar beside it)."""
    run: Path | None
    """Training run folder (``train_log.json``, ``supervised_cnn.pt``); None: none."""
    out: Path
    """Report folder: ``evaluation.md``, ``evaluation.json``, ``figures/``."""
    cache: Path | None = Path("var/eval-cache")
    """Cache of fitted baselines; None: fit everything afresh."""
    neural_budget_s: float = 240.0
    """Wall-clock budget of each neural baseline's fit (s)."""
    cross_region: bool = True
    """Run the train-on-two-files, test-on-the-third rotation."""
    cross_budget_s: float = 60.0
    """Budget of each neural fit in the cross-region rotation (s)."""
    replay: bool = True
    """Run the judged replay protocol on the raw test-voyage reports."""
    raw: tuple[Path, ...] = ()
    """The dataset's raw input files for the replay (the bundled tracktable files when empty)."""
    max_train_windows: int | None = MAX_FIT_WINDOWS
    """At most this many training windows for the baselines' fits (and the rotation's), drawn
    at random (seed 0) before any sample is built; None: all of them. By default as many as the
    full preset trains the CNN-PPO on, so neither side sees more: a centre's season gives
    hundreds of thousands (413,970 in reports/bench-retrain-scale.md), on which the prior gate
    alone took over 7 minutes; the bundled set's 6,543 are all kept."""
    max_epochs: int = 300
    """Epoch cap of the neural baselines (smoke runs lower it); early stopping and the budget
    end the fits before it except for slow learners (the GCN was still improving at 100)."""
    cross_max_epochs: int = 300
    """Epoch cap of the neural baselines in the cross-region rotation."""
    supervised_epochs: int = 25
    """Epoch cap of a supervised CNN fitted here (cross-region, or without a run checkpoint)."""
    seed: int = 0
    command: str = ""
    """The command line, quoted in the report."""


def _log(message: str) -> None:
    stamp = dt.datetime.now(dt.UTC).strftime("%H:%M:%S")
    print(f"[{stamp}] {message}", flush=True)


def load_train_log(run: Path | None, out: Path) -> tuple[dict[str, Any], Path | None]:
    """The run's ``train_log.json``, else ``<out>/train-log.json``; ``({}, None)`` if neither."""
    for path in ([run / "train_log.json"] if run is not None else []) + [out / "train-log.json"]:
        if path.is_file():
            return json.loads(path.read_text()), path
    return {}, None


def cap_windows(windows: Windows, cap: int | None) -> Windows:
    """At most ``cap`` of ``windows``, drawn at random (seed 0) and kept in their order."""
    keep = random_subset(len(windows), cap)
    return windows if keep is None else windows.subset(keep)


def run_split(train_log: dict[str, Any]) -> tuple[str, str | None]:
    """The split kind and held-out source a run was trained with (its ``train_log.json``;
    ``("voyage", None)`` without one): ``vts evaluate`` fits and scores on the same sides."""
    split = train_log.get("split")
    split = split if isinstance(split, dict) else {}
    holdout = split.get("holdout_source") or train_log.get("holdout_source")
    return str(split.get("kind") or "voyage"), None if holdout is None else str(holdout)


def evaluation_windows(
    dataset: Dataset,
    offsets_min: Sequence[int],
    cap: int | None,
    split: str = "voyage",
    holdout_source: str | None = None,
) -> tuple[Windows, Windows, dict[str, Any]]:
    """``(train, test, description)`` of the run's split (:func:`split_windows`, the one
    ``vts train`` used): the baselines' fit windows at each start offset, capped
    (:func:`cap_windows`; the description's ``train_windows_available`` is the count before),
    and the test windows."""
    train, test, info = split_windows(
        dataset, tuple(int(o) for o in offsets_min), split, holdout_source
    )
    info["train_windows_available"] = len(train)
    return cap_windows(train, cap), test, info


def replay_voyages(voyages: pl.DataFrame, info: dict[str, Any]) -> pl.DataFrame:
    """The voyages the judged replay replays for a split (marked ``split="test"``): the test
    split's; a held-out source's every voyage; for a time split every voyage that runs past
    the cut (only the forecasts from origins after it are kept, :meth:`Replay.after`)."""
    if info.get("holdout_source") is not None:
        chosen = pl.col("source") == info["holdout_source"]
    elif info.get("cut_s") is not None:
        chosen = pl.col("end_s") >= info["cut_s"]
    else:
        return voyages
    return voyages.filter(chosen).with_columns(split=pl.lit("test"))


#: Modules every baseline's fit and forecast goes through.
COMMON_MODULES = (
    "service.core.features",
    "service.core.geodesy",
    "service.core.rollout",
    "training.baselines.base",
    "training.baselines.tuning",
)
SUPERVISED_MODULES = (
    "training.baselines.supervised_cnn",
    "training.model.supervised",
    "training.model.networks",
    "training.model.augment",
    "training.evaluation.scoring",
)


def _relevant(config: FeatureConfig, method: NeuralForecaster) -> dict[str, Any]:
    """The feature settings a neural baseline's fit depends on: a sequence model never sees the
    raster, so its grid size and cell encoding do not change it."""
    out = config.to_dict()
    if method.input_kind == "sequence":
        out.pop("grid_n")
        out.pop("encoding")
    return out


def _specs(
    feature_config: FeatureConfig,
    cfg: EvaluationConfig,
    budget_s: float,
    max_epochs: int,
    supervised: SupervisedCNN | None,
    run_logged: dict[str, Any] | None = None,
) -> list[MethodSpec]:
    """Every baseline; the supervised CNN from ``supervised`` or fitted afresh with the run's
    logged network and supervised settings (``run_logged``: its train log)."""
    run_logged = run_logged or {}
    specs: list[MethodSpec] = []
    for method in classical_baselines():
        cls = type(method)
        specs.append(
            MethodSpec(
                method.name,
                cls,
                signature=cls.__name__,
                modules=(*COMMON_MODULES, "service.core.kinematics", cls.__module__),
            )
        )
    # The two that need the current velocity (lead positions): issue 8's floor.
    lead_modules = (*COMMON_MODULES, "service.core.kinematics", "service.core.priors")
    specs.append(
        MethodSpec(
            DeadReckoningFixes.name,
            DeadReckoningFixes,
            signature="DeadReckoningFixes",
            modules=(*lead_modules, "training.baselines.prior_gate"),
            fit=False,
            uses_leads=True,
        )
    )
    specs.append(
        MethodSpec(
            PriorGate.name,
            PriorGate,
            signature=json.dumps(asdict(PriorGateConfig())),
            modules=(*lead_modules, "training.baselines.prior_gate"),
            uses_leads=True,
        )
    )
    train_cfg = NeuralTrainConfig(max_seconds=budget_s, max_epochs=max_epochs, seed=cfg.seed)
    for index, method in enumerate(neural_baselines(feature_config, train_cfg)):

        def make(i: int = index) -> Any:
            return neural_baselines(feature_config, train_cfg)[i]

        specs.append(
            MethodSpec(
                method.name,
                make,
                signature=json.dumps([_relevant(feature_config, method), asdict(train_cfg)]),
                modules=(
                    *COMMON_MODULES,
                    "training.baselines.neural",
                    type(method.module).__module__,
                ),
            )
        )
    if supervised is not None:
        specs.append(
            MethodSpec(
                supervised.name, lambda: supervised, "checkpoint", fit=False, cacheable=False
            )
        )
    else:
        # A gated run logs its own warm-start settings under the same key: only the fields the
        # paper's supervised CNN has carry over (the rest keep their defaults).
        sup_fields = {f.name for f in fields(SupervisedConfig)}
        logged_sup = run_logged.get("supervised_config") or {}
        sup_cfg = SupervisedConfig(
            **{
                **{k: v for k, v in logged_sup.items() if k in sup_fields},
                "epochs": cfg.supervised_epochs,
                "seed": cfg.seed,
            }
        )
        net_fields = {f.name for f in fields(NetworkConfig)}
        net_dict = run_logged.get("network_config")
        if net_dict:
            net_dict = {k: v for k, v in net_dict.items() if k in net_fields}
        net_cfg = NetworkConfig(**net_dict) if net_dict else None
        specs.append(
            MethodSpec(
                SupervisedCNN.name,
                lambda: SupervisedCNN(feature_config, sup_cfg, network_config=net_cfg),
                signature=json.dumps([feature_config.to_dict(), sup_cfg.to_dict(), net_dict]),
                modules=(*COMMON_MODULES, *SUPERVISED_MODULES),
            )
        )
    return specs


def replay_sources(
    dataset: Dataset, raw: Sequence[Path] = ()
) -> tuple[dict[str, Path], Callable[[Path], pl.DataFrame], CleaningConfig | None]:
    """``(files, read, cleaning)`` of the judged replay: the bundled tracktable files by default;
    with ``raw`` (``vts evaluate --raw``) the dataset's own input files, each found among the
    manifest's inputs by its sha256 (DataFormatError for a file the dataset was not prepared
    from), read and cleaned as ``vts prepare`` did."""
    if not raw:
        return tracktable_sources(), read_traj, None
    by_digest = {i["sha256"]: i["source"] for i in dataset.manifest.get("inputs", [])}
    files: dict[str, Path] = {}
    for path in raw:
        if not Path(path).is_file():
            raise DataFormatError(f"--raw {path}: no such file")
        source = by_digest.get(sha256_file(Path(path)))
        if source is None:
            raise DataFormatError(
                f"--raw {path}: not one of the files {dataset.root} was prepared from (its "
                "sha256 is not among the manifest's inputs)"
            )
        files[source] = Path(path)
    read, cleaning = manifest_reading(dataset.manifest)
    return files, read, cleaning


def cross_region(
    dataset: Dataset,
    feature_config: FeatureConfig,
    cfg: EvaluationConfig,
    offsets_min: Sequence[int],
    cache: FitCache,
    shipped_revision: str | None = None,
    train_log: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train on two source files, test on the third, for each file in turn."""
    sources = sorted(dataset.points.get_column("source").unique().to_list())
    out: dict[str, Any] = {"sources": sources, "rotations": []}
    if len(sources) < 2:
        out["skipped"] = f"only {len(sources)} source in the dataset"
        return out
    for held_out in sources:
        train_pts = dataset.points.filter(pl.col("source") != held_out)
        train, test, info = evaluation_windows(
            dataset, offsets_min, cfg.max_train_windows, holdout_source=held_out
        )
        available = info["train_windows_available"]
        samples = SampleSet.from_windows(f"cross:{held_out}", test, 4, dataset.points)
        train_samples = SampleSet.from_windows("train", train, 4, train_pts)
        _log(f"cross-region: test {held_out} ({len(samples)} samples), train {len(train)} windows")
        if len(samples) == 0 or len(train) == 0:
            out["rotations"].append({"test_source": held_out, "skipped": "no windows"})
            continue
        specs = _specs(
            feature_config,
            cfg,
            cfg.cross_budget_s,
            min(cfg.max_epochs, cfg.cross_max_epochs),
            None,
            train_log,
        )
        cross_run = _cross_run(cfg, held_out)
        if cross_run is not None:
            specs.append(cross_run[0])
        runs = [
            run_method(spec, train, [samples], cache=cache, log=_log, train_samples=train_samples)
            for spec in specs
        ]
        rotation: dict[str, Any] = {
            "test_source": held_out,
            "train_sources": [s for s in sources if s != held_out],
            "n_train_windows": len(train),
            "n_train_windows_available": available,
            "n_test_samples": len(samples),
            "n_test_voyages": len(np.unique(samples.groups)),
            "table": table(runs, samples),
            "fit_seconds": {r.name: r.fit_seconds for r in runs},
            "cnn_ppo_run": None if cross_run is None else cross_run[1],
        }
        if cross_run is not None:
            rotation["comparisons"] = comparisons(runs, samples, MODEL_NAME, MUST_BEAT)
        out["rotations"].append(rotation)
    rotated = [r["test_source"] for r in out["rotations"] if r.get("cnn_ppo_run")]
    out["cnn_ppo"] = (
        f"CNN-PPO rotated for {', '.join(rotated) or 'no held-out file'}: the actor of "
        "`vts train --preset full --holdout-source FILE` (run folder `<run>-cross-FILE`, trained "
        "on both splits of the other two files like every baseline here), scored through "
        "`service.core.rollout.rollout` with its PyTorch actor. The shipped CNN-PPO saw every "
        "region's training voyages, so it has no cross-region score of its own. The shipped "
        f"model's training code revision: {shipped_revision}; a rotated run from another "
        "revision scores that revision's CNN-PPO, not the shipped one's."
    )
    return out


def _cross_run(cfg: EvaluationConfig, held_out: str) -> tuple[MethodSpec, str] | None:
    """CNN-PPO trained with ``--holdout-source held_out`` next to the main run, if there is one:
    ``(spec, run folder)``."""
    if cfg.run is None:
        return None
    folder = cfg.run.parent / f"{cfg.run.name}-cross-{held_out}"
    log_path, actor_path = folder / "train_log.json", folder / "actor.pt"
    if not (log_path.is_file() and actor_path.is_file()):
        return None
    log = json.loads(log_path.read_text())
    if log.get("holdout_source") != held_out:
        return None
    actor, _ = load_actor(actor_path)
    revision = f"{folder} (code revision {log.get('code_revision')}, {log.get('created_at')})"
    config = FeatureConfig.from_dict(log["feature_config"])
    spec = MethodSpec(
        MODEL_NAME,
        lambda: PolicyForecaster(MODEL_NAME, TorchPolicy(actor), config),
        signature="cross-run",
        fit=False,
        cacheable=False,
    )
    return spec, revision


def _train_log_summary(train_log: dict[str, Any], path: Path | None) -> dict[str, Any]:
    if not train_log:
        return {"path": None}
    ppo = train_log.get("ppo", {})
    return {
        "path": str(path),
        "preset": train_log.get("preset"),
        "threads": train_log.get("threads"),
        "delta_km": train_log.get("delta_km"),
        "training_time_s": train_log.get("training_time_s", {}),
        "reward_curve": ppo.get("reward_curve", []),
        "validation_curve": ppo.get("validation", []),
        "kernel_ablation": train_log.get("kernel_ablation", []),
        "ablations": train_log.get("ablations", {}),
        "feature_config": train_log.get("feature_config"),
        "dataset": train_log.get("dataset", {}),
        "run_test_scores": train_log.get("test", {}),
        "seed_repeats": train_log.get("seed_repeats", {}),
    }


def evaluate(cfg: EvaluationConfig) -> dict[str, Any]:
    """Run the whole evaluation and write the report; returns the JSON document."""
    from training.evaluation.figures import write_figures
    from training.evaluation.report import write_markdown

    cfg.out.mkdir(parents=True, exist_ok=True)
    dataset = load_dataset(cfg.data)
    # The replay's files first: a --raw file the dataset was not made from fails before any fit.
    files, read, cleaning = replay_sources(dataset, cfg.raw if cfg.replay else ())
    # OnnxPolicy checks the file's sha256 against its sidecar when it loads: the digest recorded
    # below is that of the bytes actually scored, even if the file is replaced meanwhile.
    policy = OnnxPolicy(cfg.model, threads=1)
    feature_config = policy.feature_config
    train_log, train_log_path = load_train_log(cfg.run, cfg.out)
    offsets = train_log.get("dataset", {}).get("offsets_min") or [0]
    split, holdout = run_split(train_log)
    train, test, split_info = evaluation_windows(
        dataset, offsets, cfg.max_train_windows, split, holdout
    )
    cache = FitCache(cfg.cache)
    _log(
        f"model {cfg.model} ({policy.version}); split {split_info}; train windows {len(train)} "
        f"(offsets {offsets}); test windows {len(test)}"
    )

    sets = [
        SampleSet.from_windows("test", test, 4, dataset.points),
        SampleSet.from_windows("test_1h", test, 1, dataset.points),
    ]
    train_samples = SampleSet.from_windows("train", train, 4, dataset.points)
    replay_stats: dict[str, Any] = {}
    replay = None
    if cfg.replay:
        replay = replay_samples(
            replay_voyages(dataset.voyages, split_info),
            files,
            api_policy=policy,
            read=read,
            cleaning=cleaning,
        )
        if split_info.get("cut_s") is not None:
            replay = replay.after(float(split_info["cut_s"]))
        replay_stats = replay.stats.to_dict()
        _log(
            f"replay: {len(replay.samples)} samples from {replay.stats.voyages_with_samples} "
            f"voyages; the API answered with {replay.stats.api_methods}"
        )
        sets.append(replay.samples)
    sets = [s for s in sets if len(s) > 0]
    by_set = {s.name: s for s in sets}

    supervised = None
    checkpoint = cfg.run / "supervised_cnn.pt" if cfg.run is not None else None
    if checkpoint is not None and checkpoint.is_file():
        supervised = SupervisedCNN.from_checkpoint(checkpoint, feature_config)
        supervised.fit_seconds = float(
            train_log.get("training_time_s", {}).get("supervised_cnn", float("nan"))
        )
    specs = _specs(feature_config, cfg, cfg.neural_budget_s, cfg.max_epochs, supervised, train_log)
    specs.append(
        MethodSpec(
            MODEL_NAME,
            lambda: PolicyForecaster(MODEL_NAME, policy, feature_config),
            signature="onnx",
            fit=False,
            cacheable=False,
        )
    )
    runs: list[MethodRun] = []
    for spec in specs:
        runs.append(
            run_method(spec, train, sets, cache=cache, log=_log, train_samples=train_samples)
        )
    if replay is not None and replay.api_lat is not None and len(replay.samples) > 0:
        model_run = next(r for r in runs if r.name == MODEL_NAME)
        used = np.array([m == "cnn-ppo" for m in replay.api_methods or []], np.bool_)
        gap_km = float("nan")
        if used.any() and "replay" in model_run.forecasts:
            m_lat, m_lon = model_run.forecasts["replay"]
            gap_km = float(
                haversine_km(
                    replay.api_lat[used], replay.api_lon[used], m_lat[used], m_lon[used]
                ).max()
            )
        runs.append(
            MethodRun(
                name=API_NAME,
                family="service",
                forecasts={"replay": (replay.api_lat, replay.api_lon)},
                info={
                    "methods": replay.stats.api_methods,
                    "history_h": replay.stats.history_h,
                    "max_km_from_cnn_ppo_row": gap_km,
                },
            )
        )
    times = train_log.get("training_time_s", {})
    for run in runs:
        if run.name == MODEL_NAME:
            run.fit_seconds = float(times.get("cnn_ppo_total", times.get("cnn_ppo", float("nan"))))
        if run.name == SupervisedCNN.name and supervised is not None:
            run.fit_seconds = supervised.fit_seconds

    doc: dict[str, Any] = {
        "created_at": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": cfg.command,
        "code_revision": code_revision(),
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "model": {
            "path": str(cfg.model),
            "onnx_sha256": policy.card.onnx_sha256,
            "sidecar_sha256": policy.card.onnx_sha256,
            "version": policy.version,
            "feature_config": feature_config.to_dict(),
            "delta_km": policy.card.delta_km,
            "dataset_manifest_hash": policy.card.dataset_manifest_hash,
        },
        "dataset": {
            "root": str(cfg.data),
            "manifest_sha256": sha256_file(cfg.data / "manifest.json"),
            "split": split_info,
            "train_windows": len(train),
            "train_windows_available": split_info["train_windows_available"],
            "train_offsets_min": offsets,
            "test_windows": len(test),
            "test_voyages": len(np.unique(test.voyage_idx)),
            "has_sog_cog": bool(np.isfinite(test.sog_kn).any()),
            "matches_model": None
            if policy.card.dataset_manifest_hash is None
            else policy.card.dataset_manifest_hash == sha256_file(cfg.data / "manifest.json"),
        },
        "sample_sets": {
            s.name: {"n": len(s), "voyages": len(np.unique(s.groups)), "steps": s.steps}
            for s in sets
        },
        "paper_km": {k: {str(h): v for h, v in d.items()} for k, d in PAPER_KM.items()},
        "published_dead_reckoning_km_1h": PUBLISHED_DEAD_RECKONING_KM_1H,
        "methods": {
            r.name: {
                "family": r.family,
                "fit_seconds": r.fit_seconds,
                "latency_ms": r.latency_ms,
                "cached": r.cached,
                "info": r.info,
                "applies_to": sorted(r.forecasts),
            }
            for r in runs
        },
        "tables": {s.name: table(runs, s) for s in sets},
        "comparisons": {
            s.name: comparisons(runs, s, MODEL_NAME, MUST_BEAT) for s in sets if s.steps > 1
        },
        "replay_stats": replay_stats,
        "train_log": _train_log_summary(train_log, train_log_path),
    }
    log_delta, card_delta = train_log.get("delta_km"), policy.card.delta_km
    doc["train_log"]["matches_model"] = (
        None
        if log_delta is None or card_delta is None
        else bool(np.isclose(float(log_delta), float(card_delta), rtol=1e-9))
    )
    if cfg.cross_region:
        doc["cross_region"] = cross_region(
            dataset,
            feature_config,
            cfg,
            offsets,
            cache,
            shipped_revision=(policy.card.training or {}).get("code_revision"),
            train_log=train_log,
        )
    figures = write_figures(doc, runs, by_set, cfg.out / "figures")
    doc["figures"] = [str(p.relative_to(cfg.out)) for p in figures]
    doc = json_ready(doc)
    (cfg.out / "evaluation.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    write_markdown(doc, cfg.out / "evaluation.md")
    _log(
        f"wrote {cfg.out / 'evaluation.md'}, {cfg.out / 'evaluation.json'}, {len(figures)} figures"
    )
    return doc


def json_ready(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as Python values, paths as text and every
    non-finite float as None (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, np.generic):
        return json_ready(value.item())
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value
