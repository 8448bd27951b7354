"""Set-up the nodes share for their 1 kHz streams: raw subscriptions, and the watch that says
when valid joint states stopped coming.

The 1 kHz streams travel as CDR bytes (raw subscriptions, and bytes published): the
hand-written codecs (formats/cdr.py) cost less than rclpy's conversion between its message
objects and C structs (`sensorless-impedance benchmark` prints both).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.subscription import Subscription


def raw_subscription(node: Node, msg_type, topic: str, callback: Callable[[bytes], None],
                     qos_profile: QoSProfile) -> Subscription:
    """A subscription of ``node`` whose callback receives each message as CDR bytes."""
    return node.create_subscription(msg_type, topic, callback, qos_profile, raw=True)


class StaleWatch:
    """No valid joint state for ``stale_ns`` [ns] of the node's clock (the plant's /clock with
    use_sim_time), checked every ``period_s`` [s]: :attr:`stop_reason` says that (and why) no
    command is sent; the next valid joint state clears it.

    It keeps the last valid joint state's stamp and the wall clock (time.time_ns, the ROS
    system clock) when it came, and compares the node's clock with the first under sim time
    (/clock follows the stamps), with the second otherwise. (The node's clock is not read per
    sample: it costs more than the wall clock.)

    Attributes:
        stop_reason: why the node is not commanding ('' while it is).
    """

    def __init__(self, node: Node, stale_ns: int, period_s: float):
        self.stop_reason = ""
        self._stale_ns = stale_ns
        self._clock = node.get_clock()
        self._last: tuple[int, int] | None = None  # (stamp [ns], wall clock [ns])
        node.create_timer(period_s, self._check)

    def received(self, stamp_ns: int) -> None:
        """A valid joint state stamped ``stamp_ns`` [ns] has come."""
        self._last = (stamp_ns, time.time_ns())
        self.stop_reason = ""

    def _check(self) -> None:
        if self._last is None or self.stop_reason:
            return
        clock = self._clock
        last = self._last[0] if clock.ros_time_is_active else self._last[1]
        age = clock.now().nanoseconds - last
        if age > self._stale_ns:
            self.stop_reason = (f"no valid joint state for {age * 1e-6:g} ms: not commanding "
                                "(commands resume with the next valid joint state)")
