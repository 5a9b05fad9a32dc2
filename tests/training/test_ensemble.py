"""Seed ensemble of gated CNN-PPO actors: one ONNX graph whose move is the median (or mean) of the
members' moves; ``vts train --ensemble K`` (a common validation split, each member early-stopping
on its own), ``vts export`` with several ``--run``, and the service."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.core.features import FeatureConfig, build_features
from service.core.model_card import ModelCard, sha256_file, sidecar_path
from service.core.rollout import rollout_state
from service.core.state import INPUT_NAMES, fine_track, state_vector
from service.predictor import OnnxPolicy
from service.window_store import Track
from tests.service.test_api_forecasts import MMSI, ingest, reports
from tests.training.cnn_ppo_data import build_dataset
from training.model.ensemble import (
    COMBINES,
    EnsembleActor,
    FusedEnsemble,
    combine_key,
    ensemble_spec,
    load_ensemble,
    load_onnx_members,
)
from training.model.export import (
    OPSET,
    export_gated_actor,
    export_gated_onnx,
    gated_onnx_outputs,
    random_valid_inputs,
)
from training.model.networks import GatedActor, GatedConfig, load_gated_actor

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]
CONFIG = FeatureConfig(grid_n=16, encoding="bilinear", frame="motion", prior="none")
VTS = [sys.executable, "-m", "service.cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _member(seed: int, evidence: float = 0.0) -> GatedActor:
    """A small gated actor with weights far from the near-zero initialisation (``evidence``:
    its GatedConfig.evidence_gate, the weights then drawn around it)."""
    torch.manual_seed(seed)
    actor = GatedActor(
        GatedConfig(
            c1_channels=4,
            c2_channels=8,
            hidden=16,
            state_hidden=16,
            fuse_hidden=16,
            state_dim=len(INPUT_NAMES),
            evidence_gate=evidence,
        )
    )
    with torch.no_grad():
        if evidence > 0.0:
            actor.evidence_weight.uniform_(0.5 * evidence / 10.0, 1.5 * evidence / 10.0)
        actor.gate_head.weight.normal_(0.0, 1.0)
        actor.correction_head.weight.normal_(0.0, 1.0)
        actor.correction_head.bias.normal_(0.0, 0.5)
    return actor.eval()


def _export(
    actor: GatedActor | EnsembleActor,
    path: Path,
    training: dict[str, object] | None = None,
    **kw: object,
) -> ModelCard:
    return export_gated_actor(
        actor,
        path,
        feature_config=CONFIG,
        delta_km=2.0,
        dataset_manifest_hash="a" * 64,
        training={"preset": "test"} if training is None else training,
        metrics={},
        **kw,  # type: ignore[arg-type]
    )


def same_network(logged: dict[str, object], card: dict[str, object]) -> bool:
    """A fine-tuned run's GatedConfig is the starting model's: every field the model's card
    names is the same, and a field added to GatedConfig after that model was exported (absent
    from its card) holds its default."""
    defaults = dataclasses.asdict(GatedConfig())
    newer = {k: v for k, v in logged.items() if k not in card}
    return {k: logged.get(k) for k in card} == card and all(
        json.loads(json.dumps(defaults[k])) == v for k, v in newer.items()
    )


@pytest.mark.parametrize("combine", ["median", "mean"])
def test_ensemble_onnx_is_the_median_or_mean_of_the_members_pytorch_moves(
    tmp_path: Path, combine: str
) -> None:
    members = [_member(s) for s in (0, 1, 2)]
    path = tmp_path / "ens" / "cnn_ppo_actor.onnx"
    card = _export(EnsembleActor(members, combine), path)
    model = onnx.load(str(path))
    assert model.opset_import[0].version == OPSET == card.opset
    assert [i.name for i in model.graph.input] == ["features", "state", "priors_km"]
    assert [o.name for o in model.graph.output] == ["action_km"]
    assert card.metrics["onnx_vs_torch_max_abs_km"] <= 1e-4
    for batch, seed in ((1, 3), (64, 4)):
        maps, state, priors = random_valid_inputs(CONFIG, batch, seed=seed)
        got = gated_onnx_outputs(path, maps, state, priors)
        feeds = [torch.from_numpy(a) for a in (maps, state, priors)]
        with torch.no_grad():
            moves = np.stack([m(*feeds).numpy() for m in members])
        want = np.median(moves, axis=0) if combine == "median" else moves.mean(axis=0)
        assert got.shape == (batch, 2)
        assert np.abs(moves - want).max() > 0.1  # the members disagree: not trivial
        np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


def test_the_median_ignores_one_outlying_member() -> None:
    """Two members that agree and one far off: the median is between the two, the mean is not."""
    members = [_member(s) for s in (0, 0, 1)]
    maps, state, priors = random_valid_inputs(CONFIG, 32, seed=5)
    feeds = [torch.from_numpy(a) for a in (maps, state, priors)]
    with torch.no_grad():
        agreed = members[0](*feeds).numpy()
        median = EnsembleActor(members, "median")(*feeds).numpy()
        mean = EnsembleActor(members, "mean")(*feeds).numpy()
        outlier = members[2](*feeds).numpy()
    np.testing.assert_allclose(median, agreed, atol=1e-6)
    np.testing.assert_allclose(mean, (2 * agreed + outlier) / 3, atol=1e-5)
    even = EnsembleActor(members[1:], "median")  # two members: the mean of the middle two
    with torch.no_grad():
        np.testing.assert_allclose(even(*feeds).numpy(), (agreed + outlier) / 2, atol=1e-5)


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 9])
def test_the_min_max_network_sorts_like_numpy(k: int) -> None:
    from training.model.ensemble import sorted_members

    values = np.random.default_rng(k).normal(size=(k, 64, 2)).astype(np.float32)
    got = np.stack([t.numpy() for t in sorted_members(list(torch.from_numpy(values)))])
    np.testing.assert_array_equal(got, np.sort(values, axis=0))


def test_combine_keys_read_old_and_new_descriptions() -> None:
    assert combine_key("median") == "median" and combine_key(COMBINES["median"]) == "median"
    assert combine_key("mean of the members' moves (km, per forecast step)") == "mean"
    assert combine_key(None) == "mean"  # an ensemble log from before the median
    with pytest.raises(SystemExit, match="unknown ensemble combination"):
        combine_key("max")


def test_one_member_export_is_unchanged(tmp_path: Path) -> None:
    """A single actor's graph and sidecar keys are those of today's export (no ensemble key)."""
    actor = _member(5)
    single = tmp_path / "single" / "cnn_ppo_actor.onnx"
    again = tmp_path / "again" / "cnn_ppo_actor.onnx"
    card = _export(actor, single)
    _export(actor, again)
    assert card.ensemble is None
    assert "ensemble" not in json.loads(sidecar_path(single).read_text())
    assert sha256_file(single) == sha256_file(again)  # the export is deterministic
    maps, state, priors = random_valid_inputs(CONFIG, 16, seed=7)
    with torch.no_grad():
        want = actor(*(torch.from_numpy(a) for a in (maps, state, priors))).numpy()
    np.testing.assert_allclose(gated_onnx_outputs(single, maps, state, priors), want, atol=1e-4)


def _train_smoke(ds_root: Path, out: Path, *extra: str) -> dict[str, object]:
    cmd = [*VTS, "train", "--data", str(ds_root), "--out", str(out), "--preset", "smoke"]
    cmd += ["--threads", "1", *extra]
    subprocess.run(cmd, check=True, cwd=REPO, env=ENV, timeout=240, capture_output=True)
    return dict(json.loads((out / "train_log.json").read_text()))


def _export_cli(out: Path, *runs: Path) -> OnnxPolicy:
    cmd = [*VTS, "export", *[x for r in runs for x in ("--run", str(r))], "--out", str(out)]
    subprocess.run(cmd, check=True, cwd=REPO, env=ENV, timeout=240, capture_output=True)
    return OnnxPolicy(out / "cnn_ppo_actor.onnx")


@pytest.fixture(scope="module")
def ensemble_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """``(dataset root, run folder)`` of ``vts train --preset smoke --ensemble 2 --seed 4``."""
    root = tmp_path_factory.mktemp("ensemble")
    ds = build_dataset(root)
    _train_smoke(ds.root, root / "run", "--ensemble", "2", "--seed", "4")
    return ds.root, root / "run"


def test_vts_train_ensemble_writes_members_and_the_ensemble_scores(
    ensemble_run: tuple[Path, Path],
) -> None:
    _, run = ensemble_run
    log = json.loads((run / "train_log.json").read_text())
    assert log["ensemble"]["k"] == 2 and log["ensemble"]["seeds"] == [4, 5]
    assert log["ensemble"]["members"] == ["member-0", "member-1"]
    members = [json.loads((run / f"member-{i}" / "train_log.json").read_text()) for i in (0, 1)]
    assert [m["seed"] for m in members] == [4, 5]
    assert log["ensemble"]["combine"] == COMBINES["median"]
    # the common validation split (seed 4) is held out by every member; each member early-stops
    # on voyages of its own, drawn with its seed from the rest
    assert log["ensemble"]["validation_seed"] == 4
    assert [m["split"]["validation_seed"] for m in members] == [4, 5]
    assert {m["split"]["ensemble_validation_seed"] for m in members} == {4}
    own = [m["split"]["member_validation"] for m in members]
    assert [o["seed"] for o in own] == [4, 5] and all(o["n_val_windows"] > 0 for o in own)
    for m, o in zip(members, own, strict=True):
        assert m["dataset"]["n_fit_windows"] == o["n_fit_windows"]
        assert m["dataset"]["n_val_windows"] == o["n_val_windows"]
        # a member fits and early-stops only on the ensemble's fit windows
        assert o["n_fit_windows"] + o["n_val_windows"] <= log["dataset"]["n_fit_windows"]
    assert members[0]["dataset"]["n_test_windows"] == log["dataset"]["n_test_windows"]
    assert log["delta_km"] == pytest.approx(np.mean([m["delta_km"] for m in members]))
    for name in ("validation", "test"):
        block = log[name]
        assert len(block["cnn_ppo"]["rmse_km"]) == 4 and len(block["members"]) == 2
        assert len(block["cnn_ppo_over_best_baseline"]) == 4
    # the same test windows: each member's score there is the one in its own log
    for i in (0, 1):
        got, want = log["test"]["members"][i]["rmse_km"], members[i]["test"]["cnn_ppo"]["rmse_km"]
        np.testing.assert_allclose(got, want, rtol=1e-6)
    times = log["training_time_s"]
    assert len(times["members"]) == 2 and times["total"] >= sum(times["members"])


def test_vts_export_of_an_ensemble_run_and_of_several_runs(
    ensemble_run: tuple[Path, Path], tmp_path: Path
) -> None:
    ds_root, run = ensemble_run
    policy = _export_cli(tmp_path / "a", run)
    card = policy.card
    assert card.ensemble is not None and card.ensemble.source == str(run)
    assert [m.seed for m in card.ensemble.members] == [4, 5]
    assert [m.train_log_sha256 for m in card.ensemble.members] == [
        sha256_file(run / f"member-{i}" / "train_log.json") for i in (0, 1)
    ]
    log = json.loads((run / "train_log.json").read_text())
    assert card.delta_km == pytest.approx(log["delta_km"])
    assert card.dataset_manifest_hash == sha256_file(ds_root / "manifest.json")
    assert card.metrics["validation"]["cnn_ppo"] == log["validation"]["cnn_ppo"]
    # the radius90 table is fitted on the ensemble's own forecasts (the exported graph's)
    assert card.calibration is not None and "cnn-ppo" in card.calibration.methods
    # the same members given one by one: the same graph outputs
    members = [run / "member-0", run / "member-1"]
    other = _export_cli(tmp_path / "b", *members)
    assert other.card.ensemble is not None and other.card.ensemble.source is None
    assert [m.run for m in other.card.ensemble.members] == [str(m) for m in members]
    maps, state, priors = random_valid_inputs(policy.feature_config, 32, seed=2)
    np.testing.assert_allclose(
        other.act(maps, state, priors), policy.act(maps, state, priors), atol=1e-6
    )
    _, loaded = load_ensemble(members)
    with torch.no_grad():
        moves = [m.actor(*(torch.from_numpy(a) for a in (maps, state, priors))) for m in loaded]
    want = torch.stack(moves).mean(0).numpy()
    np.testing.assert_allclose(policy.act(maps, state, priors), want, atol=1e-4)
    assert ensemble_spec(loaded).members == other.card.ensemble.members
    # one --run of a single run: today's export, no ensemble block
    single = _export_cli(tmp_path / "c", members[0])
    assert single.card.ensemble is None
    assert "ensemble" not in json.loads((tmp_path / "c" / "cnn_ppo_actor.json").read_text())


def test_the_service_serves_an_ensemble_end_to_end(
    ensemble_run: tuple[Path, Path], tmp_path: Path
) -> None:
    _, run = ensemble_run
    policy = _export_cli(tmp_path / "m", run)
    path = tmp_path / "m" / "cnn_ppo_actor.onnx"
    ensemble, _ = load_ensemble([run / "member-0", run / "member-1"])
    settings = Settings(
        model_path=path, redis_url=None, database_url=f"sqlite:///{tmp_path / 'vts.sqlite3'}"
    )
    with TestClient(create_app(settings), raise_server_exceptions=True) as client:
        assert client.get("/readyz").status_code == 200
        ingest(client, reports(MMSI, 11 * 60, every_min=3, sog=9.0, cog=40.0))
        body = client.get(f"/v1/vessels/{MMSI}/forecast").json()
        points = client.get(f"/v1/vessels/{MMSI}/track").json()["points"]
    assert body["method"] == "cnn-ppo" and body["model_version"] == policy.version
    t = np.array([p["timestamp"].rstrip("Z") for p in points], dtype="datetime64[s]")
    track = Track(
        mmsi=MMSI,
        t_s=t.astype(np.float64),
        lat_deg=np.array([p["lat"] for p in points]),
        lon_deg=np.array([p["lon"] for p in points]),
        sog_kn=np.array([p.get("sog") or np.nan for p in points], np.float64),
        cog_deg=np.array([p.get("cog") or np.nan for p in points], np.float64),
        heading_deg=np.full(len(points), np.nan),
        vessel_type=None,
        nav_status=None,
    )
    config = policy.feature_config
    f_lat, f_lon = fine_track(track.t_s, track.lat_deg, track.lon_deg)
    hist_lat, hist_lon = f_lat[None, ::12], f_lon[None, ::12]
    heading = build_features(hist_lat, hist_lon, config).heading
    state = state_vector(f_lat[None], f_lon[None], track.sog_kn[-1:], track.cog_deg[-1:], heading)

    def mean_of_members(maps: np.ndarray, st: np.ndarray, priors: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            feeds = [torch.from_numpy(np.asarray(a, np.float32)) for a in (maps, st, priors)]
            return ensemble(*feeds).numpy()

    lat, lon = rollout_state(hist_lat, hist_lon, state, mean_of_members, config, 4)
    np.testing.assert_allclose([p["lat"] for p in body["points"]], lat[0], atol=1e-5)
    np.testing.assert_allclose([p["lon"] for p in body["points"]], lon[0], atol=1e-5)


def test_member_presets_cut_ppo_only_in_an_ensemble() -> None:
    from training.commands.train import make_preset, member_preset
    from training.evaluation.rotation_train import preset_for

    full = make_preset("full")
    assert full.ensemble == 3 and full.member_ppo_updates is not None
    one = member_preset(full, 0, 1)
    assert one.ppo == full.ppo and one.seed == full.seed  # --ensemble 1: the single model
    third = member_preset(full, 2, 3)
    assert third.seed == full.seed + 2 and third.ppo.total_updates == full.member_ppo_updates
    reduced = preset_for("reduced", 0)  # the rotations' reduced budget is never raised
    assert member_preset(reduced, 1, 3).ppo.total_updates == reduced.ppo.total_updates <= 20


def test_member_data_holds_out_the_common_split_and_draws_its_own(
    ensemble_run: tuple[Path, Path],
) -> None:
    from training.commands.train import make_preset, member_data, prepare_gated_data

    ds_root, _ = ensemble_run
    preset = make_preset("smoke")
    prepared = prepare_gated_data(ds_root, preset, None, "voyage")
    common = set(np.unique(prepared.val.voyage_idx).tolist())
    fit = set(np.unique(prepared.fit.voyage_idx).tolist())
    own = [member_data(prepared, preset, seed) for seed in (preset.seed, preset.seed + 1)]
    for m in own:
        m_fit = set(np.unique(m.fit.voyage_idx).tolist())
        m_val = set(np.unique(m.val.voyage_idx).tolist())
        assert m_val and m_fit and not m_val & m_fit  # voyage-level: no window of both
        assert not (m_fit | m_val) & common and (m_fit | m_val) <= fit
        assert len(m.fit_s) == len(m.fit) and len(m.val_s) == len(m.val)
        assert m.test is prepared.test
    # different seeds, different early-stopping voyages
    assert set(own[0].val.voyage_idx.tolist()) != set(own[1].val.voyage_idx.tolist())
    # the member's share of the fit voyages (val_fraction unless member_val_fraction is set)
    import dataclasses

    for fraction in (None, 0.1):
        p = dataclasses.replace(preset, member_val_fraction=fraction, max_val_windows=10**6)
        m = member_data(prepared, p, preset.seed)
        want = max(1, round((fraction or preset.val_fraction) * len(fit)))
        assert np.unique(m.val.voyage_idx).size == want
        assert m.split_info["member_validation"]["fraction"] == (fraction or preset.val_fraction)


def test_vts_train_ensemble_with_shared_member_validation(
    ensemble_run: tuple[Path, Path], tmp_path: Path
) -> None:
    """``--member-validation shared`` (the ensembles before per-member splits): every member
    early-stops on the common validation voyages and fits on every training window."""
    ds_root, _ = ensemble_run
    run = tmp_path / "shared"
    log = _train_smoke(
        ds_root, run, "--ensemble", "2", "--seed", "4", "--member-validation", "shared"
    )
    members = [json.loads((run / f"member-{i}" / "train_log.json").read_text()) for i in (0, 1)]
    ensemble = log["ensemble"]
    assert isinstance(ensemble, dict) and ensemble["member_validation"] == "shared"
    assert ensemble["member_validation_seeds"] == [4, 4]
    dataset = log["dataset"]
    assert isinstance(dataset, dict)
    for m in members:
        assert m["split"]["validation_seed"] == 4 and "member_validation" not in m["split"]
        assert m["dataset"]["n_fit_windows"] == dataset["n_fit_windows"]
        assert m["dataset"]["n_val_windows"] == dataset["n_val_windows"]


@pytest.mark.parametrize("evidence", [0.0, 10.0])
@pytest.mark.parametrize("k", [1, 3])
def test_load_onnx_members_gives_back_the_exported_actors(
    tmp_path: Path, k: int, evidence: float
) -> None:
    """``vts train --init``'s loader: the torch actors inside an exported graph, the same moves
    as the members exported and as the graph, from the graph and its sidecar alone (with and
    without the gate's evidence term)."""
    members = [_member(s, evidence) for s in range(k)]
    network = {"network_config": members[0].config.to_dict()}
    path = tmp_path / "m" / "cnn_ppo_actor.onnx"
    actor = members[0] if k == 1 else EnsembleActor(members, "median")
    _export(actor, path, training={"preset": "test", **network})
    loaded, card = load_onnx_members(path)
    assert len(loaded) == k and card.training["network_config"] == network["network_config"]
    maps, state, priors = random_valid_inputs(CONFIG, 16, seed=3)
    inputs = [torch.from_numpy(a) for a in (maps, state, priors)]
    with torch.no_grad():
        for want, got in zip(members, loaded, strict=True):
            assert got.config == want.config
            np.testing.assert_allclose(got(*inputs).numpy(), want(*inputs).numpy(), atol=1e-5)
            # PPO's exploration is not in the graph: it starts from the config again
            assert torch.equal(got.log_std, torch.zeros(2))
        again = loaded[0] if k == 1 else EnsembleActor(loaded, "median")
        np.testing.assert_allclose(
            again.move(*inputs).numpy(), gated_onnx_outputs(path, maps, state, priors), atol=1e-4
        )


def test_load_onnx_members_refuses_what_it_cannot_fine_tune(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="needs an exported graph and its sidecar"):
        load_onnx_members(tmp_path / "missing.onnx")
    path = tmp_path / "m" / "cnn_ppo_actor.onnx"
    _export(_member(0), path)  # a sidecar without the network sizes
    with pytest.raises(SystemExit, match="not a gated CNN-PPO export"):
        load_onnx_members(path)
    card = json.loads(sidecar_path(path).read_text())
    wrong = {**_member(0).config.to_dict(), "hidden": 32}
    card["training"]["network_config"] = wrong
    sidecar_path(path).write_text(json.dumps(card))
    with pytest.raises(SystemExit, match="shape"):
        load_onnx_members(path)
    card["training"]["network_config"] = {**wrong, "no_such_size": 1}
    sidecar_path(path).write_text(json.dumps(card))
    with pytest.raises(SystemExit, match="network_config is not valid"):
        load_onnx_members(path)
    card["training"]["network_config"] = _member(0).config.to_dict()
    sidecar_path(path).write_text(json.dumps(card))
    path.write_bytes(b"not a graph")
    with pytest.raises(SystemExit, match="not an ONNX graph"):
        load_onnx_members(path)
    sidecar_path(path).write_text("{")
    with pytest.raises(SystemExit, match=r"sidecar .* is not valid"):
        load_onnx_members(path)


def test_vts_train_init_fine_tunes_an_exported_ensemble(
    ensemble_run: tuple[Path, Path], tmp_path: Path
) -> None:
    """``vts train --init MODEL.onnx``: each member starts from the model's member, the starting
    weights are a checkpoint early stopping may keep (so no member is worse on its own
    validation voyages than where it started), and the log compares with that model."""
    ds_root, run = ensemble_run
    start = _export_cli(tmp_path / "start", run)
    init = tmp_path / "start" / "cnn_ppo_actor.onnx"
    out = tmp_path / "tuned"
    log = _train_smoke(ds_root, out, "--ensemble", "2", "--seed", "7", "--init", str(init))
    assert log["init_from"] == str(init)
    assert log["test"]["shipped_generic"]["version"] == start.version
    assert len(log["retraining_vs_shipped_generic"]) == 4
    for i in (0, 1):
        member = json.loads((out / f"member-{i}" / "train_log.json").read_text())
        assert member["init_from"] == str(init)
        assert same_network(member["gated_config"], start.card.training["network_config"])
        curve = member["supervised"]["curve"]
        assert member["supervised"]["val_score_km"] <= curve[0]["val_score_km"]
        kept = member["supervised"]["val_score_km"] == curve[0]["val_score_km"]
        assert member["kept_init"] == (kept and member["ppo"]["best_update"] == 0)
        assert log["kept_init"][i] == member["kept_init"]
    # a model of other features is refused before any training
    card = json.loads(sidecar_path(init).read_text())
    card["features"]["span_km"] = 99.0
    sidecar_path(init).write_text(json.dumps(card))
    cmd = [*VTS, "train", "--data", str(ds_root), "--out", str(tmp_path / "x"), "--init", str(init)]
    bad = subprocess.run(
        [*cmd, "--preset", "smoke"],
        cwd=REPO,
        env=ENV,
        timeout=240,
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "features" in bad.stderr


def test_the_readme_retraining_recipe_fine_tunes_the_shipped_model(tmp_path: Path) -> None:
    """As a centre would (README, "To retrain on your own waters"): ``vts train --init
    models/cnn_ppo_actor.onnx`` on its own prepared data, ``vts export``, then the service
    serves the result; the log says what it bought over the shipped model (smoke budget)."""
    shipped = REPO / "models" / "cnn_ppo_actor.onnx"
    ds = build_dataset(tmp_path)
    out = tmp_path / "mine"
    log = _train_smoke(ds.root, out, "--ensemble", "3", "--init", str(shipped))
    generic = OnnxPolicy(shipped)
    assert log["init_from"] == str(shipped)
    assert log["test"]["shipped_generic"]["version"] == generic.version
    assert all(np.isfinite(log["retraining_vs_shipped_generic"]))
    assert same_network(log["gated_config"], generic.card.training["network_config"])
    mine = _export_cli(tmp_path / "model", out)
    assert mine.card.ensemble is not None and len(mine.card.ensemble.members) == 3
    # The version is "cnn-ppo-<export date>-<sha256 prefix>": the date is the day of the export,
    # so the graph's identity is its sha256.
    if all(log["kept_init"]):
        # validation kept the shipped weights in every member (never worse than the start):
        # the same graph, so the same bytes and the same version hash
        assert mine.card.onnx_sha256 == generic.card.onnx_sha256
        assert mine.version.rsplit("-", 1)[1] == generic.version.rsplit("-", 1)[1]
    else:
        assert mine.card.onnx_sha256 != generic.card.onnx_sha256
    settings = Settings(
        model_path=tmp_path / "model" / "cnn_ppo_actor.onnx",
        redis_url=None,
        database_url=f"sqlite:///{tmp_path / 'vts.sqlite3'}",
    )
    with TestClient(create_app(settings), raise_server_exceptions=True) as client:
        ingest(client, reports(MMSI, 11 * 60, every_min=3, sog=9.0, cog=40.0))
        body = client.get(f"/v1/vessels/{MMSI}/forecast").json()
    assert body["method"] == "cnn-ppo" and body["model_version"] == mine.version
    assert len(body["points"]) == 4
    assert all(np.isfinite([p["lat"], p["lon"], p["radius90_km"]]).all() for p in body["points"])


def test_unused_inputs_are_named_in_the_sidecar_and_survive_fine_tuning_loads(
    tmp_path: Path,
) -> None:
    """A network that does not read the turn rate (the full preset's ``UNUSED_INPUTS``): the
    sidecar names the column, the graph ignores it, and ``--init``'s loader keeps it unread."""
    turn = INPUT_NAMES.index("turn_right")
    members = []
    for seed in range(3):
        member = _member(seed)
        config = dataclasses.replace(member.config, ablate_state=(turn,))
        masked = GatedActor(config)
        masked.load_state_dict(
            {k: v for k, v in member.state_dict().items() if k != "encoder.state_mask"},
            strict=False,
        )
        members.append(masked.eval())
    path = tmp_path / "m" / "cnn_ppo_actor.onnx"
    card = export_gated_actor(
        EnsembleActor(members, "median"),
        path,
        feature_config=CONFIG,
        delta_km=2.0,
        dataset_manifest_hash="a" * 64,
        training={"preset": "test", "network_config": members[0].config.to_dict()},
        metrics={},
    )
    assert card.state_input is not None and card.state_input.unused == ["turn_right"]
    maps, state, priors = random_valid_inputs(CONFIG, 16, seed=4)
    other = state.copy()
    other[:, turn] += 5.0
    np.testing.assert_array_equal(
        gated_onnx_outputs(path, maps, state, priors), gated_onnx_outputs(path, maps, other, priors)
    )
    loaded, _ = load_onnx_members(path)
    assert all(m.config.ablate_state == (turn,) for m in loaded)
    with torch.no_grad():
        a, b = (
            loaded[0](*(torch.from_numpy(x) for x in (maps, s, priors))).numpy()
            for s in (state, other)
        )
    np.testing.assert_array_equal(a, b)


def test_the_exported_ensemble_stacks_its_members_and_loads_back_either_way(
    tmp_path: Path,
) -> None:
    """``vts export`` writes a seed ensemble as one FusedEnsemble graph (2 convolutions for 3
    members, not 6) with the ensemble's moves; the loader of ``vts train --init`` gives back
    the same members from it and from a graph of the members side by side (the shipped
    exports before 2026-12-17)."""
    members = [_member(s) for s in range(3)]
    ensemble = EnsembleActor(members, "median").eval()
    maps, state, priors = random_valid_inputs(CONFIG, 32, seed=5)
    inputs = [torch.from_numpy(a) for a in (maps, state, priors)]
    with torch.no_grad():
        want = ensemble.move(*inputs).numpy()
        fused = FusedEnsemble(members, "median").eval()
        np.testing.assert_allclose(fused.move(*inputs).numpy(), want, atol=1e-5)
    convs = {}
    network = {"network_config": members[0].config.to_dict()}
    for fuse in (True, False):
        path = tmp_path / str(fuse) / "cnn_ppo_actor.onnx"
        _export(ensemble, path, training={"preset": "test", **network})
        if not fuse:  # the same sidecar over the graph of an earlier export
            export_gated_onnx(ensemble, path, fuse=False)
            card = json.loads(sidecar_path(path).read_text())
            card["onnx_sha256"] = sha256_file(path)
            sidecar_path(path).write_text(json.dumps(card))
        convs[fuse] = sum(n.op_type == "Conv" for n in onnx.load(str(path)).graph.node)
        np.testing.assert_allclose(gated_onnx_outputs(path, maps, state, priors), want, atol=1e-4)
        loaded, _ = load_onnx_members(path)
        with torch.no_grad():
            for got, member in zip(loaded, members, strict=True):
                np.testing.assert_allclose(got(*inputs).numpy(), member(*inputs).numpy(), atol=1e-5)
    assert convs == {True: 2, False: 6}
    # Members of different sizes (runs combined by `vts export --run A --run B`) do not stack:
    # the export writes them side by side, and the graph still gives the ensemble's moves.
    wider = GatedActor(dataclasses.replace(members[0].config, hidden=24)).eval()
    mixed = EnsembleActor([*members[:2], wider], "median").eval()
    assert not FusedEnsemble.can_fuse(mixed.members) and FusedEnsemble.can_fuse(members)
    path = tmp_path / "mixed" / "cnn_ppo_actor.onnx"
    _export(mixed, path)
    assert sum(n.op_type == "Conv" for n in onnx.load(str(path)).graph.node) == 6
    with torch.no_grad():
        want = mixed.move(*inputs).numpy()
    np.testing.assert_allclose(gated_onnx_outputs(path, maps, state, priors), want, atol=1e-4)


def test_vts_train_with_the_evidence_gate_trains_exports_and_fine_tunes_it(
    ensemble_run: tuple[Path, Path], tmp_path: Path
) -> None:
    """``vts train --evidence-gate 10`` as a user runs it: the run's network carries the term,
    ``vts export`` serves it, and ``--init`` of the exported graph reads its weights back."""
    ds_root, _ = ensemble_run
    log = _train_smoke(ds_root, tmp_path / "run", "--evidence-gate", "10", "--skip-ablations")
    assert log["gated_config"]["evidence_gate"] == 10.0
    policy = _export_cli(tmp_path / "model", tmp_path / "run")
    assert policy.card.training["network_config"]["evidence_gate"] == 10.0
    # the full preset's form: the holding priors only, as a boost
    assert policy.card.training["network_config"]["evidence_hold_only"] is True
    assert policy.card.training["network_config"]["evidence_boost_only"] is True
    (actor,), _ = load_onnx_members(tmp_path / "model" / "cnn_ppo_actor.onnx")
    assert actor.config.evidence_hold_only and actor.config.evidence_boost_only
    trained, _ = load_gated_actor(tmp_path / "run" / "actor.pt")
    torch.testing.assert_close(actor.evidence_weight, trained.evidence_weight)
    maps, state, priors = random_valid_inputs(CONFIG, 8, seed=5)
    with torch.no_grad():
        want = trained(*(torch.from_numpy(a) for a in (maps, state, priors))).numpy()
    np.testing.assert_allclose(
        gated_onnx_outputs(policy.model_path, maps, state, priors), want, atol=1e-4
    )
