"""Extended Kalman Filter for external joint torques, eq. (9)-(18) of Roveda et al.

State (28,) ``x = [qd, q, int q, tau_ext]``, input (21,) ``u = [qd_d, q_d, int q_d]`` (the
position controller's reference), measurement (14,) ``z = [qd, q]``.

The closed loop of the position controller with dynamics compensation is
``B(q) qdd = tau_PID + tau_ext`` with
``tau_PID = B_c(q) [Kd (qd_d - qd) + Kp (q_d - q) + Ki (int q_d - int q)]`` (the controller's
inertia-shaped PID, :mod:`.position_controller`; B_c is the controller's model, the filter's own
B unless it is calibrated) and ``tau_ext`` the torque the environment applies to the joints
(random walk). Its
discretisation at the control period is semi-implicit Euler, as the plant integrates:

    qd+     = qd + dt B(q)^-1 (tau_PID(x, u) + tau_ext)     (= qd + dt (e + B^-1 tau_ext) when
                                                    B_c = B, e the PID's acceleration)
    q+      = q + dt qd+
    int q+  = int q + dt q+
    tau_ext+ = tau_ext  (+ w)

The analytic Jacobian F uses d(B^-1 y)/dq at rest
(:meth:`.robot_model.RobotModel.inverse_mass_times`: the compiled chain dynamics of
:func:`.kernels.chain_dynamics`, Pinocchio's ABA derivatives for another chain).
``int q`` is not observable from [qd, q] (an offset in it looks like a constant tau_ext of Ki
times the offset): the filter starts it equal to the controller's (0 before the first sample
plus dt q_0 at it, see :meth:`reset`) and the controller integrates the same way.

Diagnostics after each :meth:`step` (filterpy-style): ``x_prior``, ``P_prior``, ``x``
(posterior), ``P``, ``y`` innovation (14,), ``S`` (14, 14), ``K`` (28, 14), ``nis``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from . import kernels
from .conventions import N_JOINTS
from .params import EkfConfig
from .robot_model import RobotModel

N = N_JOINTS
NX = 4 * N
NZ = 2 * N
_EYE = np.eye(N)
_ZERO = np.zeros(N)


def same_dynamics(a: RobotModel, b: RobotModel) -> bool:
    """Whether two models have the same B(q): both uncalibrated with equal armature."""
    return (a is b) or (a.calibration is None and b.calibration is None
                        and np.array_equal(a.model.armature, b.model.armature))


def steady_kalman_gain(F: np.ndarray, G: np.ndarray, torque_var: np.ndarray, q_diag: np.ndarray,
                       r_diag: np.ndarray, doublings: int = 14) -> np.ndarray:
    """The Kalman gain (nx, nz) an EKF with constant F (nx, nx), process noise
    ``Qn = G diag(torque_var) G^T + diag(q_diag)``, ``H = [I 0]`` and ``R = diag(r_diag)`` reaches
    at rest: the prior covariance of ``P = F P F^T + Qn - F P H^T (H P H^T + R)^-1 H P F^T`` after
    ``2^doublings`` steps from 0, by the structure-preserving doubling algorithm (each doubling
    is the recursion over twice as many steps; the unobservable offset of ``int q`` keeps P from
    converging in one direction, which the gain does not depend on), then
    ``K = P H^T (H P H^T + R)^-1``."""
    nx, nz = F.shape[0], r_diag.shape[0]
    A = F.T.copy()
    Gm = np.zeros((nx, nx))
    Gm[:nz, :nz] = np.diag(1.0 / r_diag)  # H^T R^-1 H
    Hm = (G * torque_var) @ G.T + np.diag(q_diag)
    eye = np.eye(nx)
    for _ in range(doublings):
        W = eye + Gm @ Hm
        WA = np.linalg.solve(W, A)
        WG = np.linalg.solve(W, Gm)
        A, Gm, Hm = A @ WA, Gm + A @ WG @ A.T, Hm + A.T @ Hm @ WA
        Hm = 0.5 * (Hm + Hm.T)
        Gm = 0.5 * (Gm + Gm.T)
    P = Hm
    S = P[:nz, :nz] + np.diag(r_diag)
    return np.linalg.solve(S, P[:nz, :]).T


class JointTorqueEKF:
    """What every external-torque EKF here shares: the state ends with ``tau_ext`` (7,) (a
    random walk), the measurement is ``z = [qd, q]`` (``H = [I_14 0]``), the process noise is a
    diagonal Q per block plus a joint-torque variance entering through ``G = df/dtau_ext``, and the
    update is Joseph-form (compiled kernels, :mod:`.kernels`: one call a sample, which writes
    the arrays below in place).

    Subclasses set ``NX`` and define ``transition(x, u)``, ``reset(qd, q, ...)`` and
    ``_process_noise_blocks(config)`` (the diagonal of Q in state order).

    Diagnostics after each :meth:`step` (filterpy-style): ``x_prior`` (NX,), ``P_prior``
    (NX, NX), ``x`` (posterior), ``P``, ``F`` (NX, NX), ``y`` innovation (14,), ``S`` (14, 14),
    ``K`` (NX, 14), ``nis``, ``update_ok`` (False when S was not positive-definite and the prior
    was kept). Each is one array the filter overwrites at every step: copy it to keep it.
    """

    NX: int = 0

    def __init__(self, model: RobotModel, config, dt: float):
        nx = self.NX
        self.model = model
        self.dt = float(dt)
        self._te = nx - N  # first index of tau_ext in the state
        self.set_config(config)
        self.x = np.zeros(nx)
        self.P = np.eye(nx)
        self.x_prior = np.zeros(nx)
        self.P_prior = np.eye(nx)
        self.F = np.eye(nx)
        self.y = np.zeros(NZ)
        self.S = np.eye(NZ)
        self.K = np.zeros((nx, NZ))
        self.nis = 0.0
        self.initialized = False
        self.update_ok = True

    # --- configuration --------------------------------------------------------------------
    def _process_noise_blocks(self, config) -> list[np.ndarray]:
        raise NotImplementedError

    def set_config(self, config) -> None:
        """New covariances Q, R (the state and P are kept)."""
        self.config = config
        self._q_diag = np.concatenate(self._process_noise_blocks(config))
        self.Q = np.diag(self._q_diag)
        #: Variance per step of the unmodelled joint torque (7,) [Nm^2], entering through df/dtau.
        self.torque_var = np.array(config.process_noise_torque, dtype=float)
        self._r_diag = np.concatenate([config.measurement_noise_velocity,
                                       config.measurement_noise_position])
        self.R = np.diag(self._r_diag)

    @property
    def tau_ext(self) -> np.ndarray:
        """Posterior estimate of tau_ext (7,) [Nm] (a view)."""
        return self.x[self._te:]

    def reset_tau_ext(self) -> None:
        """Divergence recovery: tau_ext back to 0 with its initial variance, cross terms cleared."""
        te = self._te
        self.x[te:] = 0.0
        self.P[te:, :] = 0.0
        self.P[:, te:] = 0.0
        self.P[te:, te:] = np.eye(N) * self.config.initial_covariance_tau_ext

    # --- filter ---------------------------------------------------------------------------
    def _predict_update(self, qd: np.ndarray, q: np.ndarray, u: np.ndarray) -> tuple[float, bool]:
        """Prediction with the input u of the last period and update with [qd, q], in one
        compiled call writing F, x_prior, P_prior, x, P, K, S, y; returns (nis, ok) (see
        :func:`.kernels.joseph_update`)."""
        raise NotImplementedError

    def steady_gain(self, F: np.ndarray, doublings: int = 14) -> np.ndarray:
        """The Kalman gain (NX, 14) this filter reaches at rest with a constant Jacobian F
        (:func:`steady_kalman_gain` with its own covariances)."""
        return steady_kalman_gain(F, np.ascontiguousarray(F[:, self._te:]), self.torque_var,
                                  self._q_diag, self._r_diag, doublings)

    def run(self, qd: np.ndarray, q: np.ndarray, u: np.ndarray, start: int, stop: int,
            health, tau: np.ndarray) -> tuple[int, int] | None:
        """Samples ``start .. stop - 1`` of a recording, each :meth:`step` and then
        ``health``'s test (:meth:`.safety.EkfHealth.code`), in one compiled call: qd, q (N, 7)
        and u (N, 7 or 21, this filter's input, row k the one sample k takes) C-contiguous
        float64; writes ``tau[k]`` (7,), tau_ext after sample k's step. Stops after the first
        sample whose health is not OK, which the caller recovers (:meth:`.safety.EkfHealth.
        recover`), or before a sample whose dynamics the compiled chain refused, which the
        caller steps. Returns (k, code): the sample it stopped at (``stop``: all done) and its
        health code (:data:`.kernels.DYNAMICS_REFUSED`: not stepped); None where this filter
        has no compiled run (then the caller steps each sample)."""
        return None

    def step(self, qd: np.ndarray, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One sample: predict with the input of the last period,
        ``P_prior = F P F^T + G diag(process_noise_torque) G^T + Q`` with ``G = df/dtau_ext``
        (:func:`.kernels.chain_covariance_predict`), then update with z = [qd, q] in Joseph form
        (:func:`.kernels.joseph_update`); returns tau_ext (7,) [Nm] (a view of the state,
        overwritten by the next step). If S is not positive-definite the update is skipped
        (``update_ok`` False), the prior is kept and y, S, K, nis stay those of the last
        update. The first call initialises at the measurement."""
        if not self.initialized:
            self.reset(qd, q)
            return self.tau_ext
        nis, ok = self._predict_update(qd, q, u)
        self.update_ok = ok
        if ok:
            self.nis = nis
        return self.tau_ext


class PaperEKF(JointTorqueEKF):
    """The paper's EKF. ``pid_gains`` = (kp, kd, ki) (7,) each, the controller's PID gains; the
    input u of :meth:`step` is the controller's reference of the previous sample (21,)."""

    NX = NX

    def __init__(self, model: RobotModel, config: EkfConfig, pid_gains, dt: float,
                 pid_model: RobotModel | None = None):
        self.set_pid_gains(*pid_gains)
        super().__init__(model, config, dt)
        self.set_pid_model(pid_model)
        # The filter's dynamics of the last step (a = B^-1 tau_ext, B^-1, da/dq), when the
        # compiled step computes them (kernels.paper_ekf_chain_step).
        self._a = np.zeros(N)
        self._Binv = np.zeros((N, N))
        self._da_dq = np.zeros((N, N))

    def set_pid_model(self, pid_model: RobotModel | None) -> None:
        """The controller's model, whose B(q) shapes its PID (None: the filter's own)."""
        #: None when the controller's B(q) is the filter's own.
        self.pid_model = None if pid_model is None or same_dynamics(pid_model, self.model) \
            else pid_model
        if self.pid_model is not None:
            self._pid_data = self.pid_model.model_nograv.createData()

    def _process_noise_blocks(self, config: EkfConfig) -> list[np.ndarray]:
        return [config.process_noise_velocity, config.process_noise_position,
                config.process_noise_integral, config.process_noise_tau_ext]

    def set_pid_gains(self, kp, kd, ki) -> None:
        """The controller's PID gains (7,) each (accelerations: kp [1/s^2], kd [1/s], ki [1/s^3]),
        used from the NEXT :meth:`step` on.

        Contract: call it between the step that receives the last reference the controller
        computed with the old gains and the step that receives the first reference computed
        with the new ones (with the runner's order, one sample after the controller switched;
        :meth:`.runner.ClosedLoop.set_controller_config` does that). The state and P are kept,
        so the estimate does not jump; a gain set applied one sample early or late is a
        one-period model error of (delta gains) x (tracking error).
        """
        self.kp = np.array(kp, dtype=float)
        self.kd = np.array(kd, dtype=float)
        self.ki = np.array(ki, dtype=float)
        self._gains = np.concatenate([self.kd, self.kp, self.ki])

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

    # --- model ----------------------------------------------------------------------------
    def _dynamics(self, x: np.ndarray, u: np.ndarray):
        """What the transition needs of the model at x: ``(a, add_pid, Binv, BinvBc, da_dq)``
        (see :func:`.kernels.paper_ekf_step`); with the controller's B the filter's own,
        ``a = B^-1 tau_ext`` and the PID's acceleration is added in the kernel."""
        q = x[N:2 * N]
        if self.pid_model is None:
            # a = e + B^-1 tau_ext: its q-derivative is that of B^-1 tau_ext at fixed tau_ext.
            a_tau, Binv, da_dq = self.model.inverse_mass_times(q, x[3 * N:])
            return a_tau, True, Binv, _EYE, da_dq
        e = kernels.pid_acceleration(x, u, self._gains)
        Bc = self.pid_model.mass_matrix(q)
        a, Binv, da_dq = self.model.inverse_mass_times(q, Bc @ e + x[3 * N:])
        pm = self.pid_model.model_nograv
        dBe_dq, _, _ = pin.computeRNEADerivatives(pm, self._pid_data, q, _ZERO, e)
        return a, False, Binv, Binv @ Bc, da_dq + Binv @ dBe_dq

    def _predict_update(self, qd, q, u):
        chain = self.model.chain
        if self.pid_model is None and chain is not None:
            # The filter's dynamics compiled with the step (kernels.chain_dynamics): one call.
            nis, ok, dynamics_ok = kernels.paper_ekf_chain_step(
                self.x, self.P, u, self._gains, chain, self.dt, qd, q, self._q_diag,
                self.torque_var, self._r_diag, self.F, self.x_prior, self.P_prior, self.K,
                self.S, self.y, self._a, self._Binv, self._da_dq)
            if dynamics_ok:
                return nis, ok
        a, add_pid, Binv, BinvBc, da_dq = self._dynamics(self.x, u)
        return kernels.paper_ekf_step(self.x, self.P, u, self._gains, a, add_pid, Binv, BinvBc,
                                      da_dq, self.dt, qd, q, self._q_diag, self.torque_var,
                                      self._r_diag, self.F, self.x_prior, self.P_prior, self.K,
                                      self.S, self.y)

    def run(self, qd, q, u, start, stop, health, tau):
        chain = self.model.chain
        if self.pid_model is not None or chain is None:
            return None
        k, code, self.nis, self.update_ok = kernels.paper_ekf_chain_run(
            self.x, self.P, u, self._gains, chain, self.dt, qd, q, start, stop, self._q_diag,
            self.torque_var, self._r_diag, self.F, self.x_prior, self.P_prior, self.K, self.S,
            self.y, self._a, self._Binv, self._da_dq, self.nis, self.update_ok,
            health.nis_window, health.window_state, health.sample_cap, health.bound,
            health.rel_tol, tau)
        return k, code

    def transition(self, x: np.ndarray, u: np.ndarray, with_jacobian: bool = True):
        """f(x, u) (28,) and, if asked, F = df/dx (28, 28), new arrays (see
        :func:`.kernels.ekf_transition`; the filter's own step computes the same in
        :func:`.kernels.paper_ekf_step`)."""
        a, add_pid, Binv, BinvBc, da_dq = self._dynamics(x, u)
        if add_pid:
            a = kernels.pid_acceleration(x, u, self._gains) + a
        F = np.empty((NX, NX))
        xn = kernels.ekf_transition(x, a, Binv, BinvBc, da_dq, self._gains, self.dt, F)
        return xn, (F if with_jacobian else None)
