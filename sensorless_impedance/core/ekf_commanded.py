"""Commanded-torque EKF: the external joint torques from the torque applied to the joints.

Unlike the paper's EKF (:mod:`.ekf`), this filter knows nothing of the position controller: its
input is the torque the motors applied to the joints (the joint state's ``effort``: the command
after Franka's limits, see :mod:`.plant`), so it works for any torque-controlled robot and on any
recording in this package's format.

State (21,) ``x = [qd, q, tau_ext]``, input (7,) ``u = tau`` [Nm] applied over the last period,
measurement (14,) ``z = [qd, q]``. Model, with ``tau_ext`` the torque the environment applies to
the joints (:mod:`.conventions`) and ``tau_f`` the friction torque the motors must add::

    B(q) qdd = tau - C(q, qd) qd - g(q) - tau_f(qd) + tau_ext

discretised at the control period by semi-implicit Euler, as the plant integrates::

    qd+      = qd + dt ABA(q, qd, tau - tau_f(qd) + tau_ext)
    q+       = q + dt qd+
    tau_ext+ = tau_ext  (+ w, a random walk)

Analytic Jacobian ``F = df/dx`` from Pinocchio's ABA derivatives on the full model (with C and
g): ``da/dq``, ``da/dqd`` and ``da/dtau = B^-1``, and the friction term ``-B^-1 diag(tau_f')``.
The process noise is that of :class:`.ekf.PaperEKF`: a diagonal Q per block plus a torque
variance entering through ``G = df/dtau_ext`` (``dt B^-1`` on qd); the update is Joseph-form.

Timing (as the runner feeds it): at sample k, predict from the posterior of k-1 with
``effort_k`` (the torque applied over [k-1, k]), then update with ``[qd_k, q_k]``.

Diagnostics after each :meth:`step` (filterpy-style): ``x_prior`` (21,), ``P_prior`` (21, 21),
``x`` (posterior), ``P``, ``F`` (21, 21), ``y`` innovation (14,), ``S`` (14, 14), ``K`` (21, 14),
``nis`` (normalised innovation squared, scalar).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .conventions import N_JOINTS
from . import kernels
from .params import EkfCommandedConfig
from .robot_model import RobotModel

N = N_JOINTS
NX = 3 * N
NZ = 2 * N
#: Topic prefix of this observer's estimates (``/<prefix>/external_joint_torques``).
PREFIX = "ekf_commanded_torque_observer"


class CommandedTorqueEKF:
    """EKF on ``B qdd = tau - C qd - g - tau_f + tau_ext`` with the applied torque as input.

    Args:
        model: the observer's robot model (with its armature and, if any, calibration).
        config: covariances (:data:`.params.EKF_COMMANDED_SPECS`).
        dt: sample period [s].
    """

    def __init__(self, model: RobotModel, config: EkfCommandedConfig, dt: float):
        self.model = model
        self.dt = float(dt)
        self._pin_model = model.model
        self._pin_data = model.model.createData()
        self.set_config(config)
        self.x = np.zeros(NX)
        self.P = np.eye(NX)
        self.x_prior = np.zeros(NX)
        self.P_prior = np.eye(NX)
        self.F = np.eye(NX)
        self.y = np.zeros(NZ)
        self.S = np.eye(NZ)
        self.K = np.zeros((NX, NZ))
        self.nis = 0.0
        self.initialized = False
        self.update_ok = True
        self._z = np.zeros(NZ)

    # --- configuration --------------------------------------------------------------------
    def set_config(self, config: EkfCommandedConfig) -> None:
        """New covariances Q, R (the state and P are kept)."""
        self.config = config
        self._q_diag = np.concatenate([config.process_noise_velocity,
                                       config.process_noise_position,
                                       config.process_noise_tau_ext])
        self.Q = np.diag(self._q_diag)
        self._torque_var = np.array(config.process_noise_torque, dtype=float)
        self._r_diag = np.concatenate([config.measurement_noise_velocity,
                                       config.measurement_noise_position])
        self.R = np.diag(np.concatenate([config.measurement_noise_velocity,
                                         config.measurement_noise_position]))

    @property
    def tau_ext(self) -> np.ndarray:
        """Posterior estimate of tau_ext (7,) [Nm] (a view)."""
        return self.x[2 * N:]

    def reset(self, qd: np.ndarray, q: np.ndarray, tau_ext: np.ndarray | None = None) -> None:
        """Initialise at the first measurement."""
        self.x[:N] = qd
        self.x[N:2 * N] = q
        self.x[2 * N:] = 0.0 if tau_ext is None else tau_ext
        c = self.config
        self.P = np.diag(np.concatenate([c.measurement_noise_velocity,
                                         c.measurement_noise_position,
                                         np.full(N, c.initial_covariance_tau_ext)]))
        self.initialized = True

    def reset_tau_ext(self) -> None:
        """Divergence recovery: tau_ext back to 0 with its initial variance, cross terms cleared."""
        self.x[2 * N:] = 0.0
        self.P[2 * N:, :] = 0.0
        self.P[:, 2 * N:] = 0.0
        self.P[2 * N:, 2 * N:] = np.eye(N) * self.config.initial_covariance_tau_ext

    # --- model ----------------------------------------------------------------------------
    def transition(self, x: np.ndarray, u: np.ndarray, with_jacobian: bool = True):
        """f(x, u) (21,) for the applied torque u (7,) [Nm] and, if asked, F = df/dx (21, 21)."""
        dt = self.dt
        qd, q, tau_ext = x[:N], x[N:2 * N], x[2 * N:]
        tau = u - self.model.friction(qd) + tau_ext
        xn = x.copy()
        if not with_jacobian:
            a = pin.aba(self._pin_model, self._pin_data, q, qd, tau)
            xn[:N] += dt * a
            xn[N:2 * N] += dt * xn[:N]
            return xn, None
        da_dq, da_dv, Binv = pin.computeABADerivatives(self._pin_model, self._pin_data, q, qd, tau)
        F = np.empty((NX, NX))
        xn = kernels.commanded_transition(x, self._pin_data.ddq, Binv, da_dq, da_dv,
                                          self.model.friction_jacobian_diag(qd), dt, F)
        self.F = F
        return xn, F

    # --- filter ---------------------------------------------------------------------------
    def predict(self, u: np.ndarray) -> None:
        """Time update with the torque u (7,) [Nm] applied over the last period:
        P = F P F^T + G diag(process_noise_torque) G^T + Q, G = df/dtau."""
        self.x, F = self.transition(self.x, u)
        self.P = kernels.covariance_predict(F, self.P, self._q_diag, self._torque_var, 2 * N)
        self.x_prior = self.x
        self.P_prior = self.P

    def update(self, z: np.ndarray) -> None:
        """Measurement update with z = [qd, q] (14,), Joseph form (the paper EKF's kernel,
        :func:`.kernels.measurement_update`). If S is not positive-definite the prior is kept
        (``update_ok`` False)."""
        x, P, K, S, y, nis, ok = kernels.measurement_update(self.x, self.P, z, self._r_diag)
        self.update_ok = ok
        if ok:
            self.x, self.P, self.K, self.S, self.y, self.nis = x, P, K, S, y, nis

    def step(self, qd: np.ndarray, q: np.ndarray, tau_applied: np.ndarray) -> np.ndarray:
        """One sample: predict with the torque applied since the previous sample, update with
        [qd, q]; returns tau_ext (7,) [Nm]. The first call initialises."""
        if not self.initialized:
            self.reset(qd, q)
            return self.tau_ext
        self.predict(tau_applied)
        self._z[:N] = qd
        self._z[N:] = q
        self.update(self._z)
        return self.tau_ext
