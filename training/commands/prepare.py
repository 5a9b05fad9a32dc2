"""``vts prepare``: build the training dataset from raw AIS (tracktable, NOAA CSV, CSV, NMEA).

Examples::

    vts prepare --source tracktable --out var/dataset
    vts prepare --source noaa --input AIS_2024_01_01.zip AIS_2024_01_02.zip --out var/noaa \\
        --vessel-types 70-79 --bbox -98 18 -80 31
    vts prepare --source csv --input tracks.csv --out var/csv \\
        --columns mmsi=ship_id,timestamp=time,lat=y,lon=x,sog=speed
    vts prepare --source nmea --input dma_ais_sample_2013-11-12.txt.gz --out var/nmea
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from service.core.ais import MAX_SOG_KN, VOYAGE_GAP_S
from service.errors import VtsError
from training.data.cleaning import BBox, CleaningConfig
from training.data.prepare import DEFAULT_SEED, PrepareConfig, prepare
from training.data.readers import ColumnMap, tracktable_paths


def parse_vessel_types(spec: str) -> tuple[int, ...] | None:
    """``"70-79"``, ``"70,71,80-89"`` or ``"all"`` (no filter) to a tuple of type codes."""
    if spec.strip().lower() in ("all", "none", "any"):
        return None
    codes: set[int] = set()
    for item in filter(None, (p.strip() for p in spec.split(","))):
        lo, sep, hi = item.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(lo), int(lo))
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"bad vessel type {item!r}") from exc
        if not 0 <= first <= last <= 255:
            raise argparse.ArgumentTypeError(f"vessel types must lie in 0..255, got {item!r}")
        codes.update(range(first, last + 1))
    return tuple(sorted(codes))


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def non_negative(text: str) -> float:
    """A number >= 0."""
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {text}")
    return value


def positive(text: str) -> float:
    """A number > 0."""
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be above 0, got {text}")
    return value


def positive_int(text: str) -> int:
    """A whole number > 0."""
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from exc
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be above 0, got {text}")
    return value


def test_fraction(text: str) -> float:
    """A share of voyages for the test split, in [0, 1) (1 would leave nothing to train on)."""
    value = _number(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(
            f"must be at least 0 and below 1 (1 would leave no voyage to train on), got {text}"
        )
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vts prepare``."""
    parser.add_argument(
        "--source",
        choices=("tracktable", "noaa", "csv", "nmea"),
        required=True,
        help="input kind; tracktable without --input uses the bundled files",
    )
    parser.add_argument("--out", type=Path, required=True, help="dataset directory to write")
    parser.add_argument(
        "--input",
        type=Path,
        nargs="+",
        default=None,
        metavar="PATH",
        help="input files (.traj; .csv, .csv.gz, .zip; NMEA logs, plain or .gz)",
    )
    parser.add_argument(
        "--vessel-types",
        type=parse_vessel_types,
        default=(70, 79),
        metavar="SPEC",
        help="ship-and-cargo types kept when the source has "
        "types, e.g. 70-79 (default, cargo) or 'all'",
    )
    parser.add_argument(
        "--bbox",
        type=float,
        nargs=4,
        default=None,
        metavar=("LON_MIN", "LAT_MIN", "LON_MAX", "LAT_MAX"),
        help="keep reports inside this box (degrees; LON_MIN > LON_MAX crosses the antimeridian)",
    )
    parser.add_argument(
        "--min-voyage-h",
        type=non_negative,
        default=12.0,
        help="drop voyages shorter than this many hours (default 12)",
    )
    parser.add_argument(
        "--max-gap-s",
        type=positive,
        default=VOYAGE_GAP_S,
        help="split voyages at report gaps longer than this (default 3600)",
    )
    parser.add_argument(
        "--max-sog-kn",
        type=positive,
        default=MAX_SOG_KN,
        help="drop reports with SOG above this, and fixes implying more (30)",
    )
    parser.add_argument(
        "--test-fraction",
        type=test_fraction,
        default=0.2,
        help="share of voyages in the test split (default 0.2)",
    )
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the split")
    parser.add_argument(
        "--columns",
        default=None,
        metavar="MAP",
        help="generic CSV column mapping, e.g. "
        "mmsi=MMSI,timestamp=time,lat=lat,lon=lon[,sog=..,cog=..]",
    )
    parser.add_argument(
        "--time-format",
        default=None,
        help="generic CSV timestamp format (chrono, e.g. %%Y-%%m-%%d %%H:%%M:%%S)",
    )
    parser.add_argument("--separator", default=",", help="generic CSV field separator")
    parser.add_argument(
        "--join-files",
        action="store_true",
        help="let voyages run on from one input file into the next (consecutive daily files)",
    )
    parser.add_argument(
        "--group-rows",
        type=positive_int,
        default=2_000_000,
        help="process files with more raw rows in groups of vessels of about this many rows "
        "(bounds memory; same result)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    """Build the dataset; prints progress to stderr and the output directory to stdout."""
    types = args.vessel_types
    if types == (70, 79):  # the argparse default is the range's ends, not parsed
        types = tuple(range(70, 80))
    if args.input:
        inputs = tuple(args.input)
    elif args.source == "tracktable":
        inputs = tuple(tracktable_paths())
    else:
        print(f"vts prepare: --source {args.source} needs --input PATH...", file=sys.stderr)
        return 2
    missing = [str(p) for p in inputs if not Path(p).is_file()]
    if missing:
        print(f"vts prepare: input files not found: {', '.join(missing)}", file=sys.stderr)
        return 2
    column_map = None
    if args.source == "csv":
        if not args.columns:
            print("vts prepare: --source csv needs --columns MAP", file=sys.stderr)
            return 2
        try:
            column_map = ColumnMap.parse(args.columns, args.time_format, args.separator)
        except ValueError as exc:
            print(f"vts prepare: {exc}", file=sys.stderr)
            return 2
    bbox = BBox(*args.bbox) if args.bbox else None
    config = PrepareConfig(
        source=args.source,
        inputs=inputs,
        cleaning=CleaningConfig(
            max_sog_kn=args.max_sog_kn,
            max_implied_speed_kn=args.max_sog_kn,
            reset_after_gap_s=args.max_gap_s,
            vessel_types=types,
            bbox=bbox,
        ),
        max_gap_s=args.max_gap_s,
        min_voyage_h=args.min_voyage_h,
        test_fraction=args.test_fraction,
        seed=args.seed,
        column_map=column_map,
        join_files=args.join_files,
        group_rows=args.group_rows,
    )
    progress = (lambda line: None) if args.quiet else None
    try:
        prepare(config, args.out, progress=progress)
    except VtsError as exc:
        print(f"vts prepare: {exc}", file=sys.stderr)
        return 1
    print(args.out)
    return 0
