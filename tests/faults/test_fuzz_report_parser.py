"""Hypothesis fuzz of the report parser (``service.report_validation.clean_report``).

Any input either raises InvalidReportError (never another exception) or yields a Fix that obeys
what the window store relies on: ranges, quantisation, absent sentinels, nothing in the future.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta, timezone

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.errors import InvalidReportError
from service.report_validation import DEG_SCALE, MAX_TIMESTAMP_S, clean_report

NOW_S = 1_700_000_000.0
MAX_FUTURE_S = 300.0

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
near_sentinel = st.sampled_from([91.0, 181.0, 102.3, 360.0, 511.0, -0.0, 90.0, 180.0, 30.0, 30.05])
numbers = st.one_of(any_float, near_sentinel, st.integers(-(10**12), 10**12).map(float))
maybe = st.one_of(st.none(), numbers)
zones = st.one_of(
    st.just(UTC),
    st.integers(-23 * 60 - 59, 23 * 60 + 59).map(lambda m: timezone(timedelta(minutes=m))),
)
stamps = st.one_of(
    st.datetimes(timezones=zones),
    st.datetimes(),  # naive: must be refused with a reason
    st.floats(NOW_S - 86_400 * 400, NOW_S + 3_600).map(lambda s: datetime.fromtimestamp(s, UTC)),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    mmsi=st.one_of(st.integers(-(2**63), 2**63), st.integers(100_000_000, 999_999_999)),
    timestamp=stamps,
    lat=st.one_of(numbers, st.floats(-90, 90)),
    lon=st.one_of(numbers, st.floats(-180, 180)),
    sog=maybe,
    cog=maybe,
    heading=maybe,
    vessel_type=st.one_of(st.none(), st.integers(-(2**40), 2**40)),
    nav_status=st.one_of(st.none(), st.integers(-100, 100)),
)
def test_clean_report_accepts_or_explains(
    mmsi: int,
    timestamp: datetime,
    lat: float,
    lon: float,
    sog: float | None,
    cog: float | None,
    heading: float | None,
    vessel_type: int | None,
    nav_status: int | None,
) -> None:
    try:
        fix = clean_report(
            mmsi=mmsi,
            timestamp=timestamp,
            lat=lat,
            lon=lon,
            sog=sog,
            cog=cog,
            heading=heading,
            vessel_type=vessel_type,
            nav_status=nav_status,
            now_s=NOW_S,
            max_future_s=MAX_FUTURE_S,
        )
    except InvalidReportError as exc:
        assert str(exc), "a rejection must say why"
        return
    assert 100_000_000 <= fix.mmsi <= 999_999_999
    assert 0 <= fix.t_s <= min(MAX_TIMESTAMP_S, NOW_S + MAX_FUTURE_S)
    assert -90 <= fix.lat_deg <= 90 and -180 <= fix.lon_deg <= 180
    assert abs(fix.lat_deg) != 91 and abs(fix.lon_deg) != 181
    assert math.isclose(fix.lat_deg * DEG_SCALE, round(fix.lat_deg * DEG_SCALE), abs_tol=1e-3)
    if fix.sog_kn is not None:
        assert 0 <= fix.sog_kn <= 30
    if fix.cog_deg is not None:
        assert 0 <= fix.cog_deg < 360
    if fix.heading_deg is not None:
        assert 0 <= fix.heading_deg <= 359
    if sog is not None and abs(sog - 102.3) < 1e-6:
        assert fix.sog_kn is None
    if heading == 511.0:
        assert fix.heading_deg is None
    if nav_status is not None:
        assert 0 <= nav_status <= 15
