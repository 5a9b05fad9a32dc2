"""How much the traffic-map lookup fix of 2026-12-17 changes the patches a model reads.

    python benchmarks/bench_traffic_map_edge.py [--data var/dataset]
        [--out reports/traffic-map-edge]

Before it, ``_TileTable.row_index`` clamped cell -1 to cell 0, so a bilinear sample less
than half a cell below (south or west of) a pyramid level's box read its upper neighbour from cell
1 instead of cell 0, and one further below read cell 0 (which, at the top level, can hold
traffic) where both its corners are outside the map.

This program builds the map of the dataset's training split
(``training.data.traffic.build_traffic_map``, as ``vts train --traffic-map`` does), samples the
patch of every test window's origin in its motion frame at the model's patch geometry (16 x 16
cells over +-MAX_STEP_KM, the level :meth:`TrafficMap.level_for` picks) and at every pyramid
level, once with the fixed lookup and once with the old one (re-created here), and reports the
share of patch values and of patches that differ and the largest difference. The traffic-map
reports made before the fix (``reports/traffic-map*.md``) read the old patches.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.core import traffic_map as tm  # noqa: E402
from service.core.features import FeatureConfig, build_features  # noqa: E402
from training.data.dataset import ORIGIN, load_dataset  # noqa: E402
from training.data.traffic import build_traffic_map  # noqa: E402


class _OldTable(tm._TileTable):
    """The lookup before the fix: no empty rows below the level's box."""

    pad = 0


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("var/dataset"))
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "traffic-map-edge")
    args = parser.parse_args()
    ds = load_dataset(args.data)
    tmap = build_traffic_map(ds.points)
    old = build_traffic_map(ds.points)
    old._tables = [_OldTable(level) for level in old._levels]
    windows = ds.test
    config = FeatureConfig(grid_n=16, encoding="bilinear", frame="motion")
    h = ORIGIN + 1
    heading = build_features(windows.lat[:, :h], windows.lon[:, :h], config).heading
    lat, lon = windows.lat[:, ORIGIN], windows.lon[:, ORIGIN]
    doc: dict[str, Any] = {
        "command": "python benchmarks/bench_traffic_map_edge.py " + " ".join(sys.argv[1:]),
        "data": str(args.data),
        "test_windows": len(windows),
        "model_level": tmap.level_for(2.0 * config.span_km / config.grid_n),
        "levels": {},
    }
    for k in range(len(tmap._levels)):
        new_p = tmap.patch(lat, lon, heading, grid_n=16, span_km=config.span_km, level=k)
        old_p = old.patch(lat, lon, heading, grid_n=16, span_km=config.span_km, level=k)
        diff = np.abs(new_p - old_p)
        doc["levels"][str(k)] = {
            "cell_km": tmap._levels[k].scale * 1.0,
            "values_differing": float(np.mean(diff > 1e-6)),
            "patches_differing": float(np.mean((diff > 1e-6).reshape(len(lat), -1).any(axis=1))),
            "max_abs_difference": float(diff.max()),
        }
        print(k, doc["levels"][str(k)], flush=True)
    lines = [
        "# The traffic-map lookup fix of 2026-12-17: how much the patches change",
        "",
        f"Command: `{doc['command']}`. " + (__doc__ or "").split("\n\n", 2)[2].strip(),
        "",
        f"{len(windows)} test windows; the model's patch reads level {doc['model_level']}.",
        "",
        "| level | cell km | patch values differing | patches differing | largest difference |",
        "| --- | --- | --- | --- | --- |",
    ]
    for k, row in doc["levels"].items():
        lines.append(
            f"| {k} | {row['cell_km']:.0f} | {100 * row['values_differing']:.3f} % | "
            f"{100 * row['patches_differing']:.1f} % | {row['max_abs_difference']:.3g} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
