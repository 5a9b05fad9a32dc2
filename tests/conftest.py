"""Shared test fixtures: the trimmed excerpts of real AIS files under tests/data/."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
TEST_DATA = REPO_ROOT / "tests" / "data"


@pytest.fixture(scope="session")
def ais_data() -> Path:
    """The real AIS excerpts (NOAA CSV, NMEA logs) in the repository; see tests/data/README.md."""
    return TEST_DATA
