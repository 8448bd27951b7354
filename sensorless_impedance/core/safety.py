"""Checks of the inputs that cross the graph, ROS-free: each returns the reason a sample is refused
(or None), so the nodes only count, log (throttled) and keep their last valid state.

- :func:`command_fault`: a torque command for the plant (7 finite values [Nm]).
- :class:`JointStateGate`: joint states for the observers and the controller: lengths, finite
  values, joint names (mapped by name onto the URDF order), stamps strictly increasing.
- :class:`WrenchGate`: the controller's wrench estimate: invalid (non-finite) or stale (older than
  a number of samples) -> zero wrench (stiff position hold); when it is valid again it is ramped in
  linearly so the command does not jump.
- :class:`EkfHealth`: a windowed NIS (chi-square) test of an EKF and the check that its covariance
  stays symmetric positive-definite, with the recovery of each.
"""

from __future__ import annotations

import math
from collections import Counter
from statistics import NormalDist

import numpy as np

from .conventions import DT, JOINT_NAMES, N_JOINTS, Q_MAX, Q_MIN, QD_MAX
from .rotations import exp_so3, log_so3

_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}


def command_fault(tau: np.ndarray) -> str | None:
    """Why a torque command (any shape) cannot be applied, or None if it can (saturation of
    magnitude and rate is the plant's job: :meth:`PandaPlant.limit_command`)."""
    if tau.shape != (N_JOINTS,):
        return f"wrong length: {tau.size} values (expected {N_JOINTS})"
    if not np.all(np.isfinite(tau)):
        return f"not finite: {tau.tolist()}"
    return None


class JointStateGate:
    """Validates joint states and maps them by name onto the URDF's joint order.

    Attributes:
        last_stamp_ns: stamp of the last accepted sample (None before one).
        rejected: Counter reason kind -> samples refused ('length', 'finite', 'names', 'stamp').
        last_reason: the reason of the last refusal ('' if none).
    """

    def __init__(self, need_effort: bool = False):
        self.need_effort = need_effort
        self.last_stamp_ns: int | None = None
        self.rejected: Counter[str] = Counter()
        self.last_reason = ""
        self._names: tuple[str, ...] = tuple(JOINT_NAMES)
        self._perm: np.ndarray | None = None  # positions in the message of URDF joints i

    def _refuse(self, kind: str, reason: str) -> None:
        self.rejected[kind] += 1
        self.last_reason = reason

    def check(self, names, position, velocity, effort, stamp_ns: int):
        """(q, qd, effort) (7,) each in URDF order, or None (then :attr:`last_reason` says why).

        ``names`` is the message's joint names (all 7 panda joints, any order); ``effort`` may be
        empty unless ``need_effort``.
        """
        names = tuple(names)
        if names != self._names:
            if len(names) != N_JOINTS or set(names) != set(JOINT_NAMES):
                missing = sorted(set(JOINT_NAMES) - set(names))
                extra = sorted(set(names) - set(JOINT_NAMES))
                self._refuse("names", f"joint names {list(names)}: missing {missing}, "
                             f"unknown {extra}" if names else "no joint names")
                return None
            self._names = names
            self._perm = np.array([names.index(n) for n in JOINT_NAMES])
            if names == tuple(JOINT_NAMES):
                self._perm = None
        n_eff = len(effort)
        if len(position) != N_JOINTS or len(velocity) != N_JOINTS \
                or (n_eff != N_JOINTS and (self.need_effort or n_eff != 0)):
            self._refuse("length", f"{len(position)} positions, {len(velocity)} velocities, "
                         f"{n_eff} efforts (expected {N_JOINTS})")
            return None
        q = np.asarray(position, dtype=float)
        qd = np.asarray(velocity, dtype=float)
        tau = np.asarray(effort, dtype=float) if n_eff else np.zeros(N_JOINTS)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(tau))):
            self._refuse("finite", "not finite")
            return None
        if self.last_stamp_ns is not None and stamp_ns <= self.last_stamp_ns:
            self._refuse("stamp", f"stamp {stamp_ns} ns is not after the last one "
                         f"{self.last_stamp_ns} ns")
            return None
        self.last_stamp_ns = stamp_ns
        if self._perm is not None:
            q, qd, tau = q[self._perm], qd[self._perm], tau[self._perm]
        return q, qd, tau


