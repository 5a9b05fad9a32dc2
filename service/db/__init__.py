"""Persistence: the model registry, the forecast log and API keys (SQLAlchemy 2, Alembic).

``models`` holds the typed ORM tables, ``engine`` builds the engine from ``VTS_DATABASE_URL``,
``migrate`` runs or checks the Alembic migrations at start-up, ``repository`` is the plain
keyword-only functions the rest of the service calls, ``forecast_log`` the background writer.
"""
