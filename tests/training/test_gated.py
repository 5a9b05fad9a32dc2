"""The gated CNN-PPO actor: ONNX against PyTorch, training inputs equal to serving inputs, the
time split, the window stride, mirror augmentation, and the PPO environment's observations."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from service.core.features import FeatureConfig, build_features
from service.core.state import (
    BACKTEST_METHODS,
    FINE_POINTS,
    INPUT_NAMES,
    STATE_NAMES,
    fine_track,
)
from tests.training.cnn_ppo_data import build_dataset
from tests.training.helpers import TEST_CARD
from training.commands.train import ablated, make_preset
from training.data.dataset import (
    ORIGIN,
    Dataset,
    make_windows,
    time_split_windows,
    window_fine_tracks,
)
from training.model.augment import reflect_windows
from training.model.export import (
    export_gated_actor,
    gated_onnx_outputs,
    random_valid_inputs,
)
from training.model.gated import (
    GatedSupervisedConfig,
    GatedSupervisedResult,
    StateVoyageEnv,
    ValidationScore,
    gate_logit_penalty,
    gated_horizon_errors_km,
    mirror_batch,
    prior_policy,
    prior_rmse_km,
    train_supervised_gated,
    window_states,
)
from training.model.networks import GatedActor, GatedConfig, unpack_obs

torch.set_num_threads(1)
CONFIG = FeatureConfig(grid_n=16, prior="none")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return build_dataset(tmp_path_factory.mktemp("gated"))


def _trained_looking(seed: int = 0) -> GatedActor:
    torch.manual_seed(seed)
    actor = GatedActor(GatedConfig(correction_km=3.0))
    with torch.no_grad():
        actor.gate_head.weight.normal_(0.0, 0.5)
        actor.correction_head.weight.normal_(0.0, 0.5)
    return actor.eval()


def test_onnx_runtime_matches_pytorch_for_the_gated_actor(tmp_path: Path) -> None:
    actor = _trained_looking()
    path = tmp_path / "cnn_ppo_actor.onnx"
    card = export_gated_actor(
        actor,
        path,
        feature_config=CONFIG,
        **TEST_CARD,
    )
    assert card.state_input is not None
    assert [c.name for c in card.state_input.columns] == list(INPUT_NAMES)
    for batch in (1, 7, 300):
        maps, state, priors = random_valid_inputs(CONFIG, batch, seed=batch)
        got = gated_onnx_outputs(path, maps, state, priors)
        with torch.no_grad():
            want = actor(torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors))
            weights, correction = actor.parts(
                torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors)
            )
        assert got.shape == (batch, 2)
        assert float(want.abs().max()) > 1.0  # not a comparison of zeros
        assert float(correction.abs().max()) > 0.1  # the learnt correction is active
        assert float(weights.max(dim=1).values.min()) < 0.99  # the gate is not saturated
        torch.testing.assert_close(torch.from_numpy(got), want, atol=1e-5, rtol=0)


def test_fine_tracks_of_training_windows_equal_the_services_fine_track(dataset: Dataset) -> None:
    w = dataset.train.subset(np.arange(0, len(dataset.train), 97))
    lat, lon = window_fine_tracks(dataset.points, w)
    assert lat.shape == (len(w), FINE_POINTS)
    # the hourly window is every 12th fine point
    np.testing.assert_array_equal(lat[:, ::12], w.lat[:, : ORIGIN + 1])
    pts = dataset.points
    for i in range(0, len(w), 5):
        v = pts.filter(
            (pl.col("voyage_idx") == int(w.voyage_idx[i]))
            & (pl.col("t_s") <= int(w.t_s[i, ORIGIN]))
        )
        s_lat, s_lon = fine_track(v["t_s"].to_numpy(), v["lat"].to_numpy(), v["lon"].to_numpy())
        np.testing.assert_allclose(s_lat, lat[i], atol=1e-12)
        np.testing.assert_allclose(s_lon, lon[i], atol=1e-12)


def test_time_split_keeps_training_truth_before_the_test_period(dataset: Dataset) -> None:
    every = make_windows(dataset.points)
    train, test, cut = time_split_windows(every, 0.2)
    assert train.any() and test.any() and not (train & test).any()
    end = every.t_s[:, ORIGIN] + 3600 * every.n_future
    assert (end[train] < cut).all()
    assert (every.t_s[test, ORIGIN] >= cut).all()
    span = every.t_s[:, ORIGIN].max() - every.t_s[:, 0].min()
    assert cut == pytest.approx(every.t_s[:, ORIGIN].max() - 0.2 * span)


def test_the_full_preset_is_gated_with_a_stride_of_at_most_15_minutes() -> None:
    full = make_preset("full")
    assert full.gated is not None and full.feature.prior == "none"
    offsets = sorted(full.offsets_min)
    assert offsets[0] == 0 and max(np.diff([*offsets, 60])) <= 15


def test_ablate_names_columns_groups_and_rasters() -> None:
    cfg = ablated(GatedConfig(), ["backtest", "speed", "rasters"])
    names = {INPUT_NAMES[i] for i in cfg.ablate_state}
    assert names == {n for n in STATE_NAMES if n.startswith("backtest_")} | {"speed"}
    assert cfg.ablate_rasters
    with pytest.raises(SystemExit):
        ablated(GatedConfig(), ["no-such-input"])


def test_mirror_augmentation_equals_the_mirrored_windows_state(dataset: Dataset) -> None:
    w = dataset.train.subset(np.arange(0, len(dataset.train), 53))
    flip = np.ones(len(w), bool)
    mirrored = reflect_windows(w, flip, CONFIG)
    h = ORIGIN + 1
    maps = build_features(w.lat[:, :h], w.lon[:, :h], CONFIG).maps
    maps_m = build_features(mirrored.lat[:, :h], mirrored.lon[:, :h], CONFIG).maps
    state = torch.zeros(len(w), len(INPUT_NAMES))
    priors = torch.zeros(len(w), 3, 2)
    y = torch.zeros(len(w), 2)
    got, *_ = mirror_batch(torch.from_numpy(maps), state, priors, y, torch.from_numpy(flip))
    np.testing.assert_allclose(got.numpy(), maps_m, atol=1e-4)
    twice = mirror_batch(got, state, priors, y, torch.from_numpy(flip))[0]
    np.testing.assert_array_equal(twice.numpy(), maps)


def test_the_ppo_environment_packs_rasters_state_step_and_priors(dataset: Dataset) -> None:
    w = dataset.train.subset(np.arange(40))
    states = window_states(dataset.points, w, CONFIG)
    env = StateVoyageEnv(w, states, CONFIG, 3.0, num_envs=8, seed=0)
    obs = env.reset()
    cfg = GatedConfig()
    assert obs.shape == (8, cfg.obs_dim)
    maps, state, _ = unpack_obs(torch.from_numpy(obs), cfg)
    assert state[:, len(STATE_NAMES)].eq(1.0).all()  # step 1 of every episode
    np.testing.assert_array_equal(
        maps.numpy(), build_features(env._win_lat, env._win_lon, CONFIG).maps
    )
    result = env.step(np.zeros((8, 2)))
    _, state2, _ = unpack_obs(torch.from_numpy(result.obs), cfg)
    steps = state2[:, len(STATE_NAMES) :].argmax(dim=1).numpy()
    assert ((steps == 1) | result.done).all()


def test_correction_relative_to_speed_leaves_still_vessels_still_and_exports(
    tmp_path: Path,
) -> None:
    torch.manual_seed(3)
    actor = GatedActor(GatedConfig(correction_km=3.0, correction_speed_kmh=10.0))
    with torch.no_grad():
        actor.correction_head.weight.zero_()
        actor.correction_head.bias.fill_(1.0)  # a correction learnt on moving traffic
    actor.eval()
    maps, state, priors = random_valid_inputs(CONFIG, 4, seed=1)
    priors = np.zeros_like(priors)  # every prior stands still
    priors[2:, 0] = (0.0, 5.0)  # 5 km/h: half the bound
    priors[3:, 0] = (0.0, 30.0)  # fast: the full bound
    with torch.no_grad():
        _, corr = actor.parts(
            torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors)
        )
    full = float(np.tanh(1.0) * 3.0)
    np.testing.assert_allclose(corr.numpy()[:2], 0.0, atol=1e-6)
    np.testing.assert_allclose(corr.numpy()[2], 0.5 * full, rtol=1e-5)
    np.testing.assert_allclose(corr.numpy()[3], full, rtol=1e-5)
    path = tmp_path / "cnn_ppo_actor.onnx"
    export_gated_actor(
        actor,
        path,
        feature_config=CONFIG,
        **TEST_CARD,
    )
    got = gated_onnx_outputs(path, maps, state, priors)
    with torch.no_grad():
        want = actor(torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors))
    torch.testing.assert_close(torch.from_numpy(got), want, atol=1e-5, rtol=0)


def test_warm_start_options_train_and_score_on_the_judged_ratio(dataset: Dataset) -> None:
    w = dataset.train.subset(np.arange(0, len(dataset.train), 7))
    fit, val = w.subset(np.arange(len(w)) % 4 != 0), w.subset(np.arange(len(w)) % 4 == 0)
    fit_s, val_s = (window_states(dataset.points, x, CONFIG) for x in (fit, val))
    best = prior_rmse_km(val, val_s, CONFIG).min(axis=0)
    assert best.shape == (4,) and np.isfinite(best).all()
    config = GatedSupervisedConfig(
        rounds=1,
        epochs_per_round=1,
        batch_size=32,
        max_steps_per_epoch=2,
        raster_dropout=0.5,
        horizon_weighting="best_prior",
        val_metric="ratio",
        gate_logit_l2=0.1,
        correction_l2=0.5,
    )
    small = GatedConfig(c1_channels=4, c2_channels=8, hidden=8, state_hidden=8, fuse_hidden=8)
    result = train_supervised_gated(
        fit, fit_s, config, gated=small, feature_config=CONFIG, val=val, val_states=val_s
    )
    # the untrained actor blends the priors uniformly: its score is a ratio near 1, not km
    assert 0.5 < result.curve[0]["val_score_km"] < 3.0
    assert np.isfinite(result.val_score_km) and np.isfinite(result.delta_km)
    # the default min_epochs (3) is capped at a one-epoch round: its only epoch is picked
    assert config.min_epochs > config.epochs_per_round
    assert result.val_score_km == result.curve[1]["val_score_km"]


def test_the_gate_logit_penalty_centres_on_the_uniform_blend_or_on_the_heads_bias() -> None:
    bias = torch.tensor([1.0, -1.0, 0.5], requires_grad=True)
    weight = torch.zeros(3, 2, requires_grad=True)
    h = torch.randn(5, 2)
    logits = h @ weight.T + bias  # a gate whose vessel-dependent part is zero
    # mean: the bias alone is a departure from the uniform blend, and is penalised
    uniform = gate_logit_penalty(logits, bias, "mean")
    assert float(uniform) == pytest.approx(float(((bias - bias.mean()) ** 2).mean()))
    # bias: a gate that only gives the head's own blend costs nothing, and the bias is free
    own = gate_logit_penalty(logits, bias, "bias")
    assert float(own) == pytest.approx(0.0, abs=1e-12)
    (grad,) = torch.autograd.grad(gate_logit_penalty(logits + h[:, :1], bias, "bias"), bias)
    assert torch.allclose(grad, torch.zeros(3))
    with pytest.raises(ValueError, match="gate_logit_centre"):
        GatedSupervisedConfig(gate_logit_centre="median")


def test_min_epochs_keeps_the_early_epochs_from_being_picked(dataset: Dataset) -> None:
    """``min_epochs``: neither the untrained blend nor the first round's early epochs can be
    the warm start's checkpoint (a member stopped after one epoch is an under-trained model)."""
    w = dataset.train.subset(np.arange(0, len(dataset.train), 7))
    fit, val = w.subset(np.arange(len(w)) % 4 != 0), w.subset(np.arange(len(w)) % 4 == 0)
    fit_s, val_s = (window_states(dataset.points, x, CONFIG) for x in (fit, val))
    small = GatedConfig(c1_channels=4, c2_channels=8, hidden=8, state_hidden=8, fuse_hidden=8)
    config = GatedSupervisedConfig(
        rounds=1, epochs_per_round=3, batch_size=32, max_steps_per_epoch=2, min_epochs=3
    )
    result = train_supervised_gated(
        fit, fit_s, config, gated=small, feature_config=CONFIG, val=val, val_states=val_s
    )
    scores = [c["val_score_km"] for c in result.curve]
    assert len(scores) == 4  # the untrained blend and three epochs (no early stop before 3)
    assert result.val_score_km == scores[3]  # the only epoch that may be picked