class WrenchGate:
    """The wrench the impedance law may use: zero while the estimate is invalid or stale, then
    ramped back in over ``ramp_time``.

    Args:
        stale_samples: an estimate older than this many samples (of the joint states' time) is
            stale.
        ramp_time: time over which a recovered estimate is blended in [s].

    Attributes:
        fallback: whether the last call held (zero or ramping).
        reason: why it fell back last ('' while fine).
        fallbacks: number of transitions into the fallback.
    """

    def __init__(self, stale_samples: int, ramp_time: float, dt: float = DT):
        self.stale_ns = int(round(stale_samples * dt * 1e9))
        self.ramp_steps = max(1, int(round(ramp_time / dt)))
        self._alpha_step = 1.0 / self.ramp_steps
        self._alpha = 1.0
        self._out = np.zeros(6)
        self.fallback = False
        self.reason = ""
        self.fallbacks = 0

    def __call__(self, h: np.ndarray | None, h_stamp_ns: int | None, now_ns: int) -> np.ndarray:
        """The wrench to use (6,) at ``now_ns`` from the newest estimate ``h`` stamped
        ``h_stamp_ns`` (None: none yet)."""
        reason = ""
        if h is None or h_stamp_ns is None:
            reason = "no wrench estimate"
        elif now_ns - h_stamp_ns > self.stale_ns:
            reason = f"wrench estimate {(now_ns - h_stamp_ns) * 1e-6:g} ms old"
        elif not np.all(np.isfinite(h)):
            reason = "wrench estimate not finite"
        if reason:
            if not self.fallback:
                self.fallbacks += 1
            self.fallback, self.reason, self._alpha = True, reason, 0.0
            self._out[:] = 0.0
            return self._out
        if self._alpha < 1.0:
            self._alpha = min(1.0, self._alpha + self._alpha_step)
            np.multiply(h, self._alpha, out=self._out)
            self.fallback = self._alpha < 1.0
            if not self.fallback:
                self.reason = ""
            return self._out
        self.fallback = False
        return h


def chi2_quantile(p: float, dof: int) -> float:
    """The p-quantile of the chi-square distribution with ``dof`` degrees of freedom
    (Wilson-Hilferty; relative error below 1e-3 for dof >= 100, which the windowed test uses)."""
    z = NormalDist().inv_cdf(p)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


def is_spd(P: np.ndarray) -> bool:
    """Whether P is finite, symmetric (to 1e-9 relative) and positive-definite."""
    if not np.all(np.isfinite(P)):
        return False
    if np.abs(P - P.T).max() > 1e-9 * max(1.0, float(np.abs(P).max())):
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


class EkfHealth:
    """Health of an external-torque EKF (:class:`.ekf.JointTorqueEKF`), checked after each step.

    - Divergence: the sum of the NIS over the last ``window`` samples is chi-square with
      ``window * nz`` degrees of freedom for a consistent filter; above ``scale`` times its
      ``1 - false_alarm`` quantile the filter is declared divergent. ``scale`` (>= 1) is the
      allowance for the model mismatch a tuned filter lives with (the paper's EKF runs at a mean
      NIS of ~17 for nz = 14 on the scenarios; the default 3 leaves room for that and trips on a
      diverged filter, whose NIS grows by orders of magnitude).
      Recovery: tau_ext back to zero with its initial covariance (:meth:`reset_tau_ext`).
    - Covariance: P not finite, symmetric and positive-definite after the step (or an update
      skipped because S was not positive-definite) -> P is repaired (symmetrised, eigenvalues
      clipped to ``min_eigenvalue``); a non-finite P or state is reset at the measurement.

    Attributes:
        bound: the windowed-NIS bound (a sum over the window) [-].
        divergences, repairs, resets: counts of each recovery.
        reason: why the last recovery happened.
    """

    def __init__(self, window: int = 100, false_alarm: float = 1e-6, scale: float = 3.0,
                 nz: int = 2 * N_JOINTS, min_eigenvalue: float = 1e-12):
        self.window = int(window)
        self.bound = scale * chi2_quantile(1.0 - false_alarm, self.window * nz)
        self.min_eigenvalue = min_eigenvalue
        self._nis = np.zeros(self.window)
        self._i = 0
        self._n = 0
        self.divergences = 0
        self.repairs = 0
        self.resets = 0
        self.reason = ""

    @property
    def windowed_nis(self) -> float:
        """Sum of the NIS over the window (fewer samples before it is full)."""
        return float(self._nis.sum())

    def check(self, kf, qd: np.ndarray, q: np.ndarray) -> str | None:
        """Check ``kf`` after its step with measurement (qd, q); recover it in place if needed.
        Returns the reason of a recovery (None if the filter is healthy)."""
        if not (np.all(np.isfinite(kf.x)) and np.all(np.isfinite(kf.P))):
            kf.reset(qd, q)
            self.resets += 1
            self._clear()
            return self._say("state or covariance not finite: filter reset at the measurement")
        if not kf.update_ok or not is_spd(kf.P):
            P = 0.5 * (kf.P + kf.P.T)
            w, V = np.linalg.eigh(P)
            kf.P = (V * np.maximum(w, self.min_eigenvalue)) @ V.T
            kf.P = 0.5 * (kf.P + kf.P.T)
            self.repairs += 1
            what = "S not positive-definite (update skipped)" if not kf.update_ok \
                else "covariance not symmetric positive-definite"
            return self._say(f"{what}: covariance repaired (min eigenvalue {w.min():.3g})")
        self._nis[self._i] = kf.nis
        self._i = (self._i + 1) % self.window
        self._n += 1
        if self._n >= self.window:
            total = self.windowed_nis
            if total > self.bound:
                kf.reset_tau_ext()
                self.divergences += 1
                self._clear()
                return self._say(f"NIS over the last {self.window} samples {total:.4g} > "
                                 f"{self.bound:.4g}: divergence, tau_ext and its covariance reset")
        return None

    def _clear(self) -> None:
        self._nis[:] = 0.0
        self._n = 0

    def _say(self, reason: str) -> str:
        self.reason = reason
        return reason


