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
- :func:`limit_wrench`, :class:`WrenchRateLimiter`: the magnitude and the rate of change of the
  wrench the impedance law yields to.
- :func:`joint_limit_fault`, :class:`JointLimitMonitor`: the plant's joint position and velocity
  limit reflexes.
- :func:`plant_fault`: the check of the plant's state after every step (panda_sim and the
  ROS-free runner): MuJoCo's warnings, a non-finite state, the joint limits.
- :func:`applied_wrench_fault`: a wrench a simulated person applies (finite, force and torque
  norms within max_applied_force and max_applied_torque).
"""

from __future__ import annotations

import math
from collections import Counter
from statistics import NormalDist

import numpy as np

from . import kernels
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

    A sample stamped more than ``max_gap_samples`` sample periods after the last valid one (a
    gap: samples lost, or the source paused) is refused as 'gap'; the samples after it are taken
    again (the gap is over), and :attr:`after_gap` tells the caller that the next accepted sample
    follows a gap (a filter then restarts at it rather than predict over the gap as one step).

    Attributes:
        last_stamp_ns: stamp of the last accepted sample (None before one).
        rejected: Counter reason kind -> samples refused ('malformed', 'length', 'finite', 'names',
            'stamp', 'gap', 'new_origin': a stamp more than ``max_gap_samples`` before the last,
            a source restarted with a new clock origin, handled as a gap; or the kind a
            decoder's error carries, e.g. 'no_effort').
        last_reason: the reason of the last refusal ('' if none).
        last_kind: the kind (a key of ``rejected``) of the last refusal ('' if none).
        after_gap: the last accepted sample is the first after a gap.
    """

    def __init__(self, need_effort: bool = False, max_gap_samples: int | None = None,
                 dt: float = DT):
        self.need_effort = need_effort
        self.max_gap_ns = (None if max_gap_samples is None
                           else int(round(max_gap_samples * dt * 1e9)))
        self.last_stamp_ns: int | None = None
        self.rejected: Counter[str] = Counter()
        self.last_reason = ""
        self.last_kind = ""
        self.after_gap = False
        self._gap = False
        self._names: tuple[str, ...] = tuple(JOINT_NAMES)
        self._perm: np.ndarray | None = None  # positions in the message of URDF joints i
        z = np.zeros(N_JOINTS)
        kernels.all_finite3(z, z, z)  # loaded now, not at the first sample of a 1 kHz loop

    def _refuse(self, kind: str, reason: str) -> None:
        self.rejected[kind] += 1
        self.last_reason = reason
        self.last_kind = kind

    def refusal(self) -> str:
        """What a node says of the last refusal: the count so far and the reason."""
        return (f"joint state refused ({sum(self.rejected.values())} so far), keeping the last "
                f"valid state: {self.last_reason}")

    def check_message(self, decoder, data: bytes):
        """:meth:`check` of a serialized JointState (CDR bytes), decoded by ``decoder`` (a
        :class:`~.cdr.JointStateDecoder`); a message that does not decode is refused as
        'malformed' with the decoder's reason, or as the kind its error carries (a ``kind``
        attribute: a decoder that maps a driver's joints refuses a missing joint as 'names')."""
        try:
            m = decoder.decode(data)
        except ValueError as e:
            kind = getattr(e, "kind", "malformed")
            self._refuse(kind, f"malformed message: {e}" if kind == "malformed" else str(e))
            return None
        return self.check(m.names, m.position, m.velocity, m.effort, m.stamp_ns)

    def check(self, names, position, velocity, effort, stamp_ns: int):
        """(q, qd, effort) (7,) each in URDF order, or None (then :attr:`last_reason` says why).

        ``names`` is the message's joint names (all 7 panda joints, any order); ``effort`` may be
        empty unless ``need_effort``.
        """
        if names is not self._names:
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
        # Copies: the caller's arrays may be read-only views into a message's bytes.
        q = np.array(position, dtype=float)
        qd = np.array(velocity, dtype=float)
        tau = np.array(effort, dtype=float) if n_eff else np.zeros(N_JOINTS)
        if not kernels.all_finite3(q, qd, tau):
            self._refuse("finite", "not finite")
            return None
        if (self.max_gap_ns is not None and self.last_stamp_ns is not None
                and stamp_ns < self.last_stamp_ns - self.max_gap_ns):
            back_ms = (self.last_stamp_ns - stamp_ns) * 1e-6
            self._refuse("new_origin", f"stamp {stamp_ns} ns is {back_ms:g} ms before the last "
                         "one: the source restarted with a new clock origin; this sample is "
                         "refused, the next ones start afresh")
            self.last_stamp_ns = stamp_ns  # as after a gap
            self._gap = True
            return None
        if self.last_stamp_ns is not None and stamp_ns <= self.last_stamp_ns:
            self._refuse("stamp", f"stamp {stamp_ns} ns is not after the last one "
                         f"{self.last_stamp_ns} ns")
            return None
        if (self.max_gap_ns is not None and self.last_stamp_ns is not None
                and stamp_ns - self.last_stamp_ns > self.max_gap_ns):
            self._refuse("gap", f"gap of {(stamp_ns - self.last_stamp_ns) * 1e-6:g} ms after the "
                         f"last valid sample (more than {self.max_gap_ns * 1e-6:g} ms): this "
                         "sample is refused, the next ones start afresh")
            self.last_stamp_ns = stamp_ns  # the gap is over: the next sample follows this one
            self._gap = True
            return None
        self.last_stamp_ns = stamp_ns
        self.after_gap, self._gap = self._gap, False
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
    (Wilson-Hilferty; relative error below 1e-3 for dof >= 100, which the windowed test uses,
    and +1.6 % for the per-sample cap's dof 14 at p = 1 - 1e-6: 55.5 against 54.6)."""
    z = NormalDist().inv_cdf(p)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


def is_spd(P: np.ndarray) -> bool:
    """Whether P is finite, symmetric (to 1e-9 relative) and positive-definite (a compiled
    check, cheaper than NumPy's Cholesky for the EKF's 28 x 28)."""
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[0] != P.shape[1]:
        return False
    return bool(kernels.is_spd(P, 1e-9))


class EkfHealth:
    """Health of an external-torque EKF (:class:`.ekf.JointTorqueEKF`), checked after each step.

    - Divergence: the sum of the NIS over the last ``window`` samples is chi-square with
      ``window * nz`` degrees of freedom for a consistent filter; above ``scale`` times its
      ``1 - false_alarm`` quantile the filter is declared divergent. ``scale`` (>= 1) is the
      allowance for the model mismatch a tuned filter lives with (the paper's EKF runs at a mean
      NIS of ~17 for nz = 14 on the scenarios; the default 3 leaves room for that and trips on a
      diverged filter, whose NIS grows by orders of magnitude).
      Each sample adds at most ``sample_cap`` to the sum: ``scale`` times the same quantile for
      one sample (``nz`` degrees of freedom). An isolated outlier (in realtime, a late cycle:
      the plant held a command the model does not know, and joint 7's NIS jumps by 10^3-10^5)
      then cannot trip the test alone, while a diverged filter, whose NIS stays above the cap,
      still trips it within about ``bound / sample_cap`` (30 by default) samples.
      Recovery: tau_ext back to zero with its initial covariance (:meth:`reset_tau_ext`).
    - Covariance: P not finite, symmetric and positive-definite after the step (or an update
      skipped because S was not positive-definite) -> P is repaired (symmetrised, eigenvalues
      clipped to ``min_eigenvalue``); a non-finite P or state is reset at the measurement.

    Attributes:
        bound: the windowed-NIS bound (a sum over the window) [-].
        sample_cap: the most one sample adds to the windowed sum [-].
        divergences, repairs, resets: counts of each recovery.
        reason: why the last recovery happened.
        kind: which recovery it was ('divergence', 'repair' or 'reset'; '' before one).
    """

    def __init__(self, window: int = 100, false_alarm: float = 1e-6, scale: float = 3.0,
                 nz: int = 2 * N_JOINTS, min_eigenvalue: float = 1e-12):
        self.window = int(window)
        self.bound = scale * chi2_quantile(1.0 - false_alarm, self.window * nz)
        self.sample_cap = scale * chi2_quantile(1.0 - false_alarm, nz)
        self.min_eigenvalue = min_eigenvalue
        #: Symmetry tolerance of the covariance test, relative to max |P| (at least 1).
        self.rel_tol = 1e-9
        #: The NIS window (:func:`.kernels.ekf_health`): the last ``window`` capped NIS values,
        #: and [their sum, the next index, the count since the last clear].
        self.nis_window = np.zeros(self.window)
        self.window_state = np.zeros(3)
        self.divergences = 0
        self.repairs = 0
        self.resets = 0
        self.reason = ""
        self.kind = ""

    @property
    def windowed_nis(self) -> float:
        """Sum of the NIS over the window, each sample capped at ``sample_cap`` (fewer samples
        before the window is full)."""
        return float(self.window_state[0])

    def code(self, kf) -> int:
        """The health code (:data:`.kernels.HEALTH_OK`, ...) of ``kf`` after its step, its NIS
        taken into the window (one compiled call, :func:`.kernels.ekf_health`)."""
        return kernels.ekf_health(kf.x, kf.P, kf.update_ok, kf.nis, self.nis_window,
                                  self.window_state, self.sample_cap, self.bound, self.rel_tol)

    def check(self, kf, qd: np.ndarray, q: np.ndarray) -> str | None:
        """Check ``kf`` after its step with measurement (qd, q); recover it in place if needed.
        Returns the reason of a recovery (None if the filter is healthy)."""
        code = self.code(kf)
        return None if code == kernels.HEALTH_OK else self.recover(kf, code, qd, q)

    def recover(self, kf, code: int, qd: np.ndarray, q: np.ndarray) -> str:
        """Recover ``kf`` in place from the health ``code`` (not OK) :meth:`code` gave after its
        step with measurement (qd, q); returns the reason."""
        if code == kernels.HEALTH_RESET:
            kf.reset(qd, q)
            self.resets += 1
            self._clear()
            return self._say("reset", "state or covariance not finite: filter reset at the "
                             "measurement")
        if code == kernels.HEALTH_REPAIR:
            P = 0.5 * (kf.P + kf.P.T)
            w, V = np.linalg.eigh(P)
            kf.P = (V * np.maximum(w, self.min_eigenvalue)) @ V.T
            kf.P = 0.5 * (kf.P + kf.P.T)
            self.repairs += 1
            what = "S not positive-definite (update skipped)" if not kf.update_ok \
                else "covariance not symmetric positive-definite"
            return self._say("repair",
                             f"{what}: covariance repaired (min eigenvalue {w.min():.3g})")
        total = self.windowed_nis
        kf.reset_tau_ext()
        self.divergences += 1
        self._clear()
        return self._say("divergence",
                         f"NIS over the last {self.window} samples {total:.4g} > "
                         f"{self.bound:.4g}: divergence, tau_ext and its covariance reset")

    def _clear(self) -> None:
        """Empty the window (its sum and count; the next index goes on)."""
        self.nis_window[:] = 0.0
        self.window_state[0] = 0.0
        self.window_state[2] = 0.0

    def _say(self, kind: str, reason: str) -> str:
        self.kind = kind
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


class WrenchRateLimiter:
    """A bound on how fast the wrench the impedance law yields to may change.

    Each call moves the output toward the input h by at most ``max_force_rate dt`` in force and
    ``max_torque_rate dt`` in torque (Euclidean norms of the change, its direction kept), so a
    sudden step of the estimate (an estimator glitch, a collision) is followed as a ramp and the
    compliant frame does not jump; a change within both bounds passes exactly. The output starts
    at zero (the controller's wrench of its first sample).

    Args:
        max_force_rate: [N/s]; 0 for no bound.
        max_torque_rate: [Nm/s]; 0 for no bound.
        dt: sample period [s].

    Attributes:
        limited: whether the last call was rate-limited.
        limited_samples: calls that were rate-limited.
        episodes: transitions into rate limiting.
        reason: why the current (or last) episode limits ('' before one).
    """

    def __init__(self, max_force_rate: float, max_torque_rate: float, dt: float = DT):
        if max_force_rate < 0.0 or max_torque_rate < 0.0 or dt <= 0.0:
            raise ValueError(f"WrenchRateLimiter: rates must be >= 0 and dt > 0, got "
                             f"{max_force_rate}, {max_torque_rate}, {dt}")
        self.max_force_rate, self.max_torque_rate = float(max_force_rate), float(max_torque_rate)
        self._steps = (max_force_rate * dt, max_torque_rate * dt)  # [N], [Nm] per sample
        self._dt = dt
        self._out = np.zeros(6)
        self._d = np.zeros(6)
        self.limited = False
        self.limited_samples = 0
        self.episodes = 0
        self.reason = ""

    def reset(self) -> None:
        """Output back to zero, no episode in progress."""
        self._out[:] = 0.0
        self.limited = False

    def __call__(self, h: np.ndarray) -> tuple[np.ndarray, str | None]:
        """The wrench to use (6,) [N, Nm] for the input ``h`` (6,), and the reason it differs
        (None when h passed unchanged; then h itself). The returned array is the limiter's own
        buffer when limited: read it before the next call."""
        d = np.subtract(h, self._out, out=self._d)
        limited = False
        for i, step in zip((0, 3), self._steps, strict=True):
            if step <= 0.0:
                continue
            n2 = d.item(i) ** 2 + d.item(i + 1) ** 2 + d.item(i + 2) ** 2
            if n2 > step * step:
                if not self.limited and not limited:
                    what = ("force", "N/s", self.max_force_rate) if i == 0 \
                        else ("torque", "Nm/s", self.max_torque_rate)
                    self.reason = (f"estimated {what[0]} changing at "
                                   f"{math.sqrt(n2) / self._dt:.4g} {what[1]}, above the bound "
                                   f"{what[2]:g} {what[1]}: followed at that rate")
                d[i:i + 3] *= step / math.sqrt(n2)
                limited = True
        if not limited:
            self._out[:] = h
            self.limited = False
            return h, None
        self._out += d
        if not self.limited:
            self.episodes += 1
        self.limited = True
        self.limited_samples += 1
        return self._out, self.reason


class JointLimitMonitor:
    """The check behind the plant's joint limit reflexes, cheap enough for every sample: a joint
    beyond [Q_MIN + margin, Q_MAX - margin] (libfranka's limits) trips
    joint_position_limits_violation, one faster than QD_MAX joint_velocity_violation.

    A reflex leaves the arm braked where it stopped, possibly past a limit. After
    :meth:`recover` a joint past its limit may stay there and move back inside, not further out
    (by more than ``slack``), as a Panda then allows only motion toward the inside: that joint's
    bound is relaxed to its position at recovery and follows it inward back to the nominal one.

    Args:
        margin: distance inside libfranka's position limits at which the reflex trips [rad].
        slack: how far past its position at recovery a joint beyond its limit may move [rad].

    Attributes:
        low, high: position bounds in force (7,) [rad].
    """

    def __init__(self, margin: float = 0.0, slack: float = 1e-3):
        self.margin = float(margin)
        self.slack = float(slack)
        self._low0 = Q_MIN + self.margin
        self._high0 = Q_MAX - self.margin
        self.low = self._low0.copy()
        self.high = self._high0.copy()
        self._relaxed = False

    def check(self, q: np.ndarray, qd: np.ndarray) -> str | None:
        """The reflex (its libfranka name and the joint) the state q (7,) [rad], qd (7,)
        [rad/s] trips, or None."""
        if self._relaxed:
            self._follow(q)
        if not kernels.outside_limits(q, qd, self.low, self.high, QD_MAX):  # compiled
            return None
        return self._reason(q, qd)

    def recover(self, q: np.ndarray) -> None:
        """Error recovery at q (7,) [rad]: joints past a limit may stay there (see above)."""
        np.minimum(self._low0, q - self.slack, out=self.low)
        np.maximum(self._high0, q + self.slack, out=self.high)
        self._relaxed = bool(np.any(self.low < self._low0) or np.any(self.high > self._high0))

    def _follow(self, q: np.ndarray) -> None:
        np.maximum(self.low, np.minimum(q - self.slack, self._low0), out=self.low)
        np.minimum(self.high, np.maximum(q + self.slack, self._high0), out=self.high)
        self._relaxed = bool(np.any(self.low < self._low0) or np.any(self.high > self._high0))

    def _reason(self, q: np.ndarray, qd: np.ndarray) -> str:
        out = np.flatnonzero((q < self.low) | (q > self.high))
        if out.size:
            j = int(out[0])
            bound = self.low[j] if q[j] < self.low[j] else self.high[j]
            relaxed = not (bound == self._low0[j] or bound == self._high0[j])
            further = f"; further out than {bound:.4f} rad held at the recovery" if relaxed else ""
            return (f"joint_position_limits_violation: joint {j + 1} at {q[j]:.4f} rad "
                    f"(limits [{Q_MIN[j]:g}, {Q_MAX[j]:g}] rad, margin {self.margin:g}{further})")
        j = int(np.flatnonzero(np.abs(qd) > QD_MAX)[0])
        return (f"joint_velocity_violation: joint {j + 1} at {qd[j]:.4f} rad/s "
                f"(limit {QD_MAX[j]:g} rad/s)")


def joint_limit_fault(q: np.ndarray, qd: np.ndarray, margin: float = 0.0) -> str | None:
    """Why the state (q (7,) [rad], qd (7,) [rad/s]) violates the Panda's joint limits
    (libfranka's Q_MIN, Q_MAX, QD_MAX, less ``margin`` [rad] on positions), or None. The reasons
    are named after libfranka's reflexes (joint_position_limits_violation,
    joint_velocity_violation): the check of a fresh :class:`JointLimitMonitor`, which panda_sim
    runs every sample."""
    return JointLimitMonitor(margin).check(q, qd)


def plant_fault(plant, limits: JointLimitMonitor) -> str | None:
    """Why the plant's state after a step ends normal operation, or None; the check panda_sim
    (which then brakes) and the ROS-free runner (which then stops: :class:`.reflex.Reflex`)
    both run after every step, so both give the same reason:

    - ``simulation_unstable: ...``: a MuJoCo warning such as mjWARN_BADQACC (the simulation
      diverged, MuJoCo reset its state) or a non-finite state
      (:meth:`.plant.PandaPlant.simulation_fault`), checked first: the state MuJoCo reset to
      would otherwise read as a joint limit violation;
    - ``joint_position_limits_violation: ...`` or ``joint_velocity_violation: ...`` of
      ``limits`` (:meth:`JointLimitMonitor.check`) on the true state (plant.q, plant.qd).
    """
    fault = plant.simulation_fault()
    if fault is not None:
        return fault
    return limits.check(plant.q, plant.qd)



def applied_wrench_fault(h: np.ndarray, max_force: float, max_torque: float) -> str | None:
    """Why a wrench h = [f; mu] (6,) [N, Nm] that a simulated person would apply at the TCP is
    refused, or None: not finite, a force norm above ``max_force`` [N] (the plant parameter
    max_applied_force) or a torque norm above ``max_torque`` [Nm] (max_applied_torque). A
    wrench at a bound is accepted."""
    h = np.asarray(h, dtype=float)
    if h.shape != (6,) or not np.all(np.isfinite(h)):
        return f"not 6 finite values: {h.tolist()}"
    f, mu = math.hypot(*h[:3]), math.hypot(*h[3:])  # no overflow of the squares (5e228 N)
    if f > max_force:
        return f"force {f:.4g} N is above max_applied_force {max_force:g} N"
    if mu > max_torque:
        return f"torque {mu:.4g} Nm is above max_applied_torque {max_torque:g} Nm"
    return None
