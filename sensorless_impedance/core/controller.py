"""The complete sensorless impedance controller: impedance law + CLIK/PID + compensation.

``step(q, qd, h_ext)`` takes the measured joint state and the estimated external wrench
``h_ext`` (environment on the robot, base frame, [N, Nm]) and returns the joint torque command.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .impedance import ImpedanceLaw
from .params import ControllerConfig
from .position_controller import PositionController
from .robot_model import RobotModel


def jacobian_transpose_pinv(J: np.ndarray, damping: float = 1e-6) -> np.ndarray:
    """J^-T (6, 7) = (J J^T + damping^2 I)^-1 J: maps joint torques to the TCP wrench h whose
    J^T h is closest to them (damped least squares)."""
    JJt = J @ J.T
    JJt.flat[:: JJt.shape[0] + 1] += damping * damping
    X, ok = kernels.cholesky_solve(JJt, np.ascontiguousarray(J, dtype=float))
    return X if ok else np.linalg.solve(JJt, J)


def wrench_from_joint_torques(J: np.ndarray, tau: np.ndarray, damping: float = 1e-6,
                              out: np.ndarray | None = None) -> np.ndarray:
    """h = J^-T tau (6,) [N, Nm] for joint torques tau (7,) [Nm] (:func:`jacobian_transpose_pinv`
    applied, solved for the one vector in a compiled kernel); into ``out``
    if given."""
    out = np.empty(J.shape[0]) if out is None else out
    J = np.ascontiguousarray(J, dtype=float)
    tau = np.ascontiguousarray(tau, dtype=float)
    if not kernels.damped_wrench(J, tau, damping * damping, out):
        out[:] = jacobian_transpose_pinv(J, damping) @ tau
    return out


def wrenches_from_joint_torques(Js: np.ndarray, tau: np.ndarray, damping: float = 1e-6,
                                out: np.ndarray | None = None) -> np.ndarray:
    """:func:`wrench_from_joint_torques` of every row (the same numbers): Js (N, 6, 7), tau (N, 7)
    [Nm] -> h (N, 6) [N, Nm], in one compiled call; into ``out`` if given."""
    Js = np.ascontiguousarray(Js, dtype=float)
    tau = np.ascontiguousarray(tau, dtype=float)
    out = np.empty(Js.shape[:2]) if out is None else out
    ok = np.empty(len(Js), dtype=bool)
    kernels.damped_wrenches(Js, tau, damping * damping, out, ok)
    for k in np.flatnonzero(~ok):
        out[k] = jacobian_transpose_pinv(Js[k], damping) @ tau[k]
    return out


def wrench_conditioning(J: np.ndarray, sigma_threshold: float) -> np.ndarray:
    """C (6, 6) = U diag(min(1, (s_i / sigma_threshold)^2)) U^T for J = U diag(s) V^T (6, 7).

    The wrench an observer gives is ``h = J^-T tau_hat = U diag(1/s) V^T tau_hat``: along a left
    singular direction u_i with a small s_i, a torque error of 1 Nm becomes 1/s_i N, and the
    joint torques cannot tell that component apart from noise. ``C h`` keeps the components
    with s_i >= sigma_threshold unchanged and scales the others by (s_i / sigma_threshold)^2, so
    the torque-to-wrench gain along them, s_i / sigma_threshold^2, is at most 1 / sigma_threshold
    and falls to 0 at the singularity: the impedance does not yield along a direction the joint
    torques cannot resolve. Continuous in J (no step as the arm crosses the threshold)."""
    U, s, _ = np.linalg.svd(J, full_matrices=False)
    scale = np.minimum(1.0, (s / sigma_threshold) ** 2) if sigma_threshold > 0.0 else np.ones(6)
    return (U * scale) @ U.T


class WrenchConditioner:
    """Applies :func:`wrench_conditioning` to the wrench the impedance yields to.

    Attributes:
        sigma_min: smallest singular value of the last J (only computed below the threshold;
            otherwise ``>= sigma_threshold`` is all that is known and it holds NaN).
        reduced: the last call scaled some component down (compliance reduced).
    """

    def __init__(self, sigma_threshold: float):
        self.sigma_threshold = float(sigma_threshold)
        self.sigma_min = float("nan")
        self.reduced = False
        self._buf = np.empty((6, 6))

    def __call__(self, J: np.ndarray, h: np.ndarray) -> np.ndarray:
        """h (6,) [N, Nm] conditioned for the TCP Jacobian J (6, 7)."""
        s0 = self.sigma_threshold
        if s0 <= 0.0 or kernels.singular_values_above(J, s0, self._buf):
            self.reduced = False
            self.sigma_min = float("nan")
            return h
        C = wrench_conditioning(J, s0)
        self.sigma_min = float(np.linalg.svd(J, compute_uv=False)[-1])
        self.reduced = True
        return C @ h

    def clik_damping(self, floor: float) -> float:
        """Damping lambda [-] of the CLIK's pseudo-inverse for the last J: ``floor`` while J is
        regular, rising to sqrt(floor^2 + threshold^2) at the singularity as
        lambda^2 = floor^2 + threshold^2 (1 - (s_min / threshold)^2) (damped least squares with
        a variable factor): the CLIK then asks no large joint velocities along the directions
        the arm can hardly move in."""
        if not self.reduced:
            return floor
        s0 = self.sigma_threshold
        return float(np.sqrt(floor * floor + s0 * s0 * max(0.0, 1.0 - (self.sigma_min / s0) ** 2)))

    def status(self) -> str:
        """Why compliance is reduced ('' when it is not)."""
        if not self.reduced:
            return ""
        return (f"compliance reduced near a singularity: smallest singular value of the TCP "
                f"Jacobian {self.sigma_min:.4f} < wrench_sigma_threshold {self.sigma_threshold:g}; "
                f"the impedance yields less along the directions the joint torques cannot "
                f"resolve")


class ImpedanceController:
    """Outer impedance law closing on h_ext, inner position controller tracking it.

    The wrench is conditioned first (:class:`WrenchConditioner`, J at the reference q_d of the
    last sample, the configuration the CLIK inverts): where the TCP Jacobian is near singular the
    impedance yields less, the CLIK's pseudo-inverse is damped more
    (:meth:`WrenchConditioner.clik_damping`), and ``conditioner.status()`` says so."""

    def __init__(self, model: RobotModel, config: ControllerConfig, dt: float):
        self.model = model
        self.dt = dt
        self.config = config
        self.position = PositionController(model, config, dt)
        self.impedance: ImpedanceLaw | None = None
        self.conditioner = WrenchConditioner(config.wrench_sigma_threshold)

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
        self.conditioner.sigma_threshold = float(config.wrench_sigma_threshold)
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
        J = self.model.jacobian(self.position.q_d)
        imp.step(self.conditioner(J, h_ext), self.dt)
        lam = self.conditioner.clik_damping(self.config.pinv_damping)
        return self.position.step(q, qd, imp.p_c, imp.R_c, imp.twist, J=J, damping=lam)

    def reference(self) -> np.ndarray:
        return self.position.reference()