def test_the_worst_group_score_is_the_largest_ratio_of_any_group(dataset: Dataset) -> None:
    """``worst_ratio`` scores each group of validation windows (e.g. each source file) by RMSE
    over its own best prior and keeps the worst; ``ratio`` is the same over all windows."""
    w = dataset.train.subset(np.arange(0, len(dataset.train), 5))
    states = window_states(dataset.points, w, CONFIG)
    groups = np.where(np.arange(len(w)) % 3 == 0, "a", "b")
    cv = prior_policy(0)

    def by_hand(mask: np.ndarray) -> float:
        errs = gated_horizon_errors_km(cv, w.subset(mask), states.subset(mask), CONFIG)
        best = np.min(
            [
                np.sqrt(np.nanmean(gated_horizon_errors_km(
                    prior_policy(k), w.subset(mask), states.subset(mask), CONFIG
                ) ** 2, axis=0))
                for k in range(3)
            ],
            axis=0,
        )  # fmt: skip
        return float(np.nanmean(np.sqrt(np.nanmean(errs**2, axis=0)) / best))

    worst = ValidationScore("worst_ratio", w, states, CONFIG, groups=groups)(cv)
    per_group = [by_hand(groups == g) for g in ("a", "b")]
    assert worst == pytest.approx(max(per_group), rel=1e-9)
    everyone = np.ones(len(w), np.bool_)
    assert ValidationScore("ratio", w, states, CONFIG, groups=groups)(cv) == pytest.approx(
        by_hand(everyone), rel=1e-9
    )
    assert ValidationScore("worst_ratio", w, states, CONFIG)(cv) == pytest.approx(
        by_hand(everyone), rel=1e-9
    )  # no groups: one group
    with pytest.raises(AssertionError, match="unknown validation metric"):
        ValidationScore("median", w, states, CONFIG)


