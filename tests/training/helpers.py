"""Hand-built fixes for the pipeline tests, and the sidecar fields of a test export."""

from __future__ import annotations

from typing import Any

import numpy as np

from training.data.cleaning import Fixes

#: The provenance fields every test export passes (``export_actor(..., **TEST_CARD)``).
TEST_CARD: dict[str, Any] = {
    "delta_km": 3.0,
    "dataset_manifest_hash": "abc",
    "training": {"preset": "test"},
    "metrics": {},
}


def make_fixes(
    t_s: list[int] | np.ndarray,
    lat: list[float] | np.ndarray,
    lon: list[float] | np.ndarray,
    *,
    mmsi: list[int] | np.ndarray | int = 367_000_001,
    sog_kn: list[float] | np.ndarray | None = None,
    cog_deg: list[float] | np.ndarray | None = None,
    vessel_type: list[int] | np.ndarray | None = None,
    nav_status: list[int] | np.ndarray | None = None,
) -> Fixes:
    """Fixes from plain lists (sorted by mmsi, t_s as given); unknown fields NaN / -1."""
    t = np.asarray(t_s, np.int64)
    n = t.size

    def floats(values: list[float] | np.ndarray | None) -> np.ndarray:
        return np.full(n, np.nan) if values is None else np.asarray(values, np.float64)

    def codes(values: list[int] | np.ndarray | None) -> np.ndarray:
        return np.full(n, -1, np.int16) if values is None else np.asarray(values, np.int16)

    return Fixes(
        mmsi=np.broadcast_to(np.asarray(mmsi, np.int64), (n,)).copy(),
        t_s=t,
        lat=np.asarray(lat, np.float64),
        lon=np.asarray(lon, np.float64),
        sog_kn=floats(sog_kn),
        cog_deg=floats(cog_deg),
        heading_deg=np.full(n, np.nan),
        vessel_type=codes(vessel_type),
        nav_status=codes(nav_status),
    )
