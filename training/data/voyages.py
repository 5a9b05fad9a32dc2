"""Voyage segmentation: a vessel's fixes split wherever consecutive reports are over 1 h apart.

Fixes must be sorted by (mmsi, t_s), as :func:`training.data.cleaning.clean` returns them. A
voyage is a
contiguous row range ``[start, stop)`` of one vessel. Its id, ``<source>/<mmsi>/<first fix UTC>``
(``US_coastal_2020_06_30/367697580/20200630T020755Z``), depends only on the data, so it is the same
whatever order files are read in and whichever other voyages are kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from service.core.ais import VOYAGE_GAP_S
from training.data.cleaning import Fixes

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Voyages:
    """Row ranges of the voyages in a sorted :class:`~training.data.cleaning.Fixes`."""

    start: IntArray
    """First row of each voyage."""
    stop: IntArray
    """One past the last row."""
    mmsi: IntArray
    start_s: IntArray
    """Epoch s of the first fix."""
    end_s: IntArray
    """Epoch s of the last fix."""

    def __len__(self) -> int:
        return int(self.start.size)

    @property
    def duration_s(self) -> IntArray:
        """Time from the first to the last fix, seconds."""
        return np.asarray(self.end_s - self.start_s, np.int64)

    @property
    def n_fixes(self) -> IntArray:
        """Reports in each voyage."""
        return np.asarray(self.stop - self.start, np.int64)

    def take(self, index: BoolArray | IntArray) -> Voyages:
        """The voyages selected by a mask or index array."""
        return Voyages(
            start=self.start[index],
            stop=self.stop[index],
            mmsi=self.mmsi[index],
            start_s=self.start_s[index],
            end_s=self.end_s[index],
        )

    def ids(self, source: str | Sequence[str]) -> list[str]:
        """Stable voyage ids ``<source>/<mmsi>/<YYYYmmddTHHMMSSZ of the first fix>``.

        ``source`` is one name for all voyages or one per voyage.
        """
        stamps = np.datetime_as_string(self.start_s.astype("datetime64[s]"), unit="s")
        sources = [source] * len(self) if isinstance(source, str) else list(source)
        return [
            f"{src}/{m}/{s.replace('-', '').replace(':', '')}Z"
            for src, m, s in zip(sources, self.mmsi.tolist(), stamps.tolist(), strict=True)
        ]

    def open_at_end(self, t_end_s: int, max_gap_s: float) -> BoolArray:
        """Voyages that may go on after ``t_end_s``: each vessel's last, if it ended within
        ``max_gap_s`` of that time (a report just after it would extend the voyage)."""
        if len(self) == 0:
            return np.zeros(0, np.bool_)
        last = np.ones(len(self), np.bool_)
        last[:-1] = self.mmsi[1:] != self.mmsi[:-1]
        return np.asarray(last & (self.end_s >= t_end_s - max_gap_s), np.bool_)


def segment_voyages(fixes: Fixes, max_gap_s: float = VOYAGE_GAP_S) -> Voyages:
    """Every voyage of sorted fixes: a new one at each new vessel and after each gap > max_gap_s."""
    n = len(fixes)
    if n == 0:
        empty = np.zeros(0, np.int64)
        return Voyages(empty, empty, empty, empty, empty)
    new = np.ones(n, np.bool_)
    new[1:] = (fixes.mmsi[1:] != fixes.mmsi[:-1]) | (np.diff(fixes.t_s) > max_gap_s)
    start = np.flatnonzero(new).astype(np.int64)
    stop = np.append(start[1:], n).astype(np.int64)
    return Voyages(
        start=start,
        stop=stop,
        mmsi=fixes.mmsi[start],
        start_s=fixes.t_s[start],
        end_s=fixes.t_s[stop - 1],
    )


def long_voyages(voyages: Voyages, min_duration_h: float) -> BoolArray:
    """Which voyages last at least ``min_duration_h`` hours from first to last fix."""
    return np.asarray(voyages.duration_s >= min_duration_h * 3600.0, np.bool_)