def test_thinned_fine_tracks_are_what_the_service_builds_from_sparser_reports() -> None:
    """``thin_fine_tracks``: a share of the rows keeps every k-th point back from the origin and
    interpolates the rest, which is ``fine_track`` of only those reports."""
    from training.model.gated import thin_fine_tracks

    rng = np.random.default_rng(3)
    t = 300.0 * np.arange(FINE_POINTS)
    lat = 40.0 + 0.01 * np.sin(t / 3000.0)[None, :].repeat(200, axis=0)
    lon = -179.99 + 0.002 * t[None, :].repeat(200, axis=0) / 300.0  # crosses 180 deg
    lon = (lon + 180.0) % 360.0 - 180.0
    got_lat, got_lon = thin_fine_tracks(lat, lon, rng, share=0.5, steps=(3,))
    changed = np.flatnonzero(np.any(got_lat != lat, axis=1))
    assert 70 < changed.size < 130, "about half of the rows are thinned"
    untouched = np.setdiff1d(np.arange(200), changed)
    assert np.array_equal(got_lat[untouched], lat[untouched])
    kept = np.unique(np.r_[0, np.arange(FINE_POINTS - 1, -1, -3)])
    row = changed[0]
    want_lat, want_lon = fine_track(t[kept], lat[row, kept], lon[row, kept])
    np.testing.assert_allclose(got_lat[row], want_lat, atol=1e-9)
    np.testing.assert_allclose(got_lon[row], want_lon, atol=1e-9)
    assert np.array_equal(got_lat[row, kept], lat[row, kept])
    assert np.all(np.abs(got_lon) <= 180.0)
    # a straight, steady track is its own thinning
    straight = 40.0 + 1e-4 * t[None, :].repeat(4, axis=0)
    same, _ = thin_fine_tracks(straight, straight * 0 - 70.0, rng, share=1.0)
    np.testing.assert_allclose(same, straight, atol=1e-9)


