"""The complete sensorless impedance controller: impedance law + CLIK/PID + compensation.

``step(q, qd, h_ext)`` takes the measured joint state and the estimated external wrench
``h_ext`` (environment on the robot, base frame, [N, Nm]) and returns the joint torque command.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .impedance import ImpedanceLaw
from .linalg import spd_solve
from .params import ControllerConfig
from .position_controller import PositionController
from .robot_model import RobotModel


def jacobian_transpose_pinv(J: np.ndarray, damping: float = 1e-6) -> np.ndarray:
    """J^-T (6, 7) = (J J^T + damping^2 I)^-1 J: maps joint torques to the TCP wrench h whose
    J^T h is closest to them (damped least squares)."""
    JJt = J @ J.T
    JJt.flat[:: JJt.shape[0] + 1] += damping * damping
    return spd_solve(JJt, J)


def wrench_from_joint_torques(J: np.ndarray, tau: np.ndarray, damping: float = 1e-6,
                              out: np.ndarray | None = None) -> np.ndarray:
    """h = J^-T tau (6,) [N, Nm] for joint torques tau (7,) [Nm] (:func:`jacobian_transpose_pinv`
    applied, solved for the one vector in a compiled kernel: ~1 us against ~7 us); into ``out``
    if given."""
    out = np.empty(J.shape[0]) if out is None else out
    J = np.ascontiguousarray(J, dtype=float)
    tau = np.ascontiguousarray(tau, dtype=float)
    if not kernels.damped_wrench(J, tau, damping * damping, out):
        out[:] = jacobian_transpose_pinv(J, damping) @ tau
    return out


class ImpedanceController:
    """Outer impedance law closing on h_ext, inner position controller tracking it."""

    def __init__(self, model: RobotModel, config: ControllerConfig, dt: float):
        self.model = model
        self.dt = dt
        self.config = config
        self.position = PositionController(model, config, dt)
        self.impedance: ImpedanceLaw | None = None

    def reset(self, q: np.ndarray) -> None:
        """Equilibrium x^d = the TCP pose at q; compliant frame at rest there."""
        p, R = self.model.forward_kinematics(q)
        c = self.config
        self.impedance = ImpedanceLaw(c.mass, c.stiffness, c.damping, p, R)
        self.position.reset(q)

    def set_config(self, config: ControllerConfig) -> None:
        """Apply a new (validated) gain set at the next sample."""
        self.config = config
        self.position.set_config(config)
        if self.impedance is not None:
            self.impedance.set_gains(config.mass, config.stiffness, config.damping)

    def set_equilibrium(self, p_d: np.ndarray, R_d: np.ndarray,
                        q_null: np.ndarray | None = None) -> None:
        """Move the impedance equilibrium x^d to (p_d (3,) [m], R_d (3, 3)) and, if given, the
        CLIK's null-space reference to q_null (7,) [rad] (see :mod:`.reference`). Call after
        :meth:`reset`; the compliant frame keeps its state and follows through M, D, K."""
        self.impedance.set_equilibrium(p_d, R_d)
        if q_null is not None:
            self.position.q_null[:] = q_null

    def step(self, q: np.ndarray, qd: np.ndarray, h_ext: np.ndarray) -> np.ndarray:
        imp = self.impedance
        imp.step(h_ext, self.dt)
        return self.position.step(q, qd, imp.p_c, imp.R_c, imp.twist)

    def reference(self) -> np.ndarray:
        return self.position.reference()
