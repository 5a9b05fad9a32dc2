"""AIS codes and limits (ITU-R M.1371-5, message types 1-3, 18, 19, 27).

This module is the one place where the standard's "not available" sentinels, the navigation-status
enumeration and the physical limits the project cleans with are defined. The training pipeline and
the online service both import it.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Final

#: ITU-R M.1371: latitude 91 deg means "not available".
LAT_NOT_AVAILABLE_DEG: Final = 91.0
#: ITU-R M.1371: longitude 181 deg means "not available".
LON_NOT_AVAILABLE_DEG: Final = 181.0
#: ITU-R M.1371: SOG 1023 (0.1 kn units) = 102.3 kn means "not available".
SOG_NOT_AVAILABLE_KN: Final = 102.3
#: ITU-R M.1371: COG 3600 (0.1 deg units) = 360 deg means "not available".
COG_NOT_AVAILABLE_DEG: Final = 360.0
#: ITU-R M.1371: true heading 511 means "not available".
HEADING_NOT_AVAILABLE_DEG: Final = 511

#: The paper's cleaning threshold and the action bound: no vessel in scope exceeds 30 kn.
MAX_SOG_KN: Final = 30.0
#: Metres in one international nautical mile.
METERS_PER_NM: Final = 1852.0
#: Kilometres covered in one hour at MAX_SOG_KN: the bound on one hourly action (55.56 km).
MAX_STEP_KM: Final = MAX_SOG_KN * METERS_PER_NM / 1000.0
#: A course change larger than this within COURSE_FLIP_WINDOW_S is a fix error (the paper).
MAX_COURSE_CHANGE_DEG: Final = 90.0
#: Window in which a course flip above MAX_COURSE_CHANGE_DEG is rejected.
COURSE_FLIP_WINDOW_S: Final = 10.0
#: Reports further apart than this split a voyage (the paper: 1 h).
VOYAGE_GAP_S: Final = 3600.0
#: Seconds in one forecast step.
STEP_S: Final = 3600
#: Track a history may lack at its start and still count its hours whole (s): the window store
#: keeps the latest fix of each 300 s slot, so the fix at exactly ``latest - 10 h`` can have been
#: replaced by a later one of its slot; without this a vessel with 10 h of continuous reports would
#: be served a fallback (its oldest hourly point is the first kept fix, at most 300 s later).
HISTORY_SLACK_S: Final = 300.0
#: Hourly displacements in a model window (the paper: the previous 10 h).
HISTORY_STEPS: Final = 10
#: Maximum forecast horizon in hours.
MAX_HORIZON_H: Final = 4

#: Cargo ships (first digit 7 of the ITU-R M.1371 ship-and-cargo type): the paper's default filter.
CARGO_TYPES: Final = range(70, 80)


class NavigationStatus(IntEnum):
    """Navigational status, ITU-R M.1371-5 table 45 (message types 1-3)."""

    UNDER_WAY_USING_ENGINE = 0
    AT_ANCHOR = 1
    NOT_UNDER_COMMAND = 2
    RESTRICTED_MANOEUVRABILITY = 3
    CONSTRAINED_BY_DRAUGHT = 4
    MOORED = 5
    AGROUND = 6
    ENGAGED_IN_FISHING = 7
    UNDER_WAY_SAILING = 8
    RESERVED_HSC = 9
    RESERVED_WIG = 10
    POWER_DRIVEN_TOWING_ASTERN = 11
    POWER_DRIVEN_PUSHING_AHEAD = 12
    RESERVED_13 = 13
    AIS_SART_ACTIVE = 14
    NOT_DEFINED = 15


#: Smallest and largest valid MMSI (nine digits).
MMSI_MIN: Final = 100_000_000
MMSI_MAX: Final = 999_999_999
