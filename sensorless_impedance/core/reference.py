"""Scripted motion of the impedance equilibrium: a joint-space multi-sine (free-motion
excitation for calibration) or Cartesian moves of the equilibrium (commanding a contact).

Both move the impedance law's equilibrium pose ``x^d`` (:meth:`.controller.ImpedanceController.
set_equilibrium`), the least invasive place: the controller's structure (impedance law -> CLIK ->
PID) is unchanged, the compliant frame follows ``x^d`` through the impedance dynamics
``M, D, K``, and an external wrench still makes the robot yield around the moving ``x^d``. A
joint trajectory also moves the CLIK's null-space reference to ``q_ref(t)``, so the redundant
degree of freedom follows it too. (Writing ``q_d`` directly would bypass the impedance law and
the CLIK, and the EKF's input would no longer be produced by the controller it models.)

Scenario keys (:mod:`.operator`)::

    joint_trajectory:
      # q_ref(t) = q_0 + w(t) sum_i A/n sin(2 pi f_i (t - start) + phi_ij)
      kind: multisine
      amplitude: [7 values]      # [rad] bound of |q_ref - q_0| per joint
      frequencies: [0.1, 0.23]   # [Hz] n harmonics, shared by the joints (Schroeder phases)
      start: 0.5                 # [s]
      duration: 40.0             # [s] from the start of the fade-in to the end of the fade-out
      ramp: 2.0                  # [s] raised-cosine fade-in and fade-out of the envelope w(t)

    equilibrium_moves:           # TCP equilibrium offset from its initial position, base frame
      - {translation: [0.0, 0.0, -0.04], start: 1.0, duration: 2.0}   # [m], [s], [s]

Each move goes from the previous offset to ``translation`` along a raised cosine over
``[start, start + duration]`` and holds it; moves must not overlap. The orientation is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .conventions import N_JOINTS, Q_MAX, Q_MIN, QD_MAX

#: Margin kept from the joint limits [rad] and fraction of the velocity limits a trajectory may use.
LIMIT_MARGIN = 0.1
VELOCITY_FRACTION = 0.5
JOINT_TRAJECTORY_FIELDS = ("kind", "amplitude", "frequencies", "start", "duration", "ramp")
MOVE_FIELDS = ("translation", "start", "duration")


def _raised_cosine(s: float) -> tuple[float, float]:
    """(value, derivative wrt s) of the C1 raised cosine on s in [0, 1], clipped outside."""
    if s <= 0.0:
        return 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0
    return 0.5 - 0.5 * math.cos(math.pi * s), 0.5 * math.pi * math.sin(math.pi * s)


@dataclass(frozen=True)
class MultiSine:
    """Joint-space multi-sine around ``q0`` (7,) [rad]; see the module docstring."""

    q0: tuple[float, ...]
    amplitude: tuple[float, ...]
    frequencies: tuple[float, ...]
    start: float
    duration: float
    ramp: float

    def _phases(self) -> np.ndarray:
        """(n, 7) Schroeder phases per harmonic, shifted per joint so joints are not in phase."""
        n = len(self.frequencies)
        i = np.arange(1, n + 1)[:, None]
        j = np.arange(N_JOINTS)[None, :]
        return -math.pi * i * (i - 1) / n + 2.0 * math.pi * j * i / N_JOINTS

    def envelope(self, t: float) -> tuple[float, float]:
        """(w, dw/dt) of the fade-in/fade-out envelope at t [s]."""
        if self.ramp <= 0.0:
            inside = self.start <= t < self.start + self.duration
            return (1.0 if inside else 0.0), 0.0
        up, dup = _raised_cosine((t - self.start) / self.ramp)
        down, ddown = _raised_cosine((self.start + self.duration - t) / self.ramp)
        return up * down, (dup * down - up * ddown) / self.ramp

    def __call__(self, t: float) -> np.ndarray:
        """q_ref(t) (7,) [rad]."""
        w, _ = self.envelope(t)
        q = np.array(self.q0, dtype=float)
        if w == 0.0:
            return q
        f = np.asarray(self.frequencies)[:, None]
        s = np.sin(2.0 * math.pi * f * (t - self.start) + self._phases()).sum(axis=0)
        return q + w * np.asarray(self.amplitude) / len(self.frequencies) * s

    def velocity_bound(self) -> np.ndarray:
        """Upper bound of |qd_ref| (7,) [rad/s] over all t."""
        a = np.asarray(self.amplitude)
        slope = 2.0 * math.pi * float(np.mean(self.frequencies))
        fade = 0.5 * math.pi / self.ramp if self.ramp > 0.0 else 0.0
        return a * (slope + fade)


@dataclass(frozen=True)
class EquilibriumMove:
    translation: tuple[float, float, float]  # [m] offset from the initial TCP position
    start: float  # [s]
    duration: float  # [s]


@dataclass(frozen=True)
class EquilibriumMoves:
    """Piecewise raised-cosine TCP equilibrium offset (3,) [m] as a function of time."""

    moves: tuple[EquilibriumMove, ...]

    def __call__(self, t: float) -> np.ndarray:
        offset = np.zeros(3)
        for m in self.moves:
            if t < m.start:
                break
            s, _ = _raised_cosine((t - m.start) / m.duration)
            offset = offset + s * (np.asarray(m.translation) - offset)
        return offset


# --------------------------------------------------------------------------------------------------
# Parsing (called by operator._parse with its line-numbered checker)
# --------------------------------------------------------------------------------------------------
def parse_joint_trajectory(raw, check, scenario_duration: float, q0) -> MultiSine:
    where = ("joint_trajectory",)
    if not isinstance(raw, dict):
        raise check.error(where, "must be a mapping with keys "
                                 f"{', '.join(JOINT_TRAJECTORY_FIELDS)}, got {raw!r}")
    for key in raw:
        if key not in JOINT_TRAJECTORY_FIELDS:
            raise check.error(where + (key,), f"unknown field {key!r} (allowed: "
                                              f"{', '.join(JOINT_TRAJECTORY_FIELDS)})")
    for key in JOINT_TRAJECTORY_FIELDS:
        if key not in raw:
            raise check.error(where, f"missing field {key!r}")
    if raw["kind"] != "multisine":
        raise check.error(where + ("kind",), f"unknown kind {raw['kind']!r} (allowed: multisine)")
    amplitude = check.vector(raw["amplitude"], N_JOINTS, where + ("amplitude",))
    if any(a < 0.0 for a in amplitude):
        raise check.error(where + ("amplitude",), f"must be >= 0 [rad], got {list(amplitude)}")
    freqs = raw["frequencies"]
    if not isinstance(freqs, list) or not freqs:
        raise check.error(where + ("frequencies",),
                          f"must be a non-empty list of frequencies [Hz], got {freqs!r}")
    freqs = tuple(check.number(f, where + ("frequencies", i)) for i, f in enumerate(freqs))
    if any(f <= 0.0 for f in freqs):
        raise check.error(where + ("frequencies",), f"must be > 0 [Hz], got {list(freqs)}")
    start, duration, ramp = check.timing(raw, where)
    if ramp > duration / 2:
        raise check.error(where + ("ramp",), f"must be in [0, duration / 2 = {duration / 2}], "
                                             f"got {ramp}")
    if start + duration > scenario_duration + 1e-9:
        raise check.error(where + ("duration",), f"trajectory ends at {start + duration} s, past "
                                                 f"the scenario's duration {scenario_duration} s")
    traj = MultiSine(tuple(q0), amplitude, freqs, start, duration, ramp)
    q0a, a = np.asarray(q0), np.asarray(amplitude)
    low, high = q0a - a, q0a + a
    bad = np.flatnonzero((low < Q_MIN + LIMIT_MARGIN) | (high > Q_MAX - LIMIT_MARGIN))
    if bad.size:
        j = int(bad[0])
        raise check.error(where + ("amplitude",),
                          f"joint {j + 1} would reach [{low[j]:.3f}, {high[j]:.3f}] rad, beyond "
                          f"its limits [{Q_MIN[j]}, {Q_MAX[j]}] less a {LIMIT_MARGIN} rad margin")
    vmax = traj.velocity_bound()
    bad = np.flatnonzero(vmax > VELOCITY_FRACTION * QD_MAX)
    if bad.size:
        j = int(bad[0])
        raise check.error(where + ("amplitude",),
                          f"joint {j + 1} could reach {vmax[j]:.3f} rad/s, above "
                          f"{VELOCITY_FRACTION:g} x its velocity limit {QD_MAX[j]} rad/s")
    return traj


def parse_equilibrium_moves(raw, check, scenario_duration: float) -> EquilibriumMoves:
    where = ("equilibrium_moves",)
    if not isinstance(raw, list) or not raw:
        raise check.error(where, f"must be a non-empty list of moves, got {raw!r}")
    moves = []
    last_end = -math.inf
    for i, m in enumerate(raw):
        w = where + (i,)
        if not isinstance(m, dict):
            raise check.error(w, f"must be a mapping with keys {', '.join(MOVE_FIELDS)}, got {m!r}")
        for key in m:
            if key not in MOVE_FIELDS:
                raise check.error(w + (key,), f"unknown field {key!r} (allowed: "
                                              f"{', '.join(MOVE_FIELDS)})")
        for key in MOVE_FIELDS:
            if key not in m:
                raise check.error(w, f"missing field {key!r}")
        translation = check.vector(m["translation"], 3, w + ("translation",))
        if np.linalg.norm(translation) > 0.3:
            raise check.error(w + ("translation",), f"{np.linalg.norm(translation):.3f} m is more "
                                                    f"than the 0.3 m this package allows")
        start = check.number(m["start"], w + ("start",))
        duration = check.number(m["duration"], w + ("duration",))
        if duration <= 0.0:
            raise check.error(w + ("duration",), f"must be > 0, got {duration}")
        if start < last_end:
            raise check.error(w + ("start",), f"move starts at {start} s, before the previous "
                                              f"one ends ({last_end} s)")
        if start + duration > scenario_duration + 1e-9:
            raise check.error(w + ("duration",), f"move ends at {start + duration} s, past the "
                                                 f"scenario's duration {scenario_duration} s")
        last_end = start + duration
        moves.append(EquilibriumMove(translation, start, duration))
    return EquilibriumMoves(tuple(moves))


# --------------------------------------------------------------------------------------------------
# Applying a reference to the controller
# --------------------------------------------------------------------------------------------------
class EquilibriumDriver:
    """Moves a controller's equilibrium along a scenario's reference, one call per sample.

    Args:
        model: the controller's RobotModel (forward kinematics of q_ref).
        joint_trajectory: a :class:`MultiSine` or None.
        moves: :class:`EquilibriumMoves` or None.
    """

    def __init__(self, model, joint_trajectory: MultiSine | None = None,
                 moves: EquilibriumMoves | None = None):
        if joint_trajectory is not None and moves is not None:
            raise ValueError("a joint trajectory and equilibrium moves cannot be combined")
        self.model = model
        self.joint_trajectory = joint_trajectory
        self.moves = moves
        self._p0: np.ndarray | None = None
        self._R0: np.ndarray | None = None

    def apply(self, controller, t: float) -> None:
        """Set the equilibrium for time t [s] (call after the controller's reset)."""
        if self.joint_trajectory is not None:
            q_ref = self.joint_trajectory(t)
            p, R = self.model.forward_kinematics(q_ref)
            controller.set_equilibrium(p, R, q_null=q_ref)
        elif self.moves is not None:
            if self._p0 is None:
                self._p0 = np.array(controller.impedance.p_d, dtype=float)
                self._R0 = np.array(controller.impedance.R_d, dtype=float)
            controller.set_equilibrium(self._p0 + self.moves(t), self._R0)


def driver_for(scenario, model) -> EquilibriumDriver | None:
    """The driver of a scenario's reference, or None when it has none."""
    traj = getattr(scenario, "joint_trajectory", None)
    moves = getattr(scenario, "equilibrium_moves", None)
    if traj is None and moves is None:
        return None
    return EquilibriumDriver(model, traj, moves)