def _northbound_voyage() -> tuple[np.ndarray, pl.DataFrame, pl.DataFrame]:
    """13 h of per-minute points of voyage 7 sailing north at 10 kn (reported SOG/COG), and the
    same points as voyage 8 (which an augmentation of voyage 7 must leave alone)."""
    t = np.arange(0, 13 * 3600 + 1, 60, dtype=np.int64) + 1_593_475_200
    points = pl.DataFrame(
        {
            "voyage_idx": np.full(t.size, 7, np.int32),
            "voyage_id": ["f/7"] * t.size,
            "mmsi": np.full(t.size, 366_000_001, np.int64),
            "t_s": t,
            "lat": 40.0 + np.arange(t.size) * 1e-3,
            "lon": np.full(t.size, -70.0),
            "sog_kn": np.full(t.size, 10.0),
            "cog_deg": np.full(t.size, 10.0),
        }
    )
    return t, points, points.with_columns(pl.lit(8, pl.Int32).alias("voyage_idx"))


def test_reversed_voyages_sail_the_same_points_backwards_on_whole_minutes() -> None:
    from training.model.augment import REVERSED_VOYAGE_OFFSET, reversed_points

    t, points, other = _northbound_voyage()
    rev = reversed_points(pl.concat([points, other]), [7])
    assert rev.height == points.height and rev["voyage_idx"].unique().to_list() == [
        7 + REVERSED_VOYAGE_OFFSET
    ]
    assert rev["voyage_idx"].dtype == pl.Int32 and rev["voyage_id"][0] == "f/7/reversed"
    np.testing.assert_array_equal(rev["t_s"].to_numpy(), t)  # the same whole minutes
    np.testing.assert_array_equal(rev["lat"].to_numpy(), points["lat"].to_numpy()[::-1])
    np.testing.assert_allclose(rev["cog_deg"].to_numpy(), 190.0)


