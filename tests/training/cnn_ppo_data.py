"""Real AIS windows for the CNN-PPO tests: the bundled tracktable files through ``vts prepare``."""

from __future__ import annotations

from pathlib import Path

from training.data.dataset import Dataset, load_dataset
from training.data.prepare import PrepareConfig, prepare
from training.data.readers import tracktable_paths


def build_dataset(root: Path) -> Dataset:
    """Prepare the three bundled tracktable files into ``root / "dataset"`` and load it."""
    out = root / "dataset"
    if not (out / "manifest.json").is_file():
        config = PrepareConfig(source="tracktable", inputs=tuple(tracktable_paths()))
        prepare(config, out, progress=lambda _line: None)
    return load_dataset(out)
