"""Online cleaning of AIS position reports: the training pipeline's rules, one report at a time.

Two stages, each with a reason a client can act on:

1. :func:`clean_report` checks one report on its own: the ITU-R M.1371 "not available" sentinels
   (latitude 91 and longitude 181 reject the report; SOG 102.3 kn, COG 360 deg and heading 511 are
   accepted as *absent*), value ranges, non-finite numbers, SOG above the 30 kn cleaning limit and
   timestamps further ahead of the server clock than ``max_future_s``. It returns a :class:`Fix`
   quantised to what the window store keeps (whole seconds, 1e-7 deg, 0.1 kn, 0.1 deg).
2. :func:`implied_speed_violation` checks a fix against its neighbouring stored fixes (the one just
   before and the one just after it in time): a move implying more than 30 kn is a position jump.
   The window stores apply it while they insert (the Redis store runs the same rule in Lua).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Final

from service.core.ais import (
    COG_NOT_AVAILABLE_DEG,
    COURSE_FLIP_WINDOW_S,
    HEADING_NOT_AVAILABLE_DEG,
    LAT_NOT_AVAILABLE_DEG,
    LON_NOT_AVAILABLE_DEG,
    MAX_COURSE_CHANGE_DEG,
    MAX_SOG_KN,
    MMSI_MAX,
    MMSI_MIN,
    SOG_NOT_AVAILABLE_KN,
    NavigationStatus,
)
from service.core.geodesy import implied_speed_kn
from service.errors import InvalidReportError

#: Positions are kept to 1e-7 deg (about 1 cm; AIS resolves 1/600,000 deg).
DEG_SCALE: Final = 10_000_000
#: SOG and COG are kept in the AIS message's own 0.1 units.
TENTHS: Final = 10
#: Largest epoch second the window store can hold (unsigned 32 bit: 2106-02-07).
MAX_TIMESTAMP_S: Final = 2**32 - 1
#: Ship-and-cargo type codes accepted: ITU-R M.1371 0-99 and the USCG NAIS extension 1001-1025.
MAX_VESSEL_TYPE: Final = 1999
#: Implied speeds at or above this are reported as an instant move (a jump in no time).
INSTANT_MOVE_KN: Final = 1e8
#: Slack when comparing a value with an AIS sentinel sent as a float (102.3 is not exact in binary).
_SENTINEL_EPS: Final = 1e-6


@dataclass(frozen=True, slots=True)
class Fix:
    """One accepted position report, quantised to what the window store keeps.

    Attributes:
        mmsi: the vessel's nine-digit MMSI.
        t_s: report time, whole epoch seconds (UTC).
        lat_deg, lon_deg: WGS84 position, degrees, rounded to 1e-7 deg.
        sog_kn: speed over ground in knots (0.1 kn steps), None when not available.
        cog_deg: course over ground in degrees [0, 360) (0.1 deg steps), None when not available.
        heading_deg: true heading in whole degrees [0, 359], None when not available.
        vessel_type: ship-and-cargo type code, None when not reported.
        nav_status: ITU-R M.1371 navigational status 0-15, None when not reported.
    """

    mmsi: int
    t_s: int
    lat_deg: float
    lon_deg: float
    sog_kn: float | None = None
    cog_deg: float | None = None
    heading_deg: int | None = None
    vessel_type: int | None = None
    nav_status: int | None = None


def format_timestamp(t_s: float) -> str:
    """Epoch seconds as RFC 3339 UTC with a ``Z`` (``2020-06-30T02:07:55Z``)."""
    if float(t_s).is_integer():
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_s))
    moment = datetime.fromtimestamp(t_s, tz=UTC)
    if moment.microsecond:
        return moment.isoformat().replace("+00:00", "Z")
    return moment.strftime("%Y-%m-%dT%H:%M:%SZ")


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise InvalidReportError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _is(value: float, sentinel: float) -> bool:
    return abs(value - sentinel) < _SENTINEL_EPS


def clean_report(
    *,
    mmsi: int,
    timestamp: datetime,
    lat: float,
    lon: float,
    sog: float | None = None,
    cog: float | None = None,
    heading: float | None = None,
    vessel_type: int | None = None,
    nav_status: int | None = None,
    now_s: float,
    max_future_s: float,
) -> Fix:
    """Check one report on its own and return the :class:`Fix` the store keeps.

    ``timestamp`` must be timezone-aware; ``now_s`` is the server clock (epoch s) that
    ``max_future_s`` (s) is measured from.

    Raises:
        InvalidReportError: the report cannot be accepted; the message says which field and why.
    """
    if not MMSI_MIN <= mmsi <= MMSI_MAX:
        raise InvalidReportError(f"mmsi must have nine digits ({MMSI_MIN}-{MMSI_MAX}), got {mmsi}")
    if timestamp.tzinfo is None or timestamp.utcoffset() is None:
        raise InvalidReportError("timestamp must carry a UTC offset (RFC 3339, e.g. ...Z)")
    t_s = math.floor(timestamp.timestamp())
    if t_s < 0 or t_s > MAX_TIMESTAMP_S:
        raise InvalidReportError(f"timestamp {timestamp.isoformat()} is out of range")
    if t_s > now_s + max_future_s:
        raise InvalidReportError(
            f"timestamp {format_timestamp(t_s)} is {t_s - now_s:.0f} s ahead of the server clock "
            f"(at most {max_future_s:.0f} s allowed)"
        )
    lat = _finite("lat", lat)
    lon = _finite("lon", lon)
    if _is(lat, LAT_NOT_AVAILABLE_DEG):
        raise InvalidReportError("lat 91 means 'position not available' (ITU-R M.1371)")
    if _is(lon, LON_NOT_AVAILABLE_DEG):
        raise InvalidReportError("lon 181 means 'position not available' (ITU-R M.1371)")
    if not -90.0 <= lat <= 90.0:
        raise InvalidReportError(f"lat must be within [-90, 90] deg, got {lat}")
    if not -180.0 <= lon <= 180.0:
        raise InvalidReportError(f"lon must be within [-180, 180] deg, got {lon}")
    sog_kn: float | None = None
    if sog is not None:
        sog = _finite("sog", sog)
        if not _is(sog, SOG_NOT_AVAILABLE_KN):
            if sog < 0.0:
                raise InvalidReportError(f"sog must not be negative, got {sog} kn")
            if sog > MAX_SOG_KN:
                raise InvalidReportError(
                    f"sog {sog} kn is above the {MAX_SOG_KN:.0f} kn cleaning limit"
                )
            sog_kn = round(sog * TENTHS) / TENTHS
    cog_deg: float | None = None
    if cog is not None:
        cog = _finite("cog", cog)
        if not _is(cog, COG_NOT_AVAILABLE_DEG):
            if not 0.0 <= cog < 360.0:
                raise InvalidReportError(f"cog must be within [0, 360) deg or 360 (n/a), got {cog}")
            cog_deg = (round(cog * TENTHS) % (360 * TENTHS)) / TENTHS
    heading_deg: int | None = None
    if heading is not None:
        heading = _finite("heading", heading)
        if heading != HEADING_NOT_AVAILABLE_DEG:
            if heading != int(heading) or not 0 <= heading <= 359:
                raise InvalidReportError(
                    f"heading must be a whole degree in [0, 359] or 511 (n/a), got {heading}"
                )
            heading_deg = int(heading)
    if vessel_type is not None and not 0 <= vessel_type <= MAX_VESSEL_TYPE:
        raise InvalidReportError(
            f"vessel_type must be within [0, {MAX_VESSEL_TYPE}], got {vessel_type}"
        )
    if nav_status is not None and nav_status not in NavigationStatus._value2member_map_:
        raise InvalidReportError(f"nav_status must be within [0, 15], got {nav_status}")
    return Fix(
        mmsi=mmsi,
        t_s=t_s,
        lat_deg=round(lat * DEG_SCALE) / DEG_SCALE,
        lon_deg=round(lon * DEG_SCALE) / DEG_SCALE,
        sog_kn=sog_kn,
        cog_deg=cog_deg,
        heading_deg=heading_deg,
        vessel_type=vessel_type,
        nav_status=nav_status,
    )


def implied_speed_violation(
    fix_t_s: float,
    fix_lat_deg: float,
    fix_lon_deg: float,
    neighbour_t_s: float,
    neighbour_lat_deg: float,
    neighbour_lon_deg: float,
    *,
    max_speed_kn: float = MAX_SOG_KN,
) -> str | None:
    """Why a fix cannot follow or precede a stored neighbouring fix, or None when it can.

    The move between the two must not imply more than ``max_speed_kn`` (the paper's 30 kn).
    """
    speed = float(
        implied_speed_kn(
            neighbour_t_s,
            neighbour_lat_deg,
            neighbour_lon_deg,
            fix_t_s,
            fix_lat_deg,
            fix_lon_deg,
        )
    )
    if speed <= max_speed_kn:
        return None
    return implied_speed_message(speed, neighbour_t_s, max_speed_kn=max_speed_kn)


def implied_speed_message(
    speed_kn: float, neighbour_t_s: float, *, max_speed_kn: float = MAX_SOG_KN
) -> str:
    """The rejection reason for a position jump (one wording for both stores)."""
    shown = (
        "an instant move"
        if not math.isfinite(speed_kn) or speed_kn >= INSTANT_MOVE_KN
        else f"{math.floor(speed_kn * TENTHS) / TENTHS:.1f} kn"
    )
    return (
        f"position jump: implies {shown} to the stored fix at {format_timestamp(neighbour_t_s)} "
        f"(limit {max_speed_kn:.0f} kn)"
    )


def course_flip_message(
    change_deg: float, neighbour_t_s: float, *, max_change_deg: float = MAX_COURSE_CHANGE_DEG
) -> str:
    """The rejection reason for a COG flip within seconds of a stored fix (the paper's rule)."""
    return (
        f"course flip: COG differs by {change_deg:.1f} deg from the stored fix at "
        f"{format_timestamp(neighbour_t_s)} (limit {max_change_deg:.0f} deg within "
        f"{COURSE_FLIP_WINDOW_S:.0f} s)"
    )
