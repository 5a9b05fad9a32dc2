"""Timestamps to epoch seconds UTC, as the AIS files write them."""

from __future__ import annotations

from typing import Final

import polars as pl

#: Formats tried in order when none is given; times without a zone marker are UTC.
ISO_FORMATS: Final = (
    "%Y-%m-%dT%H:%M:%S",
    "%Y-%m-%d %H:%M:%S",
    "%Y-%m-%dT%H:%M:%S%.f",
    "%Y-%m-%d %H:%M:%S%.f",
    "%Y-%m-%dT%H:%M:%S%#z",
    "%Y-%m-%dT%H:%M:%S%.f%#z",
    "%Y-%m-%d %H:%M:%S%#z",
)


def _parse_with(text: pl.Series, fmt: str) -> pl.Series:
    parsed = text.str.to_datetime(fmt, strict=False, time_unit="us", time_zone="UTC")
    return parsed.dt.epoch("s")


def epoch_s_from_text(text: pl.Series, fmt: str | None = None) -> pl.Series:
    """Epoch seconds (Int64, null where unparseable) of a column of time strings.

    ``fmt`` is a chrono format (``%Y-%m-%dT%H:%M:%S``); without one, the ISO 8601 layouts in
    :data:`ISO_FORMATS` are tried on the first non-null value and the one that parses it is used.
    Times without a zone marker are read as UTC (MarineCadastre and tracktable write UTC).
    Fractional seconds are truncated toward the earlier whole second.
    """
    text = text.cast(pl.Utf8)
    if fmt is not None:
        return _parse_with(text, fmt).alias("t_s")
    sample = text.drop_nulls().head(64)
    if sample.len() == 0:
        return pl.Series("t_s", [None] * text.len(), dtype=pl.Int64)
    for candidate in ISO_FORMATS:
        if _parse_with(sample, candidate).null_count() == 0:
            return _parse_with(text, candidate).alias("t_s")
    # Mixed or unusual layouts: let polars infer per value, naive times as UTC.
    parsed = text.str.to_datetime(strict=False, time_unit="us")
    if parsed.dtype == pl.Datetime("us"):
        parsed = parsed.dt.replace_time_zone("UTC")
    return parsed.dt.epoch("s").alias("t_s")


def epoch_s_from_numbers(values: pl.Series) -> pl.Series:
    """Epoch seconds of numeric timestamps; values above 1e11 are taken as milliseconds."""
    num = values.cast(pl.Float64, strict=False)
    scaled = pl.select(
        pl.when(num.abs() > 1e11).then(num / 1000.0).otherwise(num).floor().cast(pl.Int64)
    ).to_series()
    return scaled.alias("t_s")
