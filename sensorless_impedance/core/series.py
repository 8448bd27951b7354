"""Time series read from a recording, as numpy arrays (no ROS types).

Every stamp is an integer number of nanoseconds. ``stamp_ns`` is the message's
``header.stamp`` (the simulated time of the joint-state sample the message was computed from);
``log_time_ns`` is the time the message was recorded (for the in-process runner they are equal).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class JointStateSeries:
    """sensor_msgs/JointState samples; arrays are (N, n_joints) in the order of ``names``."""

    stamp_ns: np.ndarray  # (N,) int64
    log_time_ns: np.ndarray  # (N,) int64
    names: tuple[str, ...]
    position: np.ndarray  # (N, n) [rad]
    velocity: np.ndarray  # (N, n) [rad/s]
    effort: np.ndarray  # (N, n) [Nm]


@dataclass
class WrenchSeries:
    """geometry_msgs/WrenchStamped samples."""

    stamp_ns: np.ndarray  # (N,) int64
    log_time_ns: np.ndarray  # (N,) int64
    frame_id: str
    force: np.ndarray  # (N, 3) [N]
    torque: np.ndarray  # (N, 3) [Nm]

    @property
    def wrench(self) -> np.ndarray:
        """(N, 6) [force; torque]."""
        return np.hstack([self.force, self.torque])


@dataclass
class ArraySeries:
    """std_msgs/Float64MultiArray samples (no header: aligned by ``log_time_ns``)."""

    log_time_ns: np.ndarray  # (N,) int64
    data: np.ndarray  # (N, k)


@dataclass
class PoseSeries:
    """geometry_msgs/PoseStamped samples."""

    stamp_ns: np.ndarray  # (N,) int64
    log_time_ns: np.ndarray  # (N,) int64
    frame_id: str
    position: np.ndarray  # (N, 3) [m]
    orientation_xyzw: np.ndarray  # (N, 4)


@dataclass
class Bag:
    """A recording: per-topic series, ROS type names, message counts and this package's metadata."""

    topics: dict = field(default_factory=dict)  # topic -> *Series
    types: dict = field(default_factory=dict)  # topic -> "sensor_msgs/msg/JointState"
    counts: dict = field(default_factory=dict)  # topic -> int
    metadata: dict = field(default_factory=dict)  # name -> {key: value} (MCAP metadata records)
