"""Every QoS profile of the graph, in one place.

The 1 kHz streams (/clock, /joint_states, /effort_command, the reference, the current pose, the
ground truth and the observers' estimates) depend on the mode (parameter ``mode`` of every node):

- ``lockstep``: RELIABLE, TRANSIENT_LOCAL, KEEP_LAST :data:`LOCKSTEP_DEPTH`. Nothing is dropped
  (at most a few samples are ever in flight, since the plant waits for each command), and a
  reader that matches a writer late still gets what was written before (no start-up race between
  DDS discovery and the first samples).
- ``realtime``: BEST_EFFORT, VOLATILE, KEEP_LAST 1, as franka_ros2 does: the newest sample counts,
  a late one is better dropped than queued.

Targets and commands from outside (equilibrium pose, applied wrench) and the plant's status are
low rate: RELIABLE, VOLATILE, KEEP_LAST 10 (what ``ros2 topic pub`` offers by default).
The recorder subscribes with the reliability and durability its publishers offer, and a deep
queue (:func:`recorder_qos`).
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_parameter_events,
)

MODES = ("lockstep", "realtime")

#: Queue depth of the lockstep streams [messages] (a few are in flight; the rest is margin).
LOCKSTEP_DEPTH = 1000
#: Queue depth of the recorder's subscriptions of reliable streams [messages]: 10 s at 1 kHz
#: (lockstep: the plant does not wait for the recorder, so its reader must not overflow).
RECORDER_DEPTH = 10000
#: Queue depth of the recorder's subscriptions of best-effort streams [messages]: 1 s at 1 kHz.
#: A best-effort stream is lossy by contract and the recorder's callback only queues, so a deep
#: reader gains nothing, and a reader that joins a running realtime graph allocates its queue
#: while the plant publishes (docs/late_joiners.md).
RECORDER_BEST_EFFORT_DEPTH = 1000

LOCKSTEP_STREAM = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=LOCKSTEP_DEPTH,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
REALTIME_STREAM = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
#: Low-rate inputs and status: equilibrium pose, applied wrench, success rate.
LOW_RATE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: The plant's state (/panda_sim/status: 'ok' or the active reflex): the last one kept for late
#: joiners.
STATUS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: The 3-D view (markers at ~30 Hz, the compliance check): reliable, the last few kept for a
#: viewer or recorder that joins late.
VISUALIZATION = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: /robot_description, latched as robot_state_publisher offers it.
ROBOT_DESCRIPTION = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: /parameter_events, as rclpy publishes it.
PARAMETER_EVENTS = qos_profile_parameter_events


def stream_qos(mode: str) -> QoSProfile:
    """The profile of the 1 kHz streams in ``mode`` ('lockstep' or 'realtime')."""
    if mode == "lockstep":
        return LOCKSTEP_STREAM
    if mode == "realtime":
        return REALTIME_STREAM
    raise ValueError(f"mode: {mode!r} is not one of {list(MODES)}")


def recorder_qos(reliable: bool, transient_local: bool) -> QoSProfile:
    """The recorder's profile for a topic whose publishers all offer (or not) reliability and
    transient-local durability (a stricter request than offered would not match)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=RECORDER_DEPTH if reliable else RECORDER_BEST_EFFORT_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                    else DurabilityPolicy.VOLATILE),
    )
