"""Shared test fixtures: paths to the real AIS files in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real AIS files (NOAA CSV, NMEA logs) shipped beside the repository."""
    assert SHARED_DATA.is_dir(), f"expected the real AIS data at {SHARED_DATA}"
    return SHARED_DATA