def test_warped_voyages_sail_the_same_path_at_another_speed() -> None:
    """A voyage at factor 2 covers its path in half the minutes (every other point, exactly on a
    per-minute track), SOG doubles, COG stays; factors come per voyage, reproducibly."""
    from training.model.augment import WARPED_VOYAGE_OFFSET, warp_factors, warped_points

    t, points, other = _northbound_voyage()
    fast = warped_points(pl.concat([points, other]), [7], [2.0])
    assert fast["voyage_idx"].unique().to_list() == [7 + WARPED_VOYAGE_OFFSET]
    assert fast["voyage_idx"].dtype == pl.Int32 and fast.height == (t.size - 1) // 2 + 1
    np.testing.assert_array_equal(fast["t_s"].to_numpy(), t[: fast.height])  # whole minutes
    np.testing.assert_allclose(fast["lat"].to_numpy(), points["lat"].to_numpy()[::2], atol=1e-9)
    np.testing.assert_allclose(fast["sog_kn"].to_numpy(), 20.0)
    np.testing.assert_allclose(fast["cog_deg"].to_numpy(), 10.0)
    slow = warped_points(points, [7], [0.5])
    assert slow.height == 2 * (t.size - 1) + 1  # twice the minutes, halfway points between
    np.testing.assert_allclose(slow["lat"].to_numpy()[1], 40.0 + 0.5e-3, atol=1e-9)
    f = warp_factors(np.arange(200), 1.6, seed=3)
    assert ((f >= 1 / 1.6) & (f <= 1.6)).all() and (f < 1).any() and (f > 1).any()
    np.testing.assert_array_equal(f, warp_factors(np.arange(200), 1.6, seed=3))
    slower = warp_factors(np.arange(200), 1.6, seed=3, slower_only=True)
    assert ((slower >= 1 / 1.6) & (slower <= 1.0)).all()


def test_raster_dropout_zeroes_some_samples_rasters_in_training_only() -> None:
    """With raster_dropout 1 every training sample's rasters are held at zero (the features equal
    those of zero maps); in eval mode (the served graph) the rasters are always read."""
    torch.manual_seed(0)
    config = GatedConfig(in_channels=10, grid_n=16, state_dim=len(INPUT_NAMES), dropout=0.0)
    always = GatedActor(dataclasses.replace(config, raster_dropout=1.0))
    maps = torch.rand(4, 10, 16, 16)
    state = torch.rand(4, len(INPUT_NAMES))
    always.train()
    dropped = always.encoder(maps, state)
    zero = always.encoder(torch.zeros_like(maps), state)
    torch.testing.assert_close(dropped, zero)
    always.eval()
    assert not torch.allclose(always.encoder(maps, state), zero)


