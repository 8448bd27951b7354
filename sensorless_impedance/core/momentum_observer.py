"""Generalised momentum observer (De Luca), the baseline for every EKF result.

With p = B(q) qd and the plant's dynamics B qdd + C qd + g + tau_fric = tau_m + tau_ext
(tau_m the torque the motors apply, the model's friction tau_f(qd) standing for -tau_fric):

    r = K_O (p - p_0 - int_0^t (tau_m + C^T qd - g - tau_f(qd) + r) ds)

so that in the ideal case r_dot = K_O (tau_ext - r): a first-order filter of tau_ext with time
constant 1/K_O. Discretised with the forward rectangle rule at the control period.
"""

from __future__ import annotations

import numpy as np

from .conventions import N_JOINTS
from .robot_model import RobotModel


def momentum_terms(model: RobotModel, q: np.ndarray, qd: np.ndarray):
    """(p, beta) at the measured state: p = B qd (7,) [Nm s], beta = C^T qd - g - tau_f (7,) [Nm].

    Computed once per sample and shared by every observer on the same model.
    """
    B = model.mass_matrix(q)
    C = model.coriolis_matrix(q, qd)
    return B @ qd, C.T @ qd - model.gravity(q) - model.friction(qd)


class MomentumObserver:
    """``step(p, beta, tau_m)`` -> residual r (7,) [Nm], the estimate of tau_ext."""

    def __init__(self, model: RobotModel, k_o, dt: float):
        self.model = model
        self.dt = float(dt)
        self.set_gain(k_o)
        self.r = np.zeros(N_JOINTS)
        self.integral = np.zeros(N_JOINTS)
        self.p0: np.ndarray | None = None
        self._beta_prev = np.zeros(N_JOINTS)

    def set_gain(self, k_o) -> None:
        self.k_o = np.broadcast_to(np.asarray(k_o, dtype=float), (N_JOINTS,)).copy()

    def reset(self) -> None:
        self.r[:] = 0.0
        self.integral[:] = 0.0
        self.p0 = None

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

    def step_state(self, q: np.ndarray, qd: np.ndarray, tau_m: np.ndarray) -> np.ndarray:
        """Convenience: compute the terms from (q, qd) and step."""
        p, beta = momentum_terms(self.model, q, qd)
        return self.step(p, beta, tau_m)
