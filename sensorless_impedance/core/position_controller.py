"""Inner position controller: CLIK (eq. 4), joint PID (eq. 5), dynamics compensation (eq. 7).

At each sample k, with measured (q, qd) and the compliant pose x_imp = (p_c, R_c) and twist
xd_imp from the impedance law:

    e_pc   = [p_c - p(q);  log(R_c R(q)^T)]                 (MEASURED pose, base frame)
    qd_d   = J(q_d)^# (xd_imp + K_pc e_pc) + N (k_null (q_0 - q_d))
    q_d   += dt qd_d ;  int q_d += dt q_d ;  int q += dt q
    tau_PID = B(q) [Kp (q_d - q) + Kd (qd_d - qd) + Ki (int q_d - int q)]
    tau     = tau_PID + C(q, qd) qd + g(q) + tau_f(qd)      (clipped to Franka's limits)

The PID gains are accelerations (Kp [1/s^2], Kd [1/s], Ki [1/s^3], diagonal) shaped by the
joint-space inertia B(q): with the compensation exact, the closed loop is
``qdd = Kp e + Kd e_dot + Ki int e + B(q)^-1 tau_ext``, the same seven decoupled loops at every
configuration. (Constant joint-torque gains give loops whose speed follows B(q): about a
stretched arm the heavy joints' loops slow down below the CLIK's, and where joints 1 and 3 align
the light mode between them makes the derivative gain too large for a late command;
:mod:`.stability` shows both.) It is still the paper's structure, ``B qdd = tau_PID + tau_ext``
with tau_PID known from the reference and the state, which the EKF models.

``J^#`` is the damped pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1`` and ``N = I - J^# J``.
The reference (qd_d, q_d, int q_d) is what the EKF takes as input; ``int q`` starts at 0 at the
first sample, as the EKF's does (see :mod:`.ekf`).
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .conventions import N_JOINTS, TAU_MAX, TAU_RATE_MAX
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
             twist_c: np.ndarray, J: np.ndarray | None = None,
             damping: float | None = None) -> np.ndarray:
        """Joint torque command (7,) [Nm] for the measured (q, qd) and compliant pose/twist.
        ``J``: the TCP Jacobian at q_d if already computed; ``damping``: the pseudo-inverse's
        lambda for this sample (default the config's ``pinv_damping``)."""
        c = self.config
        m = self.model
        p, R = m.forward_kinematics(q)
        #: TCP pose of the measured q (base frame) of the last step: for the node's current_pose.
        self.p_meas, self.R_meas = p, R
        if J is None:
            J = m.jacobian(self.ref[N_JOINTS:2 * N_JOINTS])
        B = m.mass_matrix(q)
        lam = c.pinv_damping if damping is None else damping
        kernels.clik_pid(self.ref, self.meas, q, qd, p_c, R_c, twist_c, p, R, J, B, self._gains,
                         c.k_pc, c.k_null, self.q_null, lam, self.dt, self.e_pc, self.tau_pid)
        tau = self.tau_pid + m.nonlinear_effects(q, qd)
        if not c.compensate_gravity:
            tau -= m.gravity(q)
        if c.compensate_friction:
            tau += m.friction(qd)
        self.tau = kernels.clip_command(tau, TAU_MAX, self.tau, TAU_RATE_MAX * self.dt,
                                        self.started)
        self.started = True
        return self.tau


# --- stability of the joint PID loop -----------------------------------------------------------

def pid_loop_matrices(kp, kd, ki, dt: float) -> np.ndarray:
    """Transition matrices (..., 3, 3) of one joint's PID loop, gains broadcast against each other.

    With the dynamics compensated and the PID shaped by B(q), joint i obeys qdd = e_i (the PID's
    acceleration), integrated by the plant's semi-implicit Euler. The PID of
    :func:`.kernels.clik_pid` at sample k uses the measured qd_k, q_k and iq_k = iq_{k-1} + dt q_k,
    so about a still reference the state x = [qd, q, iq] evolves as

        qd+ = qd - dt (kd qd + kp q + ki iq),  q+ = q + dt qd+,  iq+ = iq + dt q+

    (the EKF's transition, :func:`.kernels.ekf_transition`), the same at every configuration.
    """
    kp, kd, ki = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (kp, kd, ki)))
    row = np.stack([1.0 - dt * kd, -dt * kp, -dt * ki], axis=-1)  # d qd+ / d x
    A = np.zeros(kp.shape + (3, 3))
    A[..., 0, :] = row
    A[..., 1, :] = dt * row
    A[..., 1, 1] += 1.0
    A[..., 2, :] = dt * A[..., 1, :]
    A[..., 2, 2] += 1.0
    return A


