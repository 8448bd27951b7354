"""The graph benchmark's timing hooks: per-event times a node records when its ``stats_file``
parameter names a file (``sensorless-impedance benchmark --graph`` reads them).

The file is a numpy .npz with one (n, 2) int64 array per series, rows (key, value): the key is
the sample (a stamp [ns] or an index, as the node says), the value ``time.monotonic_ns()`` (the
same clock in every process of the machine, so the files of several processes join) or a count.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np


class TimingLog:
    """Named series of (key, value) int64 rows, preallocated (no allocation per event), saved
    as a numpy .npz by :meth:`save`.

    ``add(series, key)`` stores (key, time.monotonic_ns()), ``add(series, key, value)`` stores
    (key, value). Rows beyond ``capacity`` are dropped.
    """

    def __init__(self, path: str, series: Sequence[str], capacity: int | None = None):
        self.path = path
        capacity = 600_000 if capacity is None else capacity  # 10 min at 1 kHz
        # np.zeros: pages are touched only as rows are written.
        self._rows = {s: np.zeros((capacity, 2), dtype=np.int64) for s in series}
        self._n = dict.fromkeys(series, 0)
        self._now = time.monotonic_ns

    def add(self, series: str, key: int, value: int | None = None) -> None:
        i = self._n[series]
        rows = self._rows[series]
        if i < len(rows):
            rows[i, 0] = key
            rows[i, 1] = self._now() if value is None else value
            self._n[series] = i + 1

    def save(self) -> None:
        np.savez(self.path, **{s: r[:self._n[s]] for s, r in self._rows.items()})


class SavesTiming:
    """Mixin of a node whose ``timing`` attribute is a :class:`TimingLog` or None:
    ``destroy_node`` saves the log, once."""

    timing: TimingLog | None = None

    def destroy_node(self) -> None:
        if self.timing is not None:
            self.timing.save()
            self.timing = None
        super().destroy_node()


def timing_log(stats_file: str, series: Sequence[str],
               capacity: int | None = None) -> TimingLog | None:
    """The TimingLog a node's ``stats_file`` parameter asks for ('' -> None: no timing)."""
    return TimingLog(stats_file, series, capacity) if stats_file else None
