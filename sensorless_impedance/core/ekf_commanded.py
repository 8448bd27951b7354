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

Analytic Jacobian ``F = df/dx`` from the ABA derivatives on the full model (with C and g):
``da/dq``, ``da/dqd`` and ``da/dtau = B^-1``, and the friction term ``-B^-1 diag(tau_f')``. For
a chain of revolute joints (the Panda's model, calibrated or not) the sample is one compiled
call, its dynamics from :func:`.kernels.chain_aba_derivatives`; for any other model they come
from Pinocchio's ``computeABADerivatives``.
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

from . import kernels
from .conventions import FRICTION_P1, FRICTION_P2, FRICTION_P3, N_JOINTS
from .ekf import JointTorqueEKF
from .params import EkfCommandedConfig
from .robot_model import FRICTION_OFFSET, RobotModel

N = N_JOINTS
NX = 3 * N
NZ = 2 * N
#: Topic prefix of this observer's estimates (``/<prefix>/external_joint_torques``).
PREFIX = "ekf_commanded_torque_observer"


class CommandedTorqueEKF(JointTorqueEKF):
    """EKF on ``B qdd = tau - C qd - g - tau_f + tau_ext`` with the applied torque as input.

    Args:
        model: the observer's robot model (with its armature and, if any, calibration).
        config: covariances (:data:`.params.EKF_COMMANDED_SPECS`).
        dt: sample period [s].
    """

    NX = NX

    def __init__(self, model: RobotModel, config: EkfCommandedConfig, dt: float):
        self._pin_model = model.model
        self._pin_data = model.model.createData()
        self._tau = np.zeros(N)
        self._dfric = np.zeros(N)
        # The dynamics of the last step when the compiled step computes them
        # (kernels.commanded_ekf_chain_step): a, B^-1, da/dq, da/dqd.
        self._a = np.zeros(N)
        self._Binv = np.zeros((N, N))
        self._da_dq = np.zeros((N, N))
        self._da_dv = np.zeros((N, N))
        super().__init__(model, config, dt)

    def _process_noise_blocks(self, config: EkfCommandedConfig) -> list[np.ndarray]:
        return [config.process_noise_velocity, config.process_noise_position,
                config.process_noise_tau_ext]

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

    # --- model ----------------------------------------------------------------------------
    def _applied(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The torque the model's joints take at x, ``u - tau_f(qd) + tau_ext`` (7,) [Nm], and
        ``d tau_f / d qd`` (7,) [Nm s/rad], the model's friction (the nominal Gaz model in one
        compiled call; a calibration's through its friction model). Arrays of the filter,
        overwritten by the next call."""
        tau, dfric = self._tau, self._dfric
        m = self.model
        if m.friction_model is None:
            kernels.gaz_applied_torque(x, u, FRICTION_P1, FRICTION_P2, FRICTION_P3,
                                       FRICTION_OFFSET, m.friction_scale, tau, dfric)
        else:
            qd = x[:N]
            tau[:] = u - m.friction(qd) + x[2 * N:]
            dfric[:] = m.friction_jacobian_diag(qd)
        return tau, dfric

    def _predict_update(self, qd, q, u):
        x = self.x
        m = self.model
        if m.chain is not None:
            # The dynamics (kernels.chain_aba_derivatives) and the nominal friction compiled
            # with the step: one call (a calibration's friction computed here first).
            gaz = m.friction_model is None
            if not gaz:
                self._applied(x, u)
            nis, ok, dynamics_ok = kernels.commanded_ekf_chain_step(
                x, self.P, u, m.chain, m.gravity_vector, gaz, FRICTION_P1, FRICTION_P2,
                FRICTION_P3, FRICTION_OFFSET, m.friction_scale, self.dt, qd, q, self._q_diag,
                self.torque_var, self._r_diag, self.F, self.x_prior, self.P_prior, self.K,
                self.S, self.y, self._tau, self._dfric, self._a, self._Binv, self._da_dq,
                self._da_dv)
            if dynamics_ok:
                return nis, ok
        tau, dfric = self._applied(x, u)
        da_dq, da_dv, Binv = pin.computeABADerivatives(self._pin_model, self._pin_data,
                                                       x[N:2 * N], x[:N], tau)
        return kernels.commanded_ekf_step(x, self.P, self._pin_data.ddq, Binv, da_dq, da_dv,
                                          dfric, self.dt, qd, q, self._q_diag, self.torque_var,
                                          self._r_diag, self.F, self.x_prior, self.P_prior,
                                          self.K, self.S, self.y)

    def run(self, qd, q, u, start, stop, health, tau):
        m = self.model
        if m.chain is None or m.friction_model is not None:
            return None
        k, code, self.nis, self.update_ok = kernels.commanded_ekf_chain_run(
            self.x, self.P, u, m.chain, m.gravity_vector, FRICTION_P1, FRICTION_P2, FRICTION_P3,
            FRICTION_OFFSET, m.friction_scale, self.dt, qd, q, start, stop, self._q_diag,
            self.torque_var, self._r_diag, self.F, self.x_prior, self.P_prior, self.K, self.S,
            self.y, self._tau, self._dfric, self._a, self._Binv, self._da_dq, self._da_dv,
            self.nis, self.update_ok, health.nis_window, health.window_state,
            health.sample_cap, health.bound, health.rel_tol, tau)
        return k, code

    def transition(self, x: np.ndarray, u: np.ndarray, with_jacobian: bool = True):
        """f(x, u) (21,) for the applied torque u (7,) [Nm] and, if asked, F = df/dx (21, 21),
        new arrays (the filter's own step computes the same in
        :func:`.kernels.commanded_ekf_step`)."""
        dt = self.dt
        qd, q = x[:N], x[N:2 * N]
        tau, dfric = self._applied(x, u)
        if not with_jacobian:
            a = pin.aba(self._pin_model, self._pin_data, q, qd, tau)
            xn = x.copy()
            xn[:N] += dt * a
            xn[N:2 * N] += dt * xn[:N]
            return xn, None
        da_dq, da_dv, Binv = pin.computeABADerivatives(self._pin_model, self._pin_data, q, qd, tau)
        F = np.empty((NX, NX))
        xn = kernels.commanded_transition(x, self._pin_data.ddq, Binv, da_dq, da_dv, dfric, dt, F)
        return xn, F
