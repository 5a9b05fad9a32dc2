"""Voyage segmentation: gap splits, vessel boundaries, stable ids, the 12 h rule."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.training.helpers import make_fixes
from training.data.voyages import long_voyages, segment_voyages


def test_a_gap_over_one_hour_splits_and_one_of_exactly_one_hour_does_not() -> None:
    t = [0, 600, 1200, 1200 + 3600, 1200 + 3600 + 3601, 1200 + 3600 + 3601 + 60]
    fixes = make_fixes(t, [40.0] * 6, [-70.0] * 6)
    voyages = segment_voyages(fixes)
    assert voyages.start.tolist() == [0, 4]
    assert voyages.stop.tolist() == [4, 6]
    assert voyages.start_s.tolist() == [0, 8401]
    assert voyages.end_s.tolist() == [4800, 8461]
    assert voyages.n_fixes.tolist() == [4, 2]


def test_each_vessel_starts_its_own_voyage() -> None:
    fixes = make_fixes(
        [0, 60, 0, 60], [40.0] * 4, [-70.0] * 4, mmsi=[111111111] * 2 + [222222222] * 2
    )
    voyages = segment_voyages(fixes)
    assert voyages.mmsi.tolist() == [111111111, 222222222]
    assert voyages.start.tolist() == [0, 2]


def test_voyage_ids_are_stable_and_name_source_vessel_and_start() -> None:
    t0 = 1_593_482_875  # 2020-06-30T02:07:55Z
    fixes = make_fixes([t0, t0 + 60, t0 + 7260], [40.0] * 3, [-70.0] * 3, mmsi=367697580)
    ids = segment_voyages(fixes).ids("US_coastal_2020_06_30")
    assert ids == [
        "US_coastal_2020_06_30/367697580/20200630T020755Z",
        "US_coastal_2020_06_30/367697580/20200630T040855Z",
    ]
    # The id of the second voyage does not depend on the first being there.
    later = segment_voyages(make_fixes([t0 + 7260], [40.0], [-70.0], mmsi=367697580))
    assert later.ids("US_coastal_2020_06_30") == ids[1:]


def test_only_voyages_of_at_least_12_hours_are_long() -> None:
    t = np.concatenate(
        [np.arange(0, 12 * 3600 + 1, 600), 50_000 + 3601 + np.arange(0, 12 * 3600, 600)]
    )
    fixes = make_fixes(t, np.full(t.size, 40.0), np.full(t.size, -70.0))
    voyages = segment_voyages(fixes)
    assert len(voyages) == 2
    assert long_voyages(voyages, 12.0).tolist() == [True, False]
    assert long_voyages(voyages, 11.0).tolist() == [True, True]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.integers(1, 7200)), min_size=1, max_size=80))
def test_voyages_partition_the_fixes_with_no_gap_inside_and_a_gap_between(
    steps: list[tuple[int, int]],
) -> None:
    vessel = np.sort(np.array([s[0] for s in steps]))
    t = np.cumsum([s[1] for s in steps]).astype(np.int64)
    fixes = make_fixes(t, np.full(t.size, 40.0), np.full(t.size, -70.0), mmsi=vessel + 100_000_000)
    voyages = segment_voyages(fixes)
    assert voyages.start[0] == 0 and voyages.stop[-1] == t.size
    np.testing.assert_array_equal(voyages.start[1:], voyages.stop[:-1])
    for a, b in zip(voyages.start, voyages.stop, strict=True):
        assert np.all(np.diff(t[a:b]) <= 3600)
        assert np.unique(vessel[a:b]).size == 1
    for prev_stop, nxt in zip(voyages.stop[:-1], voyages.start[1:], strict=True):
        same_vessel = vessel[prev_stop - 1] == vessel[nxt]
        assert not same_vessel or t[nxt] - t[prev_stop - 1] > 3600