def _one_row_per_step(state: np.ndarray) -> None:
    """Make row ``k`` of ``state`` (4 rows) forecast step ``k + 1`` (its step one-hot)."""
    for k in range(4):
        state[k, len(STATE_NAMES) :] = 0.0
        state[k, len(STATE_NAMES) + k] = 1.0


def _assert_export_matches(
    actor: GatedActor, tmp_path: Path, maps: np.ndarray, state: np.ndarray, priors: np.ndarray
) -> None:
    """The exported graph moves as ``actor`` does on these inputs."""
    path = tmp_path / "cnn_ppo_actor.onnx"
    export_gated_actor(actor, path, feature_config=CONFIG, **TEST_CARD)
    got = gated_onnx_outputs(path, maps, state, priors)
    with torch.no_grad():
        move = actor(torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors))
    torch.testing.assert_close(torch.from_numpy(got), move, atol=1e-5, rtol=0)


def test_the_evidence_term_weights_the_priors_by_their_back_test_in_the_vessels_window(
    tmp_path: Path,
) -> None:
    """``GatedConfig.evidence_gate``: each prior's logit gets ``-w_k`` times its own back-test
    column at forecast step ``k`` (the 3 h column from step 3 on); with a silent head the gate
    is the softmax of that alone, it is in the exported graph, and a configuration saved before
    the field existed loads without it."""
    actor = GatedActor(GatedConfig(evidence_gate=10.0))
    with torch.no_grad():
        actor.gate_head.weight.zero_()
        actor.evidence_weight.copy_(torch.tensor([1.0, 0.8, 0.6, 0.4]))  # w_k = 10, 8, 6, 4
    actor.eval()
    maps, state, priors = random_valid_inputs(CONFIG, 4, seed=2)
    bt = np.zeros((4, 4), np.float32)  # [step, prior] back-test values written below
    _one_row_per_step(state)
    for k in range(4):
        for p, method in enumerate(BACKTEST_METHODS):
            for h in (1, 2, 3):
                state[k, INPUT_NAMES.index(f"backtest_{method}_{h}h")] = 0.05 * (p + h)
            bt[k, p] = state[k, INPUT_NAMES.index(f"backtest_{method}_{min(k + 1, 3)}h")]
    bt[:, 2] = 0.0  # stay-put would have been right every time
    for k in range(4):
        state[k, INPUT_NAMES.index(f"backtest_sp_{min(k + 1, 3)}h")] = 0.0
    with torch.no_grad():
        weights, _ = actor.parts(
            torch.from_numpy(maps), torch.from_numpy(state), torch.from_numpy(priors)
        )
    w = np.array([10.0, 8.0, 6.0, 4.0], np.float32)[:, None]
    want = np.exp(-w * bt) / np.exp(-w * bt).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(weights.numpy(), want, rtol=1e-5)
    assert (weights.argmax(dim=1) == 2).all()
    _assert_export_matches(actor, tmp_path, maps, state, priors)
    old = {k: v for k, v in GatedConfig().to_dict().items() if k != "evidence_gate"}
    before = GatedActor(GatedConfig.from_dict(old))
    assert before.evidence(torch.from_numpy(state)) is None
    assert not any("evidence" in name for name in before.state_dict())


def test_the_evidence_term_can_act_on_the_first_steps_only(tmp_path: Path) -> None:
    """``GatedConfig.evidence_steps``: the evidence term acts on forecast steps
    ``1..evidence_steps`` and later steps read the head's logits alone; one weight per acting
    step, in the exported graph; a configuration saved before the field acts on every step."""
    actor = GatedActor(GatedConfig(evidence_gate=10.0, evidence_steps=1))
    assert tuple(actor.evidence_weight.shape) == (1,)
    actor.eval()
    maps, state, priors = random_valid_inputs(CONFIG, 4, seed=3)
    _one_row_per_step(state)
    s = torch.from_numpy(state)
    term = actor.evidence(s)
    assert term is not None
    first = [INPUT_NAMES.index(f"backtest_{m}_1h") for m in BACKTEST_METHODS]
    want = -10.0 * s[0, first]
    torch.testing.assert_close(term[0], want, rtol=1e-5, atol=1e-6)
    assert torch.equal(term[1:], torch.zeros_like(term[1:]))  # steps 2-4: no evidence
    _assert_export_matches(actor, tmp_path, maps, state, priors)
    old = {k: v for k, v in GatedConfig(evidence_gate=10.0).to_dict().items()}
    del old["evidence_steps"]
    assert GatedConfig.from_dict(old).evidence_steps == 4