class EquilibriumLimiter:
    """Bounds on moves of the impedance equilibrium x^d.

    A target farther than ``max_step`` [m] or ``max_rotation`` [rad] from the current
    equilibrium is refused (``policy`` 'refuse') or approached at bounded speed ('approach': the
    equilibrium moves toward it by at most ``speed`` [m/s] and ``angular_speed`` [rad/s]); a
    target within both bounds is taken at once.
    """

    POLICIES = ("refuse", "approach")

    def __init__(self, max_step: float, max_rotation: float, policy: str = "refuse",
                 speed: float = 0.05, angular_speed: float = 0.25, dt: float = DT):
        if policy not in self.POLICIES:
            raise ValueError(f"equilibrium_policy: {policy!r} is not one of {list(self.POLICIES)}")
        self.max_step, self.max_rotation, self.policy = max_step, max_rotation, policy
        self._dp, self._dr = speed * dt, angular_speed * dt
        self._goal: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def approaching(self) -> bool:
        return self._goal is not None

    def request(self, p_now, R_now, p_goal, R_goal) -> str | None:
        """A new target (p (3,) [m], R (3, 3)) from the current equilibrium; the reason it is
        refused, or None (then :meth:`next` gives the equilibrium to use)."""
        dist = float(np.linalg.norm(p_goal - p_now))
        angle = float(np.linalg.norm(log_so3(R_now.T @ R_goal)))
        if (dist > self.max_step or angle > self.max_rotation) and self.policy == "refuse":
            return (f"{dist:.3g} m and {angle:.3g} rad from the current equilibrium (at most "
                    f"{self.max_step:g} m and {self.max_rotation:g} rad per move)")
        self._goal = (np.array(p_goal, dtype=float), np.array(R_goal, dtype=float))
        self._at_once = dist <= self.max_step and angle <= self.max_rotation
        return None

    def next(self, p_now, R_now):
        """The equilibrium (p, R) to set this sample, or None when there is nothing to move."""
        if self._goal is None:
            return None
        p_goal, R_goal = self._goal
        if self._at_once:
            self._goal = None
            return p_goal, R_goal
        d = p_goal - p_now
        dist = float(np.linalg.norm(d))
        w = log_so3(R_now.T @ R_goal)
        angle = float(np.linalg.norm(w))
        if dist <= self._dp and angle <= self._dr:
            self._goal = None
            return p_goal, R_goal
        p = p_now + d * min(1.0, self._dp / dist) if dist > 0.0 else p_now
        R = R_now @ exp_so3(w * min(1.0, self._dr / angle)) if angle > 0.0 else R_now
        return p, R


def limit_wrench(h: np.ndarray, max_force: float) -> tuple[np.ndarray, str | None]:
    """The wrench the impedance law may yield to: h (6,) [N, Nm] scaled down to a force of
    ``max_force`` [N] if its force is above it (so the compliant frame yields no further than
    max_force / K), and the reason (None when h is within the limit; then h itself)."""
    f = float(np.linalg.norm(h[:3]))
    if f <= max_force:
        return h, None
    return h * (max_force / f), (f"estimated force {f:.4g} N above the limit {max_force:g} N: "
                                 "not yielding further")


def joint_limit_fault(q: np.ndarray, qd: np.ndarray, margin: float = 0.0) -> str | None:
    """Why the state (q (7,) [rad], qd (7,) [rad/s]) violates the Panda's joint limits
    (libfranka's Q_MIN, Q_MAX, QD_MAX, less ``margin`` [rad] on positions), or None. The reasons
    are named after libfranka's reflexes (joint_position_limits_violation,
    joint_velocity_violation). Not yet wired into panda_sim (see the README's Faults)."""
    low = np.flatnonzero(q < Q_MIN + margin)
    high = np.flatnonzero(q > Q_MAX - margin)
    if low.size or high.size:
        j = int(low[0] if low.size else high[0])
        return (f"joint_position_limits_violation: joint {j + 1} at {q[j]:.4f} rad "
                f"(limits [{Q_MIN[j]:g}, {Q_MAX[j]:g}] rad, margin {margin:g})")
    fast = np.flatnonzero(np.abs(qd) > QD_MAX)
    if fast.size:
        j = int(fast[0])
        return (f"joint_velocity_violation: joint {j + 1} at {qd[j]:.4f} rad/s "
                f"(limit {QD_MAX[j]:g} rad/s)")
    return None
