"""Extended Kalman Filter for external joint torques, eq. (9)-(18) of Roveda et al.

State (28,) ``x = [qd, q, int q, tau_ext]``, input (21,) ``u = [qd_d, q_d, int q_d]`` (the
position controller's reference), measurement (14,) ``z = [qd, q]``.

The closed loop of the position controller with dynamics compensation is
``B(q) qdd = tau_PID + tau_ext`` with ``tau_PID = Kd (qd_d - qd) + Kp (q_d - q) + Ki (int q_d -
int q)`` and ``tau_ext`` the torque the environment applies to the joints (random walk). Its
discretisation at the control period is semi-implicit Euler, as the plant integrates:

    qd+     = qd + dt B(q)^-1 (tau_PID(x, u) + tau_ext)
    q+      = q + dt qd+
    int q+  = int q + dt q+
    tau_ext+ = tau_ext  (+ w)

The analytic Jacobian F uses d(B^-1 y)/dq from Pinocchio's ABA derivatives.
``int q`` is not observable from [qd, q] (an offset in it looks like a constant tau_ext of Ki
times the offset): the filter starts it equal to the controller's (0 before the first sample
plus dt q_0 at it, see :meth:`reset`) and the controller integrates the same way.

Diagnostics after each :meth:`step` (filterpy-style): ``x_prior``, ``P_prior``, ``x``
(posterior), ``P``, ``y`` innovation (14,), ``S`` (14, 14), ``K`` (28, 14), ``nis``.
"""

from __future__ import annotations

import numpy as np

from .conventions import N_JOINTS
from .linalg import spd_solve
from .params import EkfConfig
from .robot_model import RobotModel

N = N_JOINTS
NX = 4 * N
NZ = 2 * N


