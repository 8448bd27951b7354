"""Conventions shared by every module, file, topic and plot of this package.

Sign of the external torque
---------------------------
``tau_ext`` [Nm] is the torque the ENVIRONMENT applies to the joints. For a wrench
``h = [f; mu]`` applied by the environment at the TCP and expressed in the base frame,
``tau_ext = J(q)^T h``. The position-controlled arm with dynamics compensation then obeys

    B(q) qdd = tau_PID + tau_ext.

(The paper writes ``-J^T h_ext`` with ``h_ext`` the robot's wrench on the environment; that is
the same physical quantity with the opposite sign of ``h``.) Every estimate, ground-truth topic,
bag and figure of this package uses this sign.

Units and frames
----------------
SI units, angles in rad. Wrenches are ``[force (3); torque (3)]`` in the base frame
``panda_link0`` at the TCP point (``panda_hand_tcp``) unless a name says otherwise. Joint order
and names follow the URDF: ``panda_joint1`` .. ``panda_joint7``.
"""

from __future__ import annotations

import numpy as np

#: Joint names in the order of every 7-vector of this package (URDF order).
JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
N_JOINTS: int = 7

#: Control period [s] (1 kHz, as Franka's torque interface).
DT: float = 1e-3

BASE_FRAME: str = "panda_link0"
TCP_FRAME: str = "panda_hand_tcp"

#: The Panda's "ready" configuration [rad].
Q_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

# Franka limits (libfranka).
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # [Nm]
TAU_RATE_MAX = 1000.0  # [Nm/s]
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])  # [rad]
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])  # [rad]
QD_MAX = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])  # [rad/s]

# Gaz et al. 2019 friction parameters, tau_f = p1/(1+exp(-p2(qd+p3))) - p1/(1+exp(-p2 p3)).
FRICTION_P1 = np.array([0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489])
FRICTION_P2 = np.array([5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336])
FRICTION_P3 = np.array([0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526])


class Topics:
    """Topic names of the ROS graph and of every bag (one place for all of them)."""

    JOINT_STATES = "/joint_states"
    EFFORT_COMMAND = "/effort_command"
    REFERENCE = "/impedance_controller/reference"
    CURRENT_POSE = "/impedance_controller/current_pose"
    EQUILIBRIUM_POSE = "/impedance_controller/equilibrium_pose"
    TRUTH_TORQUES = "/panda_sim/external_joint_torques"
    TRUTH_WRENCH = "/panda_sim/external_wrench_in_base_frame"
    APPLY_WRENCH = "/panda_sim/apply_wrench"
    CONTROL_SUCCESS_RATE = "/panda_sim/control_command_success_rate"
    CLOCK = "/clock"
    #: diagnostic_msgs/DiagnosticStatus of the controller: one message when compliance is
    #: reduced near a singularity or back to full, and one a second while it is reduced.
    CONTROLLER_STATUS = "/impedance_controller/status"
    #: std_msgs/String, transient local: the URDF the model is built from (the visualizer's).
    ROBOT_DESCRIPTION = "/robot_description"
    #: visualization_msgs/MarkerArray of the 3-D view (core/markers.py), base frame.
    MARKERS = "/visualizer/markers"
    #: geometry_msgs/Vector3Stamped: the TCP's displacement from the equilibrium [m].
    TCP_DISPLACEMENT = "/visualizer/tcp_displacement"
    #: geometry_msgs/Vector3Stamped: the true force over the translational stiffness, F/K [m].
    FORCE_OVER_STIFFNESS = "/visualizer/force_over_stiffness"

    @staticmethod
    def estimate_torques(prefix: str) -> str:
        """Joint-torque estimate topic of an observer, e.g.
        ``/ekf_observer/external_joint_torques``."""
        return f"/{prefix}/external_joint_torques"

    @staticmethod
    def estimate_wrench(prefix: str) -> str:
        """Wrench estimate topic of an observer, e.g.
        ``/ekf_observer/external_wrench_in_base_frame``."""
        return f"/{prefix}/external_wrench_in_base_frame"

    @staticmethod
    def diagnostics(prefix: str) -> str:
        """Filter diagnostics of an observer, e.g. ``/ekf_observer/diagnostics``."""
        return f"/{prefix}/diagnostics"

    @staticmethod
    def health(prefix: str) -> str:
        """Recoveries of an observer's filter (divergence, covariance repair), e.g.
        ``/ekf_observer/health`` (diagnostic_msgs/DiagnosticStatus, one message per event)."""
        return f"/{prefix}/health"


#: Observer name -> topic prefix.
OBSERVER_PREFIX = {"ekf": "ekf_observer", "momentum": "momentum_observer",
                   "ekf_commanded_torque": "ekf_commanded_torque_observer"}
