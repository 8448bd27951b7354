"""Each observer linearised at rest, as the block it adds to the loop map of :mod:`.stability`.

:class:`.stability.LoopModel` writes one 1 ms sample of the whole loop as ``s_{k+1} = A s_k``.
The observer whose wrench closes the impedance loop contributes to that map in three ways, and
an :class:`ObserverLinearisation` is exactly those three things for one observer kind:

- :meth:`~ObserverLinearisation.states`: the blocks it adds to the loop's state ``s``
  (name, size, the label of each entry);
- :meth:`~ObserverLinearisation.estimate`: its estimate ``tau_hat`` (7,) [Nm] of the previous
  sample as rows (7, n) of ``s_k`` (what the impedance law yields to);
- :meth:`~ObserverLinearisation.step`: its step of sample k, the rows of ``A`` of each of its
  blocks in terms of the loop's signals at sample k (:class:`LoopSignals`), with what it needs
  at rest (the EKFs: the transition Jacobian and the steady-state Kalman gain at ``q0``).

The classes live here, beside neither :mod:`.stability` nor :mod:`.observers`, so that the
observer registry (:data:`.observers.OBSERVERS`, field ``linearisation``) names each class
directly while :mod:`.stability` imports the registry: this module imports neither of them.
The loop without an observer (``'none'``, no wrench) is a choice of the analysis and lives in
:mod:`.stability`.

Every ``rows`` array below is (size, n): row i gives entry i of a signal as a linear function of
the loop's state ``s_k`` (n,).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .conventions import N_JOINTS
from .ekf import PaperEKF
from .ekf_commanded import CommandedTorqueEKF
from .params import ControllerConfig
from .robot_model import RobotModel

N = N_JOINTS
#: Steady terms kept per linearisation (one entry per configuration q0).
_CACHE_SIZE = 16


def joint_labels(prefix: str = "") -> list[str]:
    """Labels of a 7-block of the loop's state: ``[prefix1, ..., prefix7]``."""
    return [f"{prefix}{i + 1}" for i in range(N)]


@dataclass(frozen=True)
class LoopSignals:
    """The loop at sample k, as the observer's step sees it (rows (7, n) of ``s_k``) and the
    terms of the plant at rest at ``q0``.

    Attributes:
        q0: the configuration (7,) [rad].
        qd: measured joint velocity [rad/s].
        q: measured joint position (deviation from q0) [rad].
        effort: the joint state's effort, the torque applied over [k-1, k] [Nm].
        qd_d, q_d, iq_d: the controller's reference of sample k [rad/s, rad, rad s].
        B: mass matrix B(q0) (7, 7) [kg m^2]; ``Binv`` its inverse.
        Gq: gravity torque derivative dg/dq at q0 (7, 7) [Nm/rad].
        fslope: friction slope d tau_f / d qd at rest (7,) [Nm s/rad].
    """

    q0: np.ndarray
    qd: np.ndarray
    q: np.ndarray
    effort: np.ndarray
    qd_d: np.ndarray
    q_d: np.ndarray
    iq_d: np.ndarray
    B: np.ndarray
    Binv: np.ndarray
    Gq: np.ndarray
    fslope: np.ndarray


class ObserverLinearisation(Protocol):
    """One observer kind linearised at rest (see the module docstring).

    Built as ``cls(config, controller, model, dt)``: the observer's configuration (its registry
    entry's group), the controller's configuration, the observer's model and the sample period
    [s].

    Attributes:
        sensitivity: the parameters of the observer's configuration group whose effect on the
            limiting root :func:`.stability.limiting_gain` reports.
    """

    sensitivity: tuple[str, ...]

    def states(self) -> list[tuple[str, int, list[str]]]:
        """The blocks it adds to the loop's state, in order: (name, size, labels)."""

    def estimate(self, x: dict[str, np.ndarray], n: int) -> np.ndarray:
        """tau_hat of the previous sample [Nm] as rows (7, n); ``x``: each of its blocks' rows
        of the identity (the block of ``s_k``)."""

    def step(self, x: dict[str, np.ndarray], loop: LoopSignals) -> dict[str, np.ndarray]:
        """Its step of sample k: each of its blocks of ``s_{k+1}`` as rows (size, n)."""


