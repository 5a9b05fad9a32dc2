"""What ``training.evaluation.cross_region --root ROOT`` writes for a rotation, built small for
the tests of the benchmarks that read it (``judged.pkl`` and the forecasts' ``.npz`` files)."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from service.core.geodesy import from_local_km
from training.evaluation.comparison import SampleSet
from training.evaluation.cross_region import Judged


def save_forecasts(path: Path, miss_km: np.ndarray, truth: tuple[np.ndarray, np.ndarray]) -> None:
    """A forecasts file ``path`` whose points lie ``miss_km`` [S, 4] km north of the truth."""
    lat, lon = from_local_km(truth[0], truth[1], np.zeros_like(miss_km), miss_km)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, lat=lat, lon=lon)


def write_judged(folder: Path, samples: SampleSet, tracks: list[Any]) -> None:
    """A rotation's ``judged.pkl`` in ``folder`` (created) for ``samples`` and their windows."""
    folder.mkdir(parents=True, exist_ok=True)
    judged = Judged(samples=samples, tracks=tracks, origin_t_s=np.zeros(len(samples)), stats={})
    (folder / "judged.pkl").write_bytes(pickle.dumps(judged))
