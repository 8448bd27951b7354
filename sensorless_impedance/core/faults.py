"""Faults counted where they happen, reported elsewhere: the core's pipelines count each refused
input, recovery or limit by kind with its reason, and never log; a node reports the counts from a
low-rate timer (:mod:`sensorless_impedance.nodes.reporting`), a study lists them in its notes."""

from __future__ import annotations

from collections import Counter


class FaultCounter:
    """Faults by kind: how many, and the last reason of each.

    Attributes:
        counts: Counter kind -> occurrences.
        last: kind -> the reason of its last occurrence.
        last_reason: the reason of the last fault of any kind ('' before one).
    """

    def __init__(self):
        self.counts: Counter[str] = Counter()
        self.last: dict[str, str] = {}
        self.last_reason = ""
        self._reported: Counter[str] = Counter()

    def count(self, kind: str, reason: str) -> None:
        """One fault of ``kind`` with its ``reason``."""
        self.counts[kind] += 1
        self.last[kind] = reason
        self.last_reason = reason

    def __getitem__(self, kind: str) -> int:
        """How many faults of ``kind`` so far (0 for a kind never counted)."""
        return self.counts[kind]

    def __bool__(self) -> bool:
        return bool(self.counts)

    def summary(self) -> str:
        """Every kind's count and the last reason, in one line ('' before a fault)."""
        return (f"{dict(self.counts)}; the last: {self.last_reason}" if self.counts else "")

    def unreported(self) -> list[str]:
        """One line per kind counted since the last call: the count so far and the last
        reason (what a node logs from a low-rate timer)."""
        lines = []
        for kind, n in self.counts.items():
            new = n - self._reported[kind]
            if new:
                self._reported[kind] = n
                lines.append(f"{kind}: {new} new ({n} so far), last: {self.last[kind]}")
        return lines