class PaperEKF:
    """The paper's EKF. ``pid_gains`` = (kp, kd, ki) (7,) each, the controller's PID gains."""

    def __init__(self, model: RobotModel, config: EkfConfig, pid_gains, dt: float):
        self.model = model
        self.dt = float(dt)
        self.set_config(config)
        self.set_pid_gains(*pid_gains)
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
        self._I = np.eye(NX)
        # Constant part of F: the identity rows of qd, q, int q, tau_ext (the dt terms of the
        # chain q+ = q + dt qd+, int q+ = int q + dt q+ are added on top, row block by block).
        self._F_const = np.eye(NX)

    # --- configuration --------------------------------------------------------------------
    def set_config(self, config: EkfConfig) -> None:
        """New covariances Q, R (the state and P are kept)."""
        self.config = config
        self.Q = np.diag(np.concatenate([
            config.process_noise_velocity, config.process_noise_position,
            config.process_noise_integral, config.process_noise_tau_ext]))
        self._q_diag = np.diag(self.Q).copy()
        self._torque_var = np.array(config.process_noise_torque, dtype=float)
        self.R = np.diag(np.concatenate([
            config.measurement_noise_velocity, config.measurement_noise_position]))

    def set_pid_gains(self, kp, kd, ki) -> None:
        """The controller's PID gains changed: the model follows (no jump in the estimate: the
        state, including tau_ext, is kept; only the future prediction changes)."""
        self.kp = np.array(kp, dtype=float)
        self.kd = np.array(kd, dtype=float)
        self.ki = np.array(ki, dtype=float)
        # d y / d x for y = Kd (qd_d - qd) + Kp (q_d - q) + Ki (int q_d - int q) + tau_ext.
        self._dy_dx = np.hstack([-np.diag(self.kd), -np.diag(self.kp), -np.diag(self.ki),
                                 np.eye(N)])
        self._gains = np.concatenate([self.kd, self.kp, self.ki])

    @property
    def tau_ext(self) -> np.ndarray:
        """Posterior estimate of tau_ext (7,) [Nm] (a view)."""
        return self.x[3 * N:]

    def reset(self, qd: np.ndarray, q: np.ndarray, int_q: np.ndarray | None = None,
              tau_ext: np.ndarray | None = None) -> None:
        """Initialise at the first measurement; ``int_q`` defaults to ``dt q`` (the controller's
        integral after its first sample)."""
        self.x[:N] = qd
        self.x[N:2 * N] = q
        self.x[2 * N:3 * N] = self.dt * q if int_q is None else int_q
        self.x[3 * N:] = 0.0 if tau_ext is None else tau_ext
        c = self.config
        self.P = np.diag(np.concatenate([
            c.measurement_noise_velocity, c.measurement_noise_position,
            self.dt**2 * c.measurement_noise_position,
            np.full(N, c.initial_covariance_tau_ext)]))
        self.initialized = True

    def reset_tau_ext(self) -> None:
        """Divergence recovery: tau_ext back to 0 with its initial variance, cross terms cleared."""
        self.x[3 * N:] = 0.0
        self.P[3 * N:, :] = 0.0
        self.P[:, 3 * N:] = 0.0
        self.P[3 * N:, 3 * N:] = np.eye(N) * self.config.initial_covariance_tau_ext

    # --- model ----------------------------------------------------------------------------
    def transition(self, x: np.ndarray, u: np.ndarray, with_jacobian: bool = True):
        """f(x, u) (28,) and, if asked, F = df/dx (28, 28)."""
        dt = self.dt
        q = x[N:2 * N]
        e = self._gains * (u - x[:3 * N])  # [Kd (qd_d - qd), Kp (q_d - q), Ki (iq_d - iq)]
        y = e[:N] + e[N:2 * N] + e[2 * N:] + x[3 * N:]
        a, Binv, da_dq = self.model.inverse_mass_times(q, y)
        xn = x.copy()
        xn[:N] += dt * a
        xn[N:2 * N] += dt * xn[:N]
        xn[2 * N:3 * N] += dt * xn[N:2 * N]
        if not with_jacobian:
            return xn, None
        F = self._F_const.copy()
        # d qd+/dx = [I 0 0 0] + dt (B^-1 dy/dx + [0 da/dq 0 0])
        Av = dt * (Binv @ self._dy_dx)
        Av[:, N:2 * N] += dt * da_dq
        F[:N] += Av
        F[N:2 * N] += dt * F[:N]
        F[2 * N:3 * N] += dt * F[N:2 * N]
        self.F = F
        return xn, F

    # --- filter ---------------------------------------------------------------------------
    def predict(self, u: np.ndarray) -> None:
        """Time update with the controller's reference u (21,) of the previous sample."""
        self.x, F = self.transition(self.x, u)
        G = F[:, 3 * N:]  # d f / d tau: how a torque disturbance enters the state
        P = F @ self.P @ F.T
        P += (G * self._torque_var) @ G.T
        P.flat[:: NX + 1] += self._q_diag  # Q is diagonal
        self.P = P
        # New arrays each step (update() does not modify them in place): no copies needed.
        self.x_prior = self.x
        self.P_prior = P

    def update(self, z: np.ndarray) -> None:
        """Measurement update with z = [qd, q] (14,), Joseph form."""
        P = self.P
        self.y = z - self.x[:NZ]
        self.S = P[:NZ, :NZ] + self.R
        # One factorisation of S for the gain and the NIS: S^-1 [P H^T]^T and S^-1 y.
        rhs = np.empty((NZ, NX + 1))
        rhs[:, :NX] = P[:NZ, :]  # (P H^T)^T = H P (P symmetric)
        rhs[:, NX] = self.y
        sol = spd_solve(self.S, rhs)
        self.K = sol[:, :NX].T
        self.nis = float(self.y @ sol[:, NX])
        self.x = self.x + self.K @ self.y
        # Joseph form (I - K H) P (I - K H)^T + K R K^T, written with H = [I_14 0]:
        # = P - K (H P) - (K (H P))^T + K S K^T, valid for any gain K.
        KHP = self.K @ P[:NZ, :]
        Pn = P - KHP
        Pn -= KHP.T
        Pn += (self.K @ self.S) @ self.K.T
        Pn += Pn.T
        Pn *= 0.5
        self.P = Pn

    def step(self, qd: np.ndarray, q: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One sample: predict with the previous reference, update with [qd, q]; tau_ext (7,)."""
        if not self.initialized:
            self.reset(qd, q)
            return self.tau_ext
        self.predict(u_prev)
        z = np.concatenate([qd, q])
        self.update(z)
        return self.tau_ext