@pytest.mark.parametrize("boost_only", [False, True])
def test_the_evidence_term_can_act_on_the_holding_priors_only(
    tmp_path: Path, boost_only: bool
) -> None:
    """``GatedConfig.evidence_hold_only``: stay-put and the centroid get ``-w_k`` times their
    back-test minus the better of constant velocity's and dead reckoning's; those two get 0 (the
    head blends them); ``evidence_boost_only``: that difference only where it is negative (a
    boost, never a cut); the same in the exported graph."""
    config = GatedConfig(
        evidence_gate=10.0, evidence_hold_only=True, evidence_boost_only=boost_only
    )
    actor = GatedActor(config)
    actor.eval()
    maps, state, priors = random_valid_inputs(CONFIG, 4, seed=4)
    _one_row_per_step(state)
    s = torch.from_numpy(state)
    term = actor.evidence(s)
    assert term is not None
    for k in range(4):
        col = {
            m: s[k, INPUT_NAMES.index(f"backtest_{m}_{min(k + 1, 3)}h")] for m in BACKTEST_METHODS
        }
        best = torch.minimum(col["cv"], col["dr"])
        sp, ct = col["sp"] - best, col["ct"] - best
        if boost_only:
            sp, ct = sp.clamp(max=0.0), ct.clamp(max=0.0)
        want = torch.stack([0 * best, 0 * best, -10 * sp, -10 * ct])
        torch.testing.assert_close(term[k], want, rtol=1e-5, atol=1e-6)
    if boost_only:
        assert (term >= 0).all()
        # some rows of the random state have a holding prior behind the moving ones: cut to 0
        assert (term == 0).sum() > 8
    _assert_export_matches(actor, tmp_path, maps, state, priors)


def test_weight_averaging_returns_the_mean_of_the_epochs_past_min_epochs(
    dataset: Dataset,
) -> None:
    """``weight_average``: the warm start's actor is the mean of the weights after each epoch
    past ``min_epochs`` (one such epoch: that epoch's weights, bit for bit), scored on
    validation as the curve's last entry."""
    w = dataset.train.subset(np.arange(0, len(dataset.train), 7))
    fit, val = w.subset(np.arange(len(w)) % 4 != 0), w.subset(np.arange(len(w)) % 4 == 0)
    fit_s, val_s = (window_states(dataset.points, x, CONFIG) for x in (fit, val))
    small = GatedConfig(c1_channels=4, c2_channels=8, hidden=8, state_hidden=8, fuse_hidden=8)

    def run(epochs: int, average: bool) -> GatedSupervisedResult:
        config = GatedSupervisedConfig(
            rounds=1,
            epochs_per_round=epochs,
            batch_size=32,
            max_steps_per_epoch=2,
            min_epochs=epochs,
            weight_average=average,
        )
        return train_supervised_gated(
            fit, fit_s, config, gated=small, feature_config=CONFIG, val=val, val_states=val_s
        )

    one, one_avg = run(1, False), run(1, True)
    for a, b in zip(one.actor.parameters(), one_avg.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    assert one_avg.val_score_km == one.val_score_km == one_avg.curve[-1]["val_score_km"]
    # min_epochs = 3 of 3: only the last epoch is past it, so again that epoch's weights; with
    # min_epochs 1 the mean of all three differs from each
    three = run(3, True)
    assert three.val_score_km == three.curve[-1]["val_score_km"]
    config = GatedSupervisedConfig(
        rounds=1, epochs_per_round=3, batch_size=32, max_steps_per_epoch=2, min_epochs=1,
        weight_average=True,
    )  # fmt: skip
    mean = train_supervised_gated(
        fit, fit_s, config, gated=small, feature_config=CONFIG, val=val, val_states=val_s
    )
    assert len(mean.curve) == 5  # the untrained blend, three epochs, the average
    assert mean.val_score_km == mean.curve[-1]["val_score_km"]
    assert mean.val_score_km not in [c["val_score_km"] for c in mean.curve[:-1]]