def pid_loop_spectral_radius(kp, kd, ki, dt: float) -> np.ndarray:
    """Largest root magnitude (broadcast shape) of the closed joint PID loop of
    :func:`pid_loop_matrices`; < 1 iff the loop is asymptotically stable. With ki = 0 the
    integral is not in the loop (its open integrator, a root at 1, is left out)."""
    A = pid_loop_matrices(kp, kd, ki, dt)
    full = np.abs(np.linalg.eigvals(A)).max(axis=-1)
    pd = np.abs(np.linalg.eigvals(A[..., :2, :2])).max(axis=-1)
    return np.where(np.broadcast_to(np.asarray(ki, dtype=float), full.shape) == 0.0, pd, full)


def pid_loop_lag_spectral_radius(kp, kd, ki, dt: float, lag: int = 1) -> np.ndarray:
    """Largest root magnitude (broadcast shape) of the joint PID loop of
    :func:`pid_loop_matrices` when every command is applied ``lag`` samples late: the plant
    holds an older command (realtime mode, a loop running behind). The state is [qd, q, iq]
    and the ``lag`` commands computed but not applied yet; < 1 iff stable. ``lag`` 0 is
    :func:`pid_loop_spectral_radius` (with ki > 0)."""
    kp, kd, ki = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (kp, kd, ki)))
    if lag == 0:
        return pid_loop_spectral_radius(kp, kd, ki, dt)
    n = 3 + lag
    A = np.zeros(kp.shape + (n, n))
    A[..., 0, 0] = 1.0
    A[..., 0, n - 1] = dt  # the oldest command (an acceleration) is the one applied
    A[..., 1, :] = dt * A[..., 0, :]
    A[..., 1, 1] += 1.0
    A[..., 2, :] = dt * A[..., 1, :]
    A[..., 2, 2] += 1.0
    A[..., 3, 0], A[..., 3, 1], A[..., 3, 2] = -kd, -kp, -ki  # the command of this sample
    for j in range(1, lag):
        A[..., 3 + j, 2 + j] = 1.0
    return np.abs(np.linalg.eigvals(A)).max(axis=-1)


def lag_tolerance(kp, kd, ki, dt: float, max_lag: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, the largest command lag (0..``max_lag`` samples) up to which the PID loop of
    :func:`pid_loop_lag_spectral_radius` stays stable, and the largest root magnitude with one
    sample of lag (7,). A joint with tolerance 0 turns a run of late cycles into a growing
    oscillation at half the sampling rate (dt kd = 1.5: root 1.23 per sample)."""
    kp, kd, ki = (np.broadcast_to(np.asarray(v, dtype=float), (N_JOINTS,)) for v in (kp, kd, ki))
    tolerance = np.full(N_JOINTS, max_lag)
    one = np.zeros(N_JOINTS)
    for lag in range(1, max_lag + 1):
        rho = pid_loop_lag_spectral_radius(kp, kd, ki, dt, lag)
        if lag == 1:
            one = rho
        failing = (rho >= 1.0) & (tolerance == max_lag)
        tolerance[failing] = lag - 1
    return tolerance, one


#: Command lag [samples] every joint's PID loop must tolerate (a late cycle).
PID_REQUIRED_LAG = 1


def check_pid_stability(kp, kd, ki, dt: float, required_lag: int = PID_REQUIRED_LAG) -> None:
    """Refuse joint PID gains (7,) each (kp [1/s^2], kd [1/s], ki [1/s^3]) that are negative or
    make a joint's discrete loop (:func:`pid_loop_lag_spectral_radius`) unstable with its
    commands on time or up to ``required_lag`` samples late.

    Raises:
        ValueError: naming the joint, its gains, the lag at which the loop fails and its root.
    """
    gains = {"kp": np.asarray(kp, dtype=float), "kd": np.asarray(kd, dtype=float),
             "ki": np.asarray(ki, dtype=float)}
    for name, g in gains.items():
        if g.shape != (N_JOINTS,) or not np.all(np.isfinite(g)):
            raise ValueError(f"{name}: expected {N_JOINTS} finite gains, got {g.tolist()}")
        if np.any(g < 0.0):
            j = int(np.flatnonzero(g < 0.0)[0])
            raise ValueError(f"{name}: joint {j + 1} has a negative gain {g[j]:g}")
    for lag in range(required_lag + 1):
        rho = pid_loop_lag_spectral_radius(gains["kp"], gains["kd"], gains["ki"], dt, lag)
        bad = rho >= 1.0
        if bad.any():
            j = int(np.argmax(np.where(bad, rho, -1.0)))
            when = "with its commands on time" if lag == 0 else \
                f"with its commands {lag} sample{'s' if lag > 1 else ''} late"
            raise ValueError(
                f"joint PID of joint {j + 1} (panda_joint{j + 1}): kp {gains['kp'][j]:g}, kd "
                f"{gains['kd'][j]:g}, ki {gains['ki'][j]:g} make the {1 / dt:g} Hz position loop "
                f"unstable {when} (largest root magnitude {rho[j]:.6g} >= 1, dt kd = "
                f"{dt * gains['kd'][j]:.3g}; a loop must tolerate {required_lag} late "
                f"sample{'s' if required_lag != 1 else ''})")
