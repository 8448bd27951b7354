"""Generalised momentum observer (De Luca), the baseline for every EKF result.

With p = B(q) qd and the plant's dynamics B qdd + C qd + g + tau_fric = tau_m + tau_ext
(tau_m the torque the motors apply, the model's friction tau_f(qd) standing for -tau_fric):

    r = K_O (p - p_0 - int_0^t (tau_m + C^T qd - g - tau_f(qd) + r) ds)

so that in the ideal case r_dot = K_O (tau_ext - r): a first-order filter of tau_ext with time
constant 1/K_O. Discretised with the forward rectangle rule at the control period.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .conventions import N_JOINTS
from .robot_model import RobotModel


def momentum_terms(model: RobotModel, q: np.ndarray, qd: np.ndarray):
    """(p, beta) at the measured state: p = B qd (7,) [Nm s], beta = C^T qd - g - tau_f (7,) [Nm],
    new arrays.

    Computed once per sample and shared by every observer on the same model. For a chain of
    revolute joints (:attr:`.robot_model.RobotModel.chain`) by the compiled
    :func:`.kernels.chain_momentum`, which forms neither B nor C; else from Pinocchio's B, C
    and g.
    """
    if model.chain is not None:
        p, beta = np.empty(N_JOINTS), np.empty(N_JOINTS)
        kernels.chain_momentum(q, qd, model.chain, model.gravity_vector, p, beta)
        beta -= model.friction(qd)
        return p, beta
    B = model.mass_matrix(q)
    C = model.coriolis_matrix(q, qd)
    return B @ qd, C.T @ qd - model.gravity(q) - model.friction(qd)


class MomentumObserver:
    """``step(p, beta, tau_m)`` -> residual r (7,) [Nm], the estimate of tau_ext.

    ``k_o`` may be a scalar, a (7,) per-joint gain, or an (m, 7) bank of gains: then m
    observers run in one vectorised step on the same data and r is (m, 7).
    """

    def __init__(self, model: RobotModel, k_o, dt: float):
        self.model = model
        self.dt = float(dt)
        self.r = None
        self.set_gain(k_o)
        self.r = np.zeros(self.k_o.shape)
        self.integral = np.zeros(self.k_o.shape)
        self.p0: np.ndarray | None = None
        self._beta_prev = np.zeros(N_JOINTS)

    def set_gain(self, k_o) -> None:
        k = np.asarray(k_o, dtype=float)
        shape = k.shape if k.ndim == 2 else (N_JOINTS,)
        if k.ndim == 2 and k.shape[1] != N_JOINTS:
            raise ValueError(f"k_o: expected (m, {N_JOINTS}) gains, got shape {k.shape}")
        self.k_o = np.broadcast_to(k, shape).copy()
        if not np.all(self.k_o > 0.0):
            raise ValueError(f"k_o: gains must be positive [1/s], got {self.k_o.tolist()}")
        if getattr(self, "r", None) is not None and self.r.shape != shape:
            raise ValueError(f"k_o: shape {shape} differs from the running observer's")

    def reset(self) -> None:
        self.r[:] = 0.0
        self.integral[:] = 0.0
        self.p0 = None

    @property
    def initialized(self) -> bool:
        """Whether the observer has its first sample (p_0)."""
        return self.p0 is not None

    def restart(self, p: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """Start again at this sample's momentum terms, keeping r (after a gap in the samples,
        whose integral is lost): p_0 = p and the integral such that r is unchanged, so that the
        residual goes on from r. Returns r. At the first sample (r = 0) this is the start
        :meth:`step` makes."""
        if self.p0 is None:
            self.p0 = p.copy()
        else:
            self.p0[:] = p
        np.divide(self.r, -self.k_o, out=self.integral)  # k_o (p - p_0 - integral) = r
        self._beta_prev[:] = beta
        return self.r

    def step(self, p: np.ndarray, beta: np.ndarray, tau_m: np.ndarray) -> np.ndarray:
        """Advance with the momentum terms of this sample and the torque tau_m (7,) [Nm] the
        motors applied over the last period (the terms of the previous sample are used with it)."""
        if self.p0 is None:
            self.p0 = p.copy()
        else:
            self.integral += self.dt * (tau_m + self._beta_prev + self.r)
            np.multiply(self.k_o, p - self.p0 - self.integral, out=self.r)
        self._beta_prev[:] = beta
        return self.r
