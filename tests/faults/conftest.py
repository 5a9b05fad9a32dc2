"""Fault-test fixtures: the fresh PostgreSQL database of the db tests is shared here."""

from __future__ import annotations

from tests.service.db.conftest import pg_url

__all__ = ["pg_url"]
