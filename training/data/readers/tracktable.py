"""Tracktable ``.traj`` text files: one trajectory per line (the bundled training data).

A line is ``*T*,<traj id>,<domain>,<n points>,<n traj props>,[<name>,<type>,<value>]...,*P*,
<domain>,2,1,1,<n point props>,[<name>,<type>]...,`` followed, per point, by
``<object id>,<YYYY-MM-DD HH:MM:SS>,<lon>,<lat>[,<prop value>...]``. The object id is the MMSI and
the times are UTC. Point properties named like speed or course (``speed``, ``sog``, ``course``,
``cog``, ``heading``) are kept; the bundled files have none.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

import polars as pl

from service.errors import DataFormatError
from training.data.readers.timeparse import epoch_s_from_text

#: Point-property names (lower case) mapped to raw-report columns.
_PROPERTY_COLUMNS: Final = {
    "speed": "sog_kn",
    "sog": "sog_kn",
    "speed_over_ground": "sog_kn",
    "course": "cog_deg",
    "cog": "cog_deg",
    "course_over_ground": "cog_deg",
    "heading": "heading_deg",
}


def _parse_line(line: str, path: Path, line_no: int) -> tuple[list[str], list[str], int]:
    """Point fields of one line and the point-property names; checks the declared counts."""
    fields = line.rstrip("\r\n").rstrip(",").split(",")
    if len(fields) < 5 or fields[0] != "*T*":
        raise DataFormatError(f"{path}:{line_no}: not a tracktable trajectory line")
    try:
        n_points = int(fields[3])
        n_traj_props = int(fields[4])
        p = 5 + 3 * n_traj_props
        if fields[p] != "*P*":
            raise DataFormatError(f"{path}:{line_no}: expected '*P*' at field {p}")
        n_point_props = int(fields[p + 5])
    except (ValueError, IndexError) as exc:
        raise DataFormatError(f"{path}:{line_no}: bad trajectory header ({exc})") from exc
    body_start = p + 6 + 2 * n_point_props
    prop_names = [fields[p + 6 + 2 * k].lower() for k in range(n_point_props)]
    body = fields[body_start:]
    width = 4 + n_point_props
    if len(body) != n_points * width:
        raise DataFormatError(
            f"{path}:{line_no}: header declares {n_points} points of {width} fields, "
            f"found {len(body)} fields"
        )
    return body, prop_names, width


def read_traj(path: Path) -> pl.DataFrame:
    """All points of a ``.traj`` file as raw reports (columns: see :mod:`training.data.readers`)."""
    path = Path(path)
    blocks: dict[int, list[list[str]]] = {}
    props_of_width: dict[int, list[str]] = {}
    with path.open("r", encoding="utf-8") as handle:
        for line_no, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            body, props, width = _parse_line(line, path, line_no)
            known = props_of_width.setdefault(width, props)
            if known != props:
                raise DataFormatError(f"{path}:{line_no}: point properties differ between lines")
            blocks.setdefault(width, []).append(body)
    if len(blocks) > 1:
        raise DataFormatError(f"{path}: lines declare different point properties")
    if not blocks:
        return pl.DataFrame(
            schema={"mmsi": pl.Int64, "t_s": pl.Int64, "lat": pl.Float64, "lon": pl.Float64}
        )
    ((width, bodies),) = blocks.items()
    flat = [value for body in bodies for value in body]

    def text(k: int) -> pl.Series:
        return pl.Series(flat[k::width], dtype=pl.Utf8)

    columns: dict[str, pl.Series] = {
        "mmsi": text(0).cast(pl.Int64, strict=False),
        "t_s": epoch_s_from_text(text(1), "%Y-%m-%d %H:%M:%S"),
        "lat": text(3).cast(pl.Float64, strict=False),
        "lon": text(2).cast(pl.Float64, strict=False),
    }
    for k, name in enumerate(props_of_width[width]):
        column = _PROPERTY_COLUMNS.get(name)
        if column is not None and column not in columns:
            columns[column] = text(4 + k).cast(pl.Float64, strict=False)
    return pl.DataFrame([series.alias(name) for name, series in columns.items()])
