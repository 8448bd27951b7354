"""The scripted operator: the person who pushes and twists the robot, read from a scenario file.

A scenario is a YAML file (``config/scenarios/*.yaml``)::

    name: paper
    description: pushes and twists along every base axis, then two long holds
    duration: 50.0                # [s] total run time
    initial_configuration: [...]  # [rad] 7 joint angles; optional, default conventions.Q_READY
    surface: null                 # or {height: 0.3, ...}: a stiff table (plant option)
    events:
      - kind: push                # force [N] on the TCP, base frame
        vector: [0.0, 0.0, -20.0]
        start: 1.0                # [s] start of the onset
        duration: 2.0             # [s] from the start of the onset to the end of the release
        ramp: 0.3                 # [s] raised-cosine onset and release
      - kind: twist               # torque [Nm] about the TCP, base frame
        vector: [0.0, 0.0, 2.0]
        start: 4.0
        duration: 2.0
        ramp: 0.3

The operator's wrench ``h = [f; mu]`` (6,) is what the environment applies to the robot at the TCP
point, in the base frame, so ``tau_ext = J(q)^T h`` (see :mod:`.conventions`). Each event
contributes ``s(t) * vector`` with a C1 raised-cosine profile ``s``: 0 before ``start``, rising to 1
over ``ramp``, 1 on the flat top, falling back to 0 over the last ``ramp`` of ``duration``. Events
may overlap; their wrenches add up.

A simulated person's wrench is bounded: :class:`ScriptedOperator` refuses a scenario whose force
(pushes, overlapping ones summed) or torque (twists) exceeds the plant parameters
``max_applied_force`` [N] or ``max_applied_torque`` [Nm] at any sample, with an error naming the
file, the line and the event's ``vector``.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from . import reference
from .conventions import DT, N_JOINTS, Q_READY
from .params import PLANT_SPECS, spec_defaults
from .resources import scenario_path

#: Event kind -> the slice of the wrench [f; mu] its vector fills.
EVENT_KINDS = {"push": slice(0, 3), "twist": slice(3, 6)}
EVENT_FIELDS = ("kind", "vector", "start", "duration", "ramp")
SCENARIO_REQUIRED = ("name", "duration", "events")
SCENARIO_OPTIONAL = ("description", "initial_configuration", "surface", "joint_trajectory",
                     "equilibrium_moves")


@dataclass(frozen=True)
class Event:
    """One push or twist of the operator.

    Attributes:
        kind: ``"push"`` (``vector`` is a force [N]) or ``"twist"`` (a torque [Nm]).
        vector: (3,) force or torque at the TCP, base frame.
        start: start of the onset [s].
        duration: onset + flat top + release [s], > 0.
        ramp: length of the onset and of the release [s], 0 <= ramp <= duration / 2 (0: a step).
    """

    kind: str
    vector: tuple[float, float, float]
    start: float
    duration: float
    ramp: float

    @property
    def end(self) -> float:
        """End of the release [s]."""
        return self.start + self.duration

    @property
    def hold(self) -> tuple[float, float]:
        """The flat top ``(t_start, t_end)`` [s]; empty if ``ramp == duration / 2``."""
        return self.start + self.ramp, self.end - self.ramp

    def wrench(self) -> np.ndarray:
        """(6,) [force [N]; torque [Nm]] of the flat top."""
        h = np.zeros(6)
        h[EVENT_KINDS[self.kind]] = self.vector
        return h


@dataclass(frozen=True)
class Scenario:
    """A scenario file, validated.

    Attributes:
        name: short name (the file's ``name``).
        description: free text.
        duration: total run time [s].
        events: the events in file order.
        initial_configuration: (7,) joint angles at t = 0 [rad], URDF joint order.
        surface: the plant's table options (``{"height": [m], ...}``) or ``None``; passed through.
        source: the file it was read from, or ``"<string>"``.
        joint_trajectory: a :class:`.reference.MultiSine` moving the equilibrium, or ``None``.
        equilibrium_moves: :class:`.reference.EquilibriumMoves` of the TCP equilibrium, or
            ``None`` (see :mod:`.reference`; the two cannot be combined).
        lines: where each key is in the file (for later errors, e.g. a wrench bound), or None.
    """

    name: str
    description: str
    duration: float
    events: tuple[Event, ...]
    initial_configuration: tuple[float, ...] = tuple(float(v) for v in Q_READY)
    surface: dict[str, Any] | None = field(default=None, hash=False)
    source: str = "<string>"
    joint_trajectory: Any = None
    equilibrium_moves: Any = None
    lines: dict[tuple, int] | None = field(default=None, compare=False, hash=False, repr=False)


class HoldInterval(NamedTuple):
    """An interval where the operator's wrench is constant and nonzero."""

    t_start: float  # [s]
    t_end: float  # [s]
    wrench: np.ndarray  # (6,) [force [N]; torque [Nm]], base frame


# --------------------------------------------------------------------------------------------------
# Loading and validation
# --------------------------------------------------------------------------------------------------
class _Checker:
    """Builds error messages ``SOURCE:LINE: WHERE: PROBLEM`` (LINE where YAML gave it)."""

    def __init__(self, source: str, lines: dict[tuple, int] | None):
        self.source = source
        self.lines = lines or {}

    def error(self, where: tuple, problem: str) -> ValueError:
        line = self.lines.get(where)
        # An entry missing from the line map (e.g. a missing key): use its parent's line.
        parent = where
        while line is None and parent:
            parent = parent[:-1]
            line = self.lines.get(parent)
        location = self.source if line is None else f"{self.source}:{line}"
        label = _label(where)
        return ValueError(f"{location}: {label + ': ' if label else ''}{problem}")

    def number(self, value: Any, where: tuple) -> float:
        if not _is_finite_number(value):
            raise self.error(where, f"must be a finite number, got {value!r}")
        return float(value)

    def timing(self, raw: dict, where: tuple) -> tuple[float, float, float]:
        """(start, duration, ramp) [s] of a timed entry: start >= 0, duration > 0, ramp >= 0
        (the caller bounds the ramp by the duration, with its own message)."""
        start = self.number(raw["start"], where + ("start",))
        duration = self.number(raw["duration"], where + ("duration",))
        ramp = self.number(raw["ramp"], where + ("ramp",))
        if start < 0.0:
            raise self.error(where + ("start",), f"must be >= 0, got {start}")
        if duration <= 0.0:
            raise self.error(where + ("duration",), f"must be > 0, got {duration}")
        if ramp < 0.0:
            raise self.error(where + ("ramp",), f"must be >= 0, got {ramp}")
        return start, duration, ramp

    def vector(self, value: Any, n: int, where: tuple) -> tuple[float, ...]:
        ok = (isinstance(value, (list, tuple, np.ndarray)) and len(value) == n
              and all(_is_finite_number(v) for v in value))
        if not ok:
            raise self.error(where, f"must be a list of {n} finite numbers, got {value!r}")
        return tuple(float(v) for v in value)


def _is_finite_number(value: Any) -> bool:
    return (isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
            and math.isfinite(value))


def _label(where: tuple) -> str:
    """``('events', 2, 'vector')`` -> ``'events[2].vector'``."""
    text = ""
    for part in where:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def _line_map(node: yaml.Node, source: str, path: tuple = (), out: dict | None = None
              ) -> dict[tuple, int]:
    """1-based line of every mapping key and sequence item of a composed YAML document.

    Raises:
        ValueError: a mapping repeats a key (PyYAML would silently keep the last one).
    """
    out = {} if out is None else out
    out[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        seen = set()
        for key_node, value_node in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                continue
            key_path = path + (key_node.value,)
            line = key_node.start_mark.line + 1
            if key_node.value in seen:
                label = _label(key_path)
                raise ValueError(f"{source}:{line}: {label}: duplicate key {key_node.value!r}")
            seen.add(key_node.value)
            _line_map(value_node, source, key_path, out)
            out[key_path] = line
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _line_map(item, source, path + (i,), out)
    return out


def _parse_event(raw: Any, i: int, check: _Checker, scenario_duration: float) -> Event:
    where = ("events", i)
    if not isinstance(raw, dict):
        raise check.error(where, f"must be a mapping with keys {', '.join(EVENT_FIELDS)}, "
                                 f"got {raw!r}")
    for key in raw:
        if key not in EVENT_FIELDS:
            raise check.error(where + (key,),
                              f"unknown field {key!r} (allowed: {', '.join(EVENT_FIELDS)})")
    for key in EVENT_FIELDS:
        if key not in raw:
            raise check.error(where, f"missing field {key!r}")
    kind = raw["kind"]
    if not isinstance(kind, str) or kind not in EVENT_KINDS:
        raise check.error(where + ("kind",),
                          f"unknown kind {kind!r} (allowed: {', '.join(EVENT_KINDS)})")
    vector = check.vector(raw["vector"], 3, where + ("vector",))
    start, duration, ramp = check.timing(raw, where)
    if ramp > duration / 2:
        raise check.error(where + ("ramp",),
                          f"{ramp} s is longer than half the duration ({duration} s / 2)")
    if start + duration > scenario_duration + 1e-9:
        raise check.error(where + ("duration",),
                          f"event ends at {start + duration} s, past the scenario's duration "
                          f"{scenario_duration} s")
    return Event(kind=kind, vector=vector, start=start, duration=duration, ramp=ramp)


def _parse(data: Any, check: _Checker) -> Scenario:
    if not isinstance(data, dict):
        raise check.error((), f"a scenario must be a mapping, got {type(data).__name__}")
    for key in data:
        if key not in SCENARIO_REQUIRED + SCENARIO_OPTIONAL:
            allowed = ", ".join(SCENARIO_REQUIRED + SCENARIO_OPTIONAL)
            raise check.error((key,), f"unknown key {key!r} (allowed: {allowed})")
    for key in SCENARIO_REQUIRED:
        if key not in data:
            raise check.error((), f"missing key {key!r}")

    name = data["name"]
    if not isinstance(name, str) or not name:
        raise check.error(("name",), f"must be a non-empty string, got {name!r}")
    description = data.get("description")
    description = "" if description is None else description
    if not isinstance(description, str):
        raise check.error(("description",), f"must be a string, got {description!r}")
    duration = check.number(data["duration"], ("duration",))
    if duration <= 0.0:
        raise check.error(("duration",), f"must be > 0, got {duration}")

    q0 = data.get("initial_configuration")
    if q0 is None:
        q0 = tuple(float(v) for v in Q_READY)
    else:
        q0 = check.vector(q0, N_JOINTS, ("initial_configuration",))

    surface = data.get("surface")
    if surface is not None:
        if not isinstance(surface, dict):
            raise check.error(("surface",), f"must be null or a mapping such as {{height: 0.3}}, "
                                            f"got {surface!r}")
        if "height" not in surface:
            raise check.error(("surface",), "missing field 'height' [m]")
        check.number(surface["height"], ("surface", "height"))
        surface = dict(surface)

    raw_events = data["events"]
    if not isinstance(raw_events, list):
        raise check.error(("events",), f"must be a list of events, got {raw_events!r}")
    events = tuple(_parse_event(raw, i, check, duration) for i, raw in enumerate(raw_events))
    joint_trajectory = equilibrium_moves = None
    if data.get("joint_trajectory") is not None and data.get("equilibrium_moves") is not None:
        raise check.error(("equilibrium_moves",),
                          "cannot be combined with joint_trajectory (both move the equilibrium)")
    if data.get("joint_trajectory") is not None:
        joint_trajectory = reference.parse_joint_trajectory(data["joint_trajectory"], check,
                                                            duration, q0)
    if data.get("equilibrium_moves") is not None:
        equilibrium_moves = reference.parse_equilibrium_moves(data["equilibrium_moves"], check,
                                                              duration)
    return Scenario(name=name, description=description, duration=duration, events=events,
                    initial_configuration=q0, surface=surface, source=check.source,
                    joint_trajectory=joint_trajectory, equilibrium_moves=equilibrium_moves,
                    lines=check.lines or None)


def parse_scenario(data: dict, source: str = "<string>") -> Scenario:
    """Validate a scenario given as a dict (e.g. from ``yaml.safe_load``).

    Args:
        data: the scenario's mapping (see the module docstring).
        source: a name for error messages (a file name).

    Raises:
        ValueError: naming ``source``, the key (``events[2].vector``) and the problem.
    """
    return _parse(data, _Checker(source, None))


def load_scenario(name_or_path: str | os.PathLike) -> Scenario:
    """Read and validate a scenario file, given by name (``"paper"``) or path.

    Raises:
        ValueError: the file is not valid YAML or not a valid scenario; the message names the file,
            the line, the key (``events[2].vector``) and the problem. Also an unknown name (the
            message lists the available ones).
        FileNotFoundError: a path to a file that does not exist.
    """
    path = scenario_path(name_or_path)
    text = Path(path).read_text(encoding="utf-8")
    source = str(path)
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        location = source if mark is None else f"{source}:{mark.line + 1}"
        problem = getattr(exc, "problem", None) or str(exc)
        raise ValueError(f"{location}: not valid YAML: {problem}") from exc
    finally:
        loader.dispose()
    return _parse(data, _Checker(source, _line_map(node, source) if node is not None else None))


# --------------------------------------------------------------------------------------------------
# The operator
# --------------------------------------------------------------------------------------------------
_PLANT_DEFAULTS = spec_defaults(PLANT_SPECS)


class ScriptedOperator:
    """The wrench of a scenario as a function of time.

    Args:
        scenario: a validated :class:`Scenario`.
        max_force: the largest force norm the operator may apply [N] (the plant parameter
            max_applied_force; default its default).
        max_torque: the largest torque norm [Nm] (max_applied_torque).
        dt: the plant's sample period, at which the bounds are checked [s].

    Raises:
        ValueError: the scenario's wrench is beyond a bound at a sample of the plant (every
            ``dt``); the message names the file, the line and the event's vector.

    Attributes:
        scenario: the scenario.
        duration: its total run time [s].
    """

    def __init__(self, scenario: Scenario,
                 max_force: float = _PLANT_DEFAULTS["max_applied_force"],
                 max_torque: float = _PLANT_DEFAULTS["max_applied_torque"], dt: float = DT):
        self.scenario = scenario
        self.duration = scenario.duration
        events = scenario.events
        # Plain floats for the scalar per-tick loop; one (6,) wrench per event.
        self._start = [e.start for e in events]
        self._end = [e.end for e in events]
        self._ramp = [e.ramp for e in events]
        self._vectors = np.array([e.wrench() for e in events]).reshape(len(events), 6)
        self._scratch = np.zeros(6)
        self._out = np.zeros(6)
        self._check_bounds(max_force, max_torque, dt)

    def _check_bounds(self, max_force: float, max_torque: float, dt: float) -> None:
        """Each event's vector, then the sum of overlapping events at every sample k dt where
        two or more are active (with :meth:`wrench_into`, the wrench the plant gets)."""
        sc = self.scenario
        check = _Checker(sc.source, sc.lines)
        bounds = {"push": ("force", "N", "max_applied_force", max_force),
                  "twist": ("torque", "Nm", "max_applied_torque", max_torque)}
        for i, e in enumerate(sc.events):
            what, unit, name, bound = bounds[e.kind]
            norm = math.hypot(*e.vector)
            if norm > bound:
                raise check.error(("events", i, "vector"),
                                  f"{what} {norm:.4g} {unit} is above {name} {bound:g} {unit}, "
                                  "the most a simulated person applies")
        if len(sc.events) < 2:
            return
        t = np.arange(int(round(sc.duration / dt)) + 1) * dt
        active = (t >= np.array(self._start)[:, None]) & (t < np.array(self._end)[:, None])
        h = np.zeros(6)
        for k in np.flatnonzero(active.sum(axis=0) >= 2):
            self.wrench_into(float(t[k]), h)
            for (what, unit, name, bound), part in zip(bounds.values(), (h[:3], h[3:]),
                                                       strict=True):
                norm = math.hypot(*part)
                if norm > bound:
                    on = np.flatnonzero(active[:, k])
                    others = " and ".join(f"events[{j}]" for j in on[:-1])
                    raise check.error(
                        ("events", int(on[-1]), "vector"),
                        f"with {others} (overlapping events add up) the {what} reaches "
                        f"{norm:.4g} {unit} at t = {t[k]:.3f} s, above {name} {bound:g} {unit}, "
                        "the most a simulated person applies")

    def _profile(self, i: int, t: float) -> float:
        """s_i(t) in [0, 1]; 0 outside [start, end)."""
        start, end, ramp = self._start[i], self._end[i], self._ramp[i]
        if t < start or t >= end:
            return 0.0
        if t < start + ramp:
            return 0.5 - 0.5 * math.cos(math.pi * (t - start) / ramp)
        if t > end - ramp:
            return 0.5 - 0.5 * math.cos(math.pi * (end - t) / ramp)
        return 1.0

    def wrench_into(self, t: float, out: np.ndarray) -> np.ndarray:
        """Write the wrench at time ``t`` [s] into ``out`` (6,) and return it. Allocates no array.

        ``out`` = [force [N]; torque [Nm]] that the operator applies at the TCP, base frame.
        """
        out[:] = 0.0
        for i in range(len(self._start)):
            s = self._profile(i, t)
            if s != 0.0:
                np.multiply(self._vectors[i], s, out=self._scratch)
                np.add(out, self._scratch, out=out)
        return out

    def wrench(self, t: float) -> np.ndarray:
        """(6,) wrench at time ``t`` [s], in a buffer owned by the operator: copy it to keep it."""
        return self.wrench_into(t, self._out)

    def wrench_series(self, times: np.ndarray) -> np.ndarray:
        """(N, 6) wrench at each of the (N,) times [s] (for plots and ground truth)."""
        times = np.asarray(times, dtype=float).reshape(-1)
        result = np.zeros((times.shape[0], 6))
        for k, t in enumerate(times):
            self.wrench_into(float(t), result[k])
        return result

    def holds(self) -> list[HoldInterval]:
        """The intervals where the wrench is constant and nonzero, in time order.

        For events that do not overlap these are the flat tops of the events, each with its
        event's wrench. Where events overlap, the timeline is cut wherever an event starts, reaches
        or leaves its flat top or ends; a piece during which no event ramps is constant, and
        adjacent constant pieces with the same wrench are merged.
        """
        events = self.scenario.events
        cuts = sorted({c for e in events for c in (e.start, *e.hold, e.end)})
        holds: list[HoldInterval] = []
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            if b - a <= 1e-12:
                continue
            ramping = any(
                (e.start < b and a < e.hold[0]) or (e.hold[1] < b and a < e.end) for e in events
            )
            if ramping:
                continue
            h = sum((e.wrench() for e in events if e.hold[0] <= a and b <= e.hold[1]), np.zeros(6))
            if not np.any(h):
                continue
            if holds and abs(holds[-1].t_end - a) <= 1e-12 and np.array_equal(holds[-1].wrench, h):
                holds[-1] = HoldInterval(holds[-1].t_start, b, h)
            else:
                holds.append(HoldInterval(a, b, h))
        return holds
