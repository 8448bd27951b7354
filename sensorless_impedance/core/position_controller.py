"""Inner position controller: CLIK (eq. 4), joint PID (eq. 5), dynamics compensation (eq. 7).

At each sample k, with measured (q, qd) and the compliant pose x_imp = (p_c, R_c) and twist
xd_imp from the impedance law:

    e_pc   = [p_c - p(q);  log(R_c R(q)^T)]                 (MEASURED pose, base frame)
    qd_d   = J(q_d)^# (xd_imp + K_pc e_pc) + N (k_null (q_0 - q_d))
    q_d   += dt qd_d ;  int q_d += dt q_d ;  int q += dt q
    tau_PID = Kp (q_d - q) + Kd (qd_d - qd) + Ki (int q_d - int q)
    tau     = tau_PID + C(q, qd) qd + g(q) + tau_f(qd)      (clipped to Franka's limits)

``J^#`` is the damped pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1`` and ``N = I - J^# J``.
The reference (qd_d, q_d, int q_d) is what the EKF takes as input; ``int q`` starts at 0 at the
first sample, as the EKF's does (see :mod:`.ekf`).
"""

from __future__ import annotations

import numpy as np

from .conventions import N_JOINTS, TAU_MAX, TAU_RATE_MAX
from . import kernels
from .params import ControllerConfig
from .robot_model import RobotModel


class PositionController:
    """CLIK + PID + dynamics compensation. Call :meth:`reset` with the first sample.

    The reference is kept as one (21,) array ``ref = [qd_d; q_d; int q_d]`` and the measured
    state as ``meas = [qd; q; int q]``, so the PID is ``sum of blocks of G (ref - meas)``.
    """

    def __init__(self, model: RobotModel, config: ControllerConfig, dt: float):
        self.model = model
        self.dt = dt
        self.ref = np.zeros(3 * N_JOINTS)
        self.meas = np.zeros(3 * N_JOINTS)
        self.q_null = np.zeros(N_JOINTS)
        self.tau = np.zeros(N_JOINTS)
        self.tau_pid = np.zeros(N_JOINTS)
        self.e_pc = np.zeros(6)
        self.started = False
        self.set_config(config)

    @property
    def qd_d(self) -> np.ndarray:
        return self.ref[:N_JOINTS]

    @property
    def q_d(self) -> np.ndarray:
        return self.ref[N_JOINTS:2 * N_JOINTS]

    @property
    def iq_d(self) -> np.ndarray:
        return self.ref[2 * N_JOINTS:]

    @property
    def iq(self) -> np.ndarray:
        """Integral of the measured q since the first sample (7,) [rad s]."""
        return self.meas[2 * N_JOINTS:]

    def set_config(self, config: ControllerConfig) -> None:
        """New gains, applied from the next sample on (the integrators are kept)."""
        self.config = config
        self._gains = np.concatenate([config.kd, config.kp, config.ki])

    def reset(self, q: np.ndarray) -> None:
        """Start at rest at the measured q: q_d = q, integrals 0."""
        self.ref[:] = 0.0
        self.meas[:] = 0.0
        self.ref[N_JOINTS:2 * N_JOINTS] = q
        self.q_null[:] = q
        self.started = False

    def reference(self) -> np.ndarray:
        """(21,) [qd_d; q_d; int q_d] of the last sample (the EKF's input), a copy."""
        return self.ref.copy()

    def step(self, q: np.ndarray, qd: np.ndarray, p_c: np.ndarray, R_c: np.ndarray,
             twist_c: np.ndarray) -> np.ndarray:
        """Joint torque command (7,) [Nm] for the measured (q, qd) and compliant pose/twist."""
        c = self.config
        m = self.model
        p, R = m.forward_kinematics(q)
        J = m.jacobian(self.ref[N_JOINTS:2 * N_JOINTS])
        kernels.clik_pid(self.ref, self.meas, q, qd, p_c, R_c, twist_c, p, R, J, self._gains,
                         c.k_pc, c.k_null, self.q_null, c.pinv_damping, self.dt, self.e_pc,
                         self.tau_pid)
        tau = self.tau_pid + m.nonlinear_effects(q, qd)
        if not c.compensate_gravity:
            tau -= m.gravity(q)
        if c.compensate_friction:
            tau += m.friction(qd)
        self.tau = kernels.clip_command(tau, TAU_MAX, self.tau, TAU_RATE_MAX * self.dt,
                                        self.started)
        self.started = True
        return self.tau
