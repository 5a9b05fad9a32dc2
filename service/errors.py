"""The project's exception root and one subclass per failure a caller can act on."""

from __future__ import annotations


class VtsError(Exception):
    """Root of every error this project raises on purpose."""


class InvalidReportError(VtsError, ValueError):
    """An AIS position report that cannot be accepted; the message says why."""


class StoreUnavailableError(VtsError):
    """The window store (Redis) cannot be reached; retry later."""


class ModelError(VtsError):
    """A model file or sidecar is missing, corrupt or inconsistent with its hash."""


class DataFormatError(VtsError, ValueError):
    """An input file does not have the layout its reader expects."""


class SchemaError(VtsError):
    """The database schema is not one this version knows."""


class DatabaseUnavailableError(VtsError):
    """The database (model registry, forecast log, API keys) cannot be reached; retry later."""
