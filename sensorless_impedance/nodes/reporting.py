"""Fault reports of a node at a low rate: the 1 kHz callbacks only count (core
:class:`~sensorless_impedance.core.faults.FaultCounter`, attributes of the core
objects), and a wall-clock timer logs what changed since its last turn through the node's rclpy
logger (its /rosout included)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

#: Period of the report [s] (at most one report a second).
REPORT_PERIOD_S = 1.0

#: What a watched state's change says: (level 'info', 'warning' or 'error', text), or None.
Say = Callable[[Any, Any], "tuple[str, str] | None"]


class Reporter:
    """Logs, every :data:`REPORT_PERIOD_S` of the wall clock (the steady clock: reports go on
    while a simulated clock stands still), the new lines of its fault counters and the changes of
    its watched states."""

    def __init__(self, node: Node, period_s: float = REPORT_PERIOD_S):
        self._log = node.get_logger()
        self._counters = []
        self._watched: list[list] = []  # [read, say, last value]
        self._periodic: list[Callable[[], None]] = []
        node.create_timer(period_s, self.report, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def counter(self, faults, level: str = "warning") -> None:
        """Report the :meth:`FaultCounter.unreported` lines of ``faults`` at ``level`` ('info',
        'warning' or 'error')."""
        self._counters.append((faults, level))

    def watch(self, read: Callable[[], Any], say: Say) -> None:
        """Report ``say(old, new)`` when ``read()`` changes between two reports."""
        self._watched.append([read, say, read()])

    def every_report(self, fn: Callable[[], None]) -> None:
        """Also call ``fn`` at each report (a low-rate duty of the node, on this timer rather
        than one more timer in the executor's wait set)."""
        self._periodic.append(fn)

    def report(self) -> None:
        for fn in self._periodic:
            fn()
        for faults, level in self._counters:
            for line in faults.unreported():
                self._say(level, line)
        for w in self._watched:
            new = w[0]()
            if new != w[2]:
                said = w[1](w[2], new)
                w[2] = new
                if said is not None:
                    self._say(*said)

    def _say(self, level: str, text: str) -> None:
        # One call site per severity: rclpy's logger refuses a call site whose severity changes.
        if level == "error":
            self._log.error(text)
        elif level == "warning":
            self._log.warning(text)
        else:
            self._log.info(text)
