"""``service.core.uncertainty``: situations, bins and the radius lookup on hand-built tables."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.ais import MAX_STEP_KM
from service.core.geodesy import from_local_km, haversine_km
from service.core.priors import STRAIGHTNESS_SLACK_KM
from service.core.uncertainty import (
    EVIDENCE,
    SCALE_FLOOR_KM,
    MethodCalibration,
    NormalisedCalibration,
    RadiusCalibration,
    Situation,
    bin_index,
    history_straightness,
    radius90_km,
    situation_of,
)


def _track(east_km_per_h: list[float]) -> tuple[np.ndarray, np.ndarray]:
    lat, lon = [40.0], [-70.0]
    for e in east_km_per_h:
        la, lo = from_local_km(np.array([lat[-1]]), np.array([lon[-1]]), np.array([e]), np.zeros(1))
        lat.append(float(la[0]))
        lon.append(float(lo[0]))
    return np.array([lat]), np.array([lon])


def test_situation_speed_and_backtest_known_answers() -> None:
    # 10 km/h east for two hours, then 4 km/h: constant velocity from 1 h ago was 6 km off.
    lat, lon = _track([10.0, 10.0, 4.0])
    s = situation_of(lat, lon, [3])
    assert s.speed_km_h[0] == pytest.approx(4.0, rel=1e-3)
    assert s.backtest_km[0] == pytest.approx(6.0, rel=1e-3)
    # One hour of history: no back-test; under an hour: the reported SOG (kn -> km/h).
    assert np.isnan(situation_of(lat, lon, [1]).backtest_km[0])
    s0 = situation_of(lat, lon, [0], sog_kn=[10.0])
    assert s0.speed_km_h[0] == pytest.approx(18.52) and np.isnan(s0.backtest_km[0])
    assert np.isnan(situation_of(lat, lon, [0], sog_kn=[np.nan]).speed_km_h[0])


def test_bins_with_unknown_last() -> None:
    got = bin_index(np.array([0.0, 0.99, 1.0, 7.9, 8.0, 100.0, np.nan]), [1.0, 8.0])
    assert got.tolist() == [0, 0, 1, 1, 2, 2, 3]


def _table() -> RadiusCalibration:
    # 4 speed bins (3 + unknown) x 4 back-test bins (3 + unknown); two horizons.
    cells: list[list[list[float] | None]] = [[None] * 4 for _ in range(4)]
    cells[0][0] = [1.0, 2.0]
    cells[2][2] = [30.0, 40.0]
    return RadiusCalibration(
        horizons_h=2,
        methods={
            "cnn-ppo": MethodCalibration(
                n=1000,
                radius90_km=[10.0, 20.0],
                by_speed=[[3.0, 4.0], None, [25.0, 35.0], None],
                by_cell=cells,
                n_by_cell=[[0] * 4 for _ in range(4)],
            )
        },
    )


def test_lookup_cell_then_speed_row_then_overall_then_bound() -> None:
    table = _table()
    situation = Situation(
        speed_km_h=np.array([0.1, 0.1, 20.0, 20.0, 3.0, np.nan]),
        backtest_km=np.array([0.1, 3.0, 6.0, np.nan, 1.0, np.nan]),
    )
    lat = np.full((6, 2), 40.1)
    lon = np.full((6, 2), -70.0)
    origin_lat, origin_lon = np.full(6, 40.0), np.full(6, -70.0)
    r = radius90_km(table, "cnn-ppo", situation, lat, lon, origin_lat, origin_lon)
    bound = MAX_STEP_KM * np.arange(1, 3) + haversine_km(40.0, -70.0, 40.1, -70.0)
    np.testing.assert_allclose(r[0], [1.0, 2.0])  # its cell
    np.testing.assert_allclose(r[1], [3.0, 4.0])  # thin cell: the speed row
    np.testing.assert_allclose(r[2], [30.0, 40.0])
    np.testing.assert_allclose(r[3], [25.0, 35.0])  # unknown back-test: the speed row
    np.testing.assert_allclose(r[4], [10.0, 20.0])  # thin cell and row: overall
    np.testing.assert_allclose(r[5], bound)  # unknown speed, no data for it: the 30 kn bound
    # A method the table lacks, and no table at all: the bound.
    for t, m in ((table, "dead-reckoning"), (None, "cnn-ppo")):
        got = radius90_km(t, m, situation, lat, lon, origin_lat, origin_lon)
        np.testing.assert_allclose(got, np.tile(bound, (6, 1)))


def test_evidence_known_answers() -> None:
    # 10 h east: 2 km/h for 6 h, then 8 km/h for 4 h.
    lat, lon = _track([2.0] * 6 + [8.0] * 4)
    s = situation_of(lat, lon, [10])
    k = np.arange(1, 5)
    np.testing.assert_allclose(s.evidence_for("reach")[0], 8.0 * k, rtol=1e-3)
    np.testing.assert_allclose(s.evidence_for("reach_1h_x_k")[0], 8.0 * k, rtol=1e-3)
    # k-hour moves: 10 - k + 1 of them; RMS by hand.
    for h in k:
        speeds = [2.0] * 6 + [8.0] * 4
        moves = [sum(speeds[a : a + h]) for a in range(10 - h + 1)]
        want = np.sqrt(np.mean(np.square(moves)))
        assert s.evidence_for("move_rms")[0, h - 1] == pytest.approx(want, rel=1e-3)
    # Constant velocity from the hour before each earlier origin: wrong only across the change.
    for h in k:
        speeds = [2.0] * 6 + [8.0] * 4
        errs = [
            abs(sum(speeds[a + 1 : a + 1 + h]) - h * speeds[a]) for a in range(10 - h)
        ]  # the move of hour a repeated h times, against the h hours after it
        want = np.sqrt(np.mean(np.square(errs)))
        assert s.evidence_for("cv_backtest_rms")[0, h - 1] == pytest.approx(
            want, rel=1e-3, abs=1e-6
        )


def test_reach_straight_nearly_doubles_the_reach_on_passage_and_keeps_it_for_a_shuttle() -> None:
    # Straight east at 5 km/h: chord 50 km over a 50 km path (+ the 0.5 km slack).
    lat, lon = _track([5.0] * 10)
    s = situation_of(lat, lon, [10])
    np.testing.assert_allclose(
        s.evidence_for("reach_straight")[0],
        (1.0 + 50.0 / (50.0 + STRAIGHTNESS_SLACK_KM)) * s.evidence_for("reach")[0],
        rtol=1e-3,
    )
    # Out and back (5 h east, 5 h west): back where it started, straightness 0.
    lat, lon = _track([5.0] * 5 + [-5.0] * 5)
    s = situation_of(lat, lon, [10])
    straight = history_straightness(s.hist_lat_deg, s.hist_lon_deg, np.array([10.0]))
    assert straight[0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(s.evidence_for("reach_straight")[0], s.evidence_for("reach")[0])
    # Only the continuous history counts: back and forth for 6 h, then 4 h straight east.
    lat, lon = _track([5.0, -5.0] * 3 + [5.0] * 4)
    got = history_straightness(np.repeat(lat, 2, 0), np.repeat(lon, 2, 0), np.array([4.0, 10.0]))
    np.testing.assert_allclose(
        got,
        [20.0 / (20.0 + STRAIGHTNESS_SLACK_KM), 20.0 / (50.0 + STRAIGHTNESS_SLACK_KM)],
        rtol=1e-3,
    )


def test_evidence_reads_only_the_continuous_history() -> None:
    # The first six hours fast, then slow; with 4 h of history only the slow hours count.
    lat, lon = _track([20.0] * 6 + [3.0] * 4)
    s = situation_of(lat, lon, [4])
    np.testing.assert_allclose(s.evidence_for("reach")[0], 3.0 * np.arange(1, 5), rtol=1e-3)
    assert np.isnan(s.evidence_for("cv_backtest_rms")[0, 3])  # needs 5 h for 4 h ahead
    # Under an hour: no evidence at all (a single fix).
    s0 = situation_of(lat, lon, [0], sog_kn=[np.nan])
    for name in EVIDENCE:
        assert np.all(np.isnan(s0.evidence_for(name))), name


def _normalised_table() -> RadiusCalibration:
    table = _table()
    table.format_version = 2
    table.normalised = {
        "cnn-ppo": NormalisedCalibration(evidence="reach", quantile=[2.0, 1.0], n=500)
    }
    return table


def test_normalised_radius_is_quantile_times_floor_plus_evidence() -> None:
    table = _normalised_table()
    lat, lon = _track([2.0] * 6 + [8.0] * 4)
    lat, lon = np.repeat(lat, 3, axis=0), np.repeat(lon, 3, axis=0)
    s = situation_of(lat, lon, [10, 5, 2])  # 2 h: below min_history_h, the table applies
    f_lat, f_lon = lat[:, -1:].repeat(2, axis=1), lon[:, -1:].repeat(2, axis=1)
    r = radius90_km(table, "cnn-ppo", s, f_lat, f_lon, lat[:, -1], lon[:, -1])
    floor = SCALE_FLOOR_KM
    # q = (2, 1): 2 * (0.5 + 8) = 17, then 1 * (0.5 + 16) = 16.5 -> made non-decreasing: 17.
    np.testing.assert_allclose(r[0], [2.0 * (floor + 8.0), 2.0 * (floor + 8.0)], rtol=1e-3)
    np.testing.assert_allclose(r[1], r[0])  # 5 h of history: the same moves
    old = radius90_km(table.table_only(), "cnn-ppo", s, f_lat, f_lon, lat[:, -1], lon[:, -1])
    np.testing.assert_allclose(r[2], old[2])  # too short a history: the table as before
    assert np.all(np.diff(r, axis=1) >= 0)
    # A method without a normalised fit keeps its table / bound.
    got = radius90_km(table, "dead-reckoning", s, f_lat, f_lon, lat[:, -1], lon[:, -1])
    want = radius90_km(_table(), "dead-reckoning", s, f_lat, f_lon, lat[:, -1], lon[:, -1])
    np.testing.assert_allclose(got, want)


def test_a_format_1_sidecar_loads_and_serves_its_table() -> None:
    old_json = _table().model_dump(mode="json")
    del old_json["format_version"], old_json["normalised"]  # as written before format 2
    loaded = RadiusCalibration.model_validate(old_json)
    assert loaded.format_version == 1 and loaded.normalised == {}
    lat, lon = _track([2.0] * 10)
    s = situation_of(lat, lon, [10])
    f_lat, f_lon = lat[:, -1:].repeat(2, axis=1), lon[:, -1:].repeat(2, axis=1)
    np.testing.assert_allclose(
        radius90_km(loaded, "cnn-ppo", s, f_lat, f_lon, lat[:, -1], lon[:, -1]),
        radius90_km(_table(), "cnn-ppo", s, f_lat, f_lon, lat[:, -1], lon[:, -1]),
    )
    # And a format-2 table round-trips through JSON.
    table = _normalised_table()
    assert RadiusCalibration.model_validate_json(table.model_dump_json()) == table


def test_the_normalised_radius_never_exceeds_the_30_kn_bound() -> None:
    table = _normalised_table()
    table.normalised["cnn-ppo"].quantile = [50.0, 60.0]  # absurdly wide
    lat, lon = _track([20.0] * 10)
    s = situation_of(lat, lon, [10])
    f_lat, f_lon = lat[:, -1:].repeat(2, axis=1), lon[:, -1:].repeat(2, axis=1)
    r = radius90_km(table, "cnn-ppo", s, f_lat, f_lon, lat[:, -1], lon[:, -1])
    np.testing.assert_allclose(r[0], MAX_STEP_KM * np.arange(1, 3))  # the points sit at the origin


def test_resolved_table_is_built_once_per_table_and_read_only() -> None:
    from service.core.uncertainty import MethodCalibration, resolved_table

    table = MethodCalibration(
        n=50,
        radius90_km=[1.0, 2.0, 3.0, 4.0],
        by_speed=[None, [1.5, 2.5, 3.5, 4.5], None],
        by_cell=[[None, None], [[0.5, 1.0, 1.5, 2.0], None], [None, None]],
        n_by_cell=[[0, 0], [40, 0], [0, 0]],
    )
    first = resolved_table(table, 4)
    assert resolved_table(table, 4) is first  # cached
    assert not first.flags.writeable
    np.testing.assert_array_equal(first[1, 0], [0.5, 1.0, 1.5, 2.0])  # its own cell
    np.testing.assert_array_equal(first[1, 1], [1.5, 2.5, 3.5, 4.5])  # its speed row
    np.testing.assert_array_equal(first[0, 0], [1.0, 2.0, 3.0, 4.0])  # the overall radius
    assert np.isnan(first[2, 0]).all()  # the unknown-speed row without data of its own
    other = MethodCalibration(**table.model_dump())
    assert resolved_table(other, 4) is not first  # another table object: its own entry
    assert resolved_table(table, 2).shape == (3, 2, 2)