class _SteadyEkf:
    """What both EKF linearisations share: ``x+ = x_pred + K (z - H x_pred)`` with the
    prediction ``x_pred = F x + Bu u`` and the steady Kalman gain K of the filter at rest at q0,
    computed once per q0."""

    #: Name of its state block in the loop.
    block = ""

    def __init__(self, model: RobotModel, dt: float):
        self.model = model
        self.dt = float(dt)
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def terms(self, q0: np.ndarray, Binv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F (nx, nx), dF/du (nx, nu), steady Kalman gain (nx, 14)) at rest at q0 (7,) [rad]."""
        key = q0.tobytes()
        if key not in self._cache:
            if len(self._cache) > _CACHE_SIZE:
                self._cache.clear()
            self._cache[key] = self._terms(q0, Binv)
        return self._cache[key]

    def _terms(self, q0, Binv):
        raise NotImplementedError

    def _update(self, x_pred: np.ndarray, loop: LoopSignals, K: np.ndarray) -> np.ndarray:
        z = np.vstack([loop.qd, loop.q])
        return x_pred + K @ (z - x_pred[:2 * N])


class PaperEkfLinearisation(_SteadyEkf):
    """The paper's EKF (:class:`.ekf.PaperEKF`): state ``[qd, q, int q, tau_ext]`` (28,) and, as
    its input, the controller's reference of the previous sample ``[qd_d, q_d, int q_d]`` (21,)
    held as a state block of the loop."""

    block = "ekf"
    sensitivity = ("process_noise_tau_ext",)

    def __init__(self, config, controller: ControllerConfig, model: RobotModel, dt: float):
        super().__init__(model, dt)
        self.config = config
        self.controller = controller

    def states(self):
        return [(self.block, 4 * N, joint_labels("qd") + joint_labels("q") + joint_labels("iq")
                 + joint_labels("tau")),
                ("ekf_input", 3 * N, joint_labels("qd_d") + joint_labels("q_d")
                 + joint_labels("iq_d"))]

    def estimate(self, x, n):
        return x[self.block][3 * N:]

    def step(self, x, loop):
        F, Bu, K = self.terms(loop.q0, loop.Binv)
        x_pred = F @ x[self.block] + Bu @ x["ekf_input"]
        return {self.block: self._update(x_pred, loop, K),
                "ekf_input": np.vstack([loop.qd_d, loop.q_d, loop.iq_d])}

    def _terms(self, q0, Binv):
        """(F (28, 28), dF/du (28, 21), steady Kalman gain (28, 14)) of the paper EKF at rest."""
        c, dt = self.controller, self.dt
        ekf = PaperEKF(self.model, self.config, (c.kp, c.kd, c.ki), dt)
        ekf.reset(np.zeros(N), q0)
        u = np.concatenate([np.zeros(N), q0, ekf.x[2 * N:3 * N]])
        _, F = ekf.transition(ekf.x, u)
        Bu = np.zeros((4 * N, 3 * N))  # the PID's acceleration B^-1 B e = e (matched models)
        Bu[:N] = dt * np.hstack([np.diag(c.kd), np.diag(c.kp), np.diag(c.ki)])
        Bu[N:2 * N] = dt * Bu[:N]
        Bu[2 * N:3 * N] = dt * Bu[N:2 * N]
        return F, Bu, ekf.steady_gain(F)


class CommandedEkfLinearisation(_SteadyEkf):
    """The commanded-torque EKF (:class:`.ekf_commanded.CommandedTorqueEKF`): state
    ``[qd, q, tau_ext]`` (21,), input the joint state's effort (7,) [Nm]."""

    block = "ekf_commanded"
    sensitivity = ("process_noise_tau_ext",)

    def __init__(self, config, controller: ControllerConfig, model: RobotModel, dt: float):
        super().__init__(model, dt)
        self.config = config

    def states(self):
        return [(self.block, 3 * N, joint_labels("qd") + joint_labels("q") + joint_labels("tau"))]

    def estimate(self, x, n):
        return x[self.block][2 * N:]

    def step(self, x, loop):
        F, Bu, K = self.terms(loop.q0, loop.Binv)
        x_pred = F @ x[self.block] + Bu @ loop.effort
        return {self.block: self._update(x_pred, loop, K)}

    def _terms(self, q0, Binv):
        """(F (21, 21), dF/du (21, 7), steady Kalman gain (21, 14)) at rest."""
        dt = self.dt
        ekf = CommandedTorqueEKF(self.model, self.config, dt)
        ekf.reset(np.zeros(N), q0)
        _, F = ekf.transition(ekf.x, self.model.gravity(q0))
        Bu = np.zeros((3 * N, N))
        Bu[:N] = dt * Binv
        Bu[N:2 * N] = dt * Bu[:N]
        return F, Bu, ekf.steady_gain(F)


class MomentumLinearisation:
    """The momentum observer (:class:`.momentum_observer.MomentumObserver`, gain ``k_o`` [1/s]):
    ``I+ = I + dt (effort + beta + r)``, ``r+ = k_o (B qd - I+)``, ``beta+ = -(dg/dq q +
    tau_f' qd)`` (Coriolis terms vanish at rest)."""

    sensitivity = ("k_o",)

    def __init__(self, config, controller: ControllerConfig, model: RobotModel, dt: float):
        self.k_o = np.asarray(config.k_o, dtype=float)
        self.dt = float(dt)

    def states(self):
        return [("momentum_integral", N, joint_labels()), ("momentum_beta", N, joint_labels()),
                ("momentum_r", N, joint_labels())]

    def estimate(self, x, n):
        return x["momentum_r"]

    def step(self, x, loop):
        integral = x["momentum_integral"] + self.dt * (loop.effort + x["momentum_beta"]
                                                       + x["momentum_r"])
        return {"momentum_integral": integral,
                "momentum_r": self.k_o[:, None] * (loop.B @ loop.qd - integral),
                "momentum_beta": -loop.Gq @ loop.q - loop.fslope[:, None] * loop.qd}
