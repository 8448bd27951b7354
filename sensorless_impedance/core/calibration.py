"""Model calibration: the file format, its validation, and its application to a robot model.

A calibration corrects the observers' model of the Panda (never the plant, never the controller)
with what a least-squares fit on a free-motion recording found (:mod:`.identification`). It is a
YAML file::

    format: sensorless_impedance_calibration
    version: 1
    joints: [panda_joint1, ..., panda_joint7]   # URDF order; must be exactly these
    friction:                                   # one entry per joint, torque the motors ADD [Nm]
      panda_joint1: {model: gaz, p1: 0.55, p2: 5.1, p3: 0.04}
      panda_joint2: {model: coulomb_viscous, coulomb: 0.8, viscous: 0.1, smoothing: 0.02}
      ...
    offset: [7 values]          # [Nm] constant torque the motors add (sensor / gravity bias)
    armature: [7 values] | null # [kg m^2] rotor inertia on B's diagonal (replaces the configured)
    payload: null | {mass: 0.5, com: [0.0, 0.0, 0.05]}   # [kg], [m] in the flange frame panda_link8
    links: null | {panda_joint1: {mass: ..., com: [3],
                                  inertia: [ixx, ixy, iyy, ixz, iyz, izz]}, ...}
    fit: {...}                  # information only (source bag, held-out RMSE), not used

Friction models (``qd`` [rad/s]; both are 0 at rest, the constant part is ``offset``):

- ``gaz`` (Gaz et al. 2019): ``p1 / (1 + exp(-p2 (qd + p3))) - p1 / (1 + exp(-p2 p3))``,
  ``p1`` [Nm] >= 0, ``p2`` [s/rad] > 0, ``p3`` [rad/s];
- ``coulomb_viscous``: ``coulomb tanh(qd / smoothing) + viscous qd``, ``coulomb`` [Nm] >= 0,
  ``viscous`` [Nm s/rad] >= 0, ``smoothing`` [rad/s] > 0.

``links`` replaces the inertial parameters of the body moved by joint i (Pinocchio's joint
body: for joint 7 it includes the hand and fingers, which are fixed to it): mass [kg], centre
of mass [m] in the joint's frame (the URDF link frame) and the inertia about the centre of mass
in that frame's axes [kg m^2]. Each must be physically consistent (:func:`check_inertial`:
positive mass, positive-definite inertia, triangle inequalities), as Gaz et al. require.
``payload`` adds a point mass at ``com`` (flange frame) to the last body, after ``links``.

With a calibration the model's :meth:`RobotModel.friction` is the calibrated friction PLUS the
offset: everything the motors add besides the rigid-body dynamics.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .conventions import JOINT_NAMES, N_JOINTS

FORMAT = "sensorless_impedance_calibration"
VERSION = 1
FRICTION_MODELS = {
    "gaz": ("p1", "p2", "p3"),
    "coulomb_viscous": ("coulomb", "viscous", "smoothing"),
}
#: Frame of the payload's centre of mass.
FLANGE_FRAME = "panda_link8"
_TOP_KEYS = ("format", "version", "joints", "friction", "offset", "armature", "payload", "links",
             "fit")
_REQUIRED = ("format", "version", "joints", "friction", "offset")


@dataclass(frozen=True)
class JointFriction:
    """Friction of one joint: ``model`` ('gaz' or 'coulomb_viscous') and its parameters."""

    model: str
    params: dict[str, float]

    def torque(self, qd: float | np.ndarray) -> np.ndarray:
        """Friction torque [Nm] the motors add at velocity qd [rad/s]."""
        p = self.params
        qd = np.asarray(qd, dtype=float)
        if self.model == "gaz":
            return (p["p1"] / (1.0 + np.exp(-p["p2"] * (qd + p["p3"])))
                    - p["p1"] / (1.0 + np.exp(-p["p2"] * p["p3"])))
        return p["coulomb"] * np.tanh(qd / p["smoothing"]) + p["viscous"] * qd


@dataclass(frozen=True)
class LinkInertial:
    """Inertial parameters of one joint's body: mass [kg], com (3,) [m] in the joint frame,
    inertia (6,) [ixx, ixy, iyy, ixz, iyz, izz] about the com [kg m^2]."""

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]

    def inertia_matrix(self) -> np.ndarray:
        ixx, ixy, iyy, ixz, iyz, izz = self.inertia
        return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


@dataclass(frozen=True)
class Payload:
    """A point mass [kg] at com (3,) [m] in the flange frame ``panda_link8``."""

    mass: float
    com: tuple[float, float, float]


@dataclass(frozen=True)
class Calibration:
    """A validated calibration (see the module docstring for the meaning of each field).

    Attributes:
        friction: (7,) one :class:`JointFriction` per joint, URDF order.
        offset: (7,) [Nm].
        armature: (7,) [kg m^2] or None (keep the model's configured armature).
        payload: :class:`Payload` or None.
        links: (7,) :class:`LinkInertial` or None (keep the URDF's).
        fit: free-form information about the fit.
        source: the file it was read from, or ``"<memory>"``.
    """

    friction: tuple[JointFriction, ...]
    offset: np.ndarray
    armature: np.ndarray | None = None
    payload: Payload | None = None
    links: tuple[LinkInertial, ...] | None = None
    fit: dict = field(default_factory=dict, hash=False)
    source: str = "<memory>"

    def friction_model(self) -> FrictionModel:
        return FrictionModel(self.friction, self.offset)

    def to_dict(self) -> dict[str, Any]:
        """Plain data in the file's layout (for :func:`save_calibration`)."""
        out: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "joints": list(JOINT_NAMES),
            "friction": {n: {"model": f.model, **{k: float(v) for k, v in f.params.items()}}
                         for n, f in zip(JOINT_NAMES, self.friction, strict=True)},
            "offset": [float(v) for v in self.offset],
            "armature": None if self.armature is None else [float(v) for v in self.armature],
            "payload": None if self.payload is None else {
                "mass": float(self.payload.mass), "com": [float(v) for v in self.payload.com]},
            "links": None if self.links is None else {
                n: {"mass": float(l.mass), "com": [float(v) for v in l.com],
                    "inertia": [float(v) for v in l.inertia]}
                for n, l in zip(JOINT_NAMES, self.links, strict=True)},
        }
        if self.fit:
            out["fit"] = _plain(self.fit)
        return out


class FrictionModel:
    """Vectorised calibrated friction of the 7 joints plus the constant offset.

    ``torque(qd)`` (7,) [Nm] and ``derivative(qd)`` (7,) [Nm s/rad], no allocation beyond the
    results. Both kinds are evaluated for every joint with the other kind's gains at 0.
    """

    def __init__(self, friction: tuple[JointFriction, ...], offset: np.ndarray):
        z = np.zeros(N_JOINTS)
        self.p1, self.p2, self.p3 = z.copy(), np.ones(N_JOINTS), z.copy()
        self.fc, self.fv, self.eps = z.copy(), z.copy(), np.ones(N_JOINTS)
        for j, f in enumerate(friction):
            p = f.params
            if f.model == "gaz":
                self.p1[j], self.p2[j], self.p3[j] = p["p1"], p["p2"], p["p3"]
            else:
                self.fc[j], self.fv[j], self.eps[j] = p["coulomb"], p["viscous"], p["smoothing"]
        self.offset = np.array(offset, dtype=float)
        self._gaz0 = self.p1 / (1.0 + np.exp(-self.p2 * self.p3))

    def torque(self, qd: np.ndarray) -> np.ndarray:
        return (self.p1 / (1.0 + np.exp(-self.p2 * (qd + self.p3))) - self._gaz0
                + self.fc * np.tanh(qd / self.eps) + self.fv * qd + self.offset)

    def derivative(self, qd: np.ndarray) -> np.ndarray:
        e = np.exp(-self.p2 * (qd + self.p3))
        th = np.tanh(qd / self.eps)
        return (self.p1 * self.p2 * e / (1.0 + e) ** 2 + self.fc * (1.0 - th * th) / self.eps
                + self.fv)


# --------------------------------------------------------------------------------------------------
# Physical consistency
# --------------------------------------------------------------------------------------------------
def inertial_problems(mass: float, inertia: np.ndarray, tol: float = 1e-9) -> list[str]:
    """Why (mass [kg], 3x3 inertia about the com [kg m^2]) is not physical; [] if it is.

    Checks (Gaz et al., Sousa & Cortesao): mass > 0; inertia symmetric positive-definite; its
    principal moments satisfy the triangle inequalities I1 + I2 >= I3 (every permutation).
    """
    problems = []
    if not (math.isfinite(mass) and mass > 0.0):
        problems.append(f"mass {mass} is not positive")
    I = np.asarray(inertia, dtype=float)
    if I.shape != (3, 3) or not np.all(np.isfinite(I)):
        return problems + ["inertia is not a finite 3x3 matrix"]
    if np.abs(I - I.T).max() > 1e-12 + 1e-9 * np.abs(I).max():
        problems.append("inertia is not symmetric")
    w = np.linalg.eigvalsh(0.5 * (I + I.T))
    if w[0] <= tol:
        problems.append(f"inertia is not positive-definite (principal moments {w.tolist()})")
    elif w[0] + w[1] < w[2] * (1.0 - 1e-9):
        problems.append(f"principal moments {w.tolist()} violate the triangle inequality "
                        f"I1 + I2 >= I3")
    return problems


def check_inertial(mass: float, inertia: np.ndarray, what: str = "link") -> None:
    """ValueError naming ``what`` if (mass, inertia about the com) is not physical."""
    problems = inertial_problems(mass, inertia)
    if problems:
        raise ValueError(f"{what}: not physically consistent: {'; '.join(problems)}")


# --------------------------------------------------------------------------------------------------
# Loading, validation, saving
# --------------------------------------------------------------------------------------------------
def _is_number(v: Any) -> bool:
    return (isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))
            and math.isfinite(float(v)))


class _Check:
    def __init__(self, source: str):
        self.source = source

    def error(self, where: str, problem: str) -> ValueError:
        return ValueError(f"{self.source}: {where + ': ' if where else ''}{problem}")

    def number(self, v: Any, where: str, low: float | None = None, strict: bool = False) -> float:
        if not _is_number(v):
            raise self.error(where, f"must be a finite number, got {v!r}")
        v = float(v)
        if low is not None and (v <= low if strict else v < low):
            raise self.error(where, f"must be {'>' if strict else '>='} {low}, got {v}")
        return v

    def vector(self, v: Any, n: int, where: str, low: float | None = None) -> np.ndarray:
        if not isinstance(v, (list, tuple)) or len(v) != n or not all(_is_number(x) for x in v):
            raise self.error(where, f"must be a list of {n} finite numbers, got {v!r}")
        out = np.array([float(x) for x in v])
        if low is not None and np.any(out < low):
            raise self.error(where, f"every value must be >= {low}, got {out.tolist()}")
        return out

    def mapping(self, v: Any, where: str, keys: tuple[str, ...], required: tuple[str, ...]) -> dict:
        if not isinstance(v, dict):
            raise self.error(where, f"must be a mapping with keys {', '.join(keys)}, got {v!r}")
        for k in v:
            if k not in keys:
                raise self.error(f"{where}.{k}" if where else str(k),
                                 f"unknown key {k!r} (allowed: {', '.join(keys)})")
        for k in required:
            if k not in v:
                raise self.error(where, f"missing key {k!r}")
        return v


def _parse_friction(raw: Any, check: _Check) -> tuple[JointFriction, ...]:
    raw = check.mapping(raw, "friction", JOINT_NAMES, JOINT_NAMES)
    out = []
    for name in JOINT_NAMES:
        where = f"friction.{name}"
        entry = raw[name]
        if not isinstance(entry, dict) or entry.get("model") not in FRICTION_MODELS:
            got = entry.get("model") if isinstance(entry, dict) else entry
            raise check.error(where, f"needs 'model' one of {list(FRICTION_MODELS)}, got {got!r}")
        model = entry["model"]
        keys = FRICTION_MODELS[model]
        check.mapping(entry, where, ("model",) + keys, ("model",) + keys)
        if model == "gaz":
            params = {"p1": check.number(entry["p1"], f"{where}.p1", 0.0),
                      "p2": check.number(entry["p2"], f"{where}.p2", 0.0, strict=True),
                      "p3": check.number(entry["p3"], f"{where}.p3")}
        else:
            params = {"coulomb": check.number(entry["coulomb"], f"{where}.coulomb", 0.0),
                      "viscous": check.number(entry["viscous"], f"{where}.viscous", 0.0),
                      "smoothing": check.number(entry["smoothing"], f"{where}.smoothing", 0.0,
                                                strict=True)}
        out.append(JointFriction(model, params))
    return tuple(out)


def _parse_links(raw: Any, check: _Check) -> tuple[LinkInertial, ...]:
    raw = check.mapping(raw, "links", JOINT_NAMES, JOINT_NAMES)
    out = []
    for name in JOINT_NAMES:
        where = f"links.{name}"
        entry = check.mapping(raw[name], where, ("mass", "com", "inertia"),
                              ("mass", "com", "inertia"))
        mass = check.number(entry["mass"], f"{where}.mass")
        com = check.vector(entry["com"], 3, f"{where}.com")
        inertia = check.vector(entry["inertia"], 6, f"{where}.inertia")
        link = LinkInertial(mass, tuple(com), tuple(inertia))
        problems = inertial_problems(mass, link.inertia_matrix())
        if problems:
            raise check.error(where, "not physically consistent: " + "; ".join(problems))
        out.append(link)
    return tuple(out)


def parse_calibration(data: Any, source: str = "<memory>") -> Calibration:
    """Validate a calibration given as plain data (e.g. ``yaml.safe_load`` of a file).

    Raises:
        ValueError: naming ``source``, the key (``friction.panda_joint3.p2``) and the problem.
    """
    check = _Check(source)
    data = check.mapping(data, "", _TOP_KEYS, _REQUIRED)
    if data["format"] != FORMAT:
        raise check.error("format", f"must be {FORMAT!r}, got {data['format']!r}")
    if data["version"] != VERSION:
        raise check.error("version", f"unsupported version {data['version']!r} (this code reads "
                                     f"{VERSION})")
    if list(data["joints"] or []) != list(JOINT_NAMES):
        raise check.error("joints", f"must be {list(JOINT_NAMES)} (URDF order), got "
                                    f"{data['joints']!r}")
    friction = _parse_friction(data["friction"], check)
    offset = check.vector(data["offset"], N_JOINTS, "offset")
    armature = data.get("armature")
    if armature is not None:
        armature = check.vector(armature, N_JOINTS, "armature", low=0.0)
    payload = data.get("payload")
    if payload is not None:
        payload = check.mapping(payload, "payload", ("mass", "com"), ("mass", "com"))
        mass = check.number(payload["mass"], "payload.mass", 0.0)
        com = check.vector(payload["com"], 3, "payload.com")
        if np.linalg.norm(com) > 1.0:
            raise check.error("payload.com", f"is {np.linalg.norm(com):.3f} m from the flange; "
                                             f"expected within 1 m")
        payload = Payload(mass, tuple(com))
    links = data.get("links")
    if links is not None:
        links = _parse_links(links, check)
    fit = data.get("fit") or {}
    if not isinstance(fit, dict):
        raise check.error("fit", f"must be a mapping, got {fit!r}")
    return Calibration(friction, offset, armature, payload, links, fit, source)


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration file.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not valid YAML, or not a valid calibration (the message names the file,
            the key and the problem).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise ValueError(f"{where}: not valid YAML: {getattr(e, 'problem', e)}") from None
    return parse_calibration(data, str(path))


def save_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write ``cal`` as YAML (re-validated on the way out); returns the path."""
    data = cal.to_dict()
    parse_calibration(data, str(path))  # never write a file this module would refuse
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ("# Model calibration of sensorless_impedance (see sensorless_impedance/core/"
              "calibration.py).\n# Written by `sensorless-impedance calibrate`; loaded by the "
              "observers' `calibration` parameter.\n")
    path.write_text(header + yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def nominal_calibration(friction_scale: float = 1.0) -> Calibration:
    """The nominal model written as a calibration: Gaz friction of conventions, no offset."""
    from .conventions import FRICTION_P1, FRICTION_P2, FRICTION_P3

    friction = tuple(JointFriction("gaz", {"p1": float(friction_scale * FRICTION_P1[j]),
                                           "p2": float(FRICTION_P2[j]),
                                           "p3": float(FRICTION_P3[j])})
                     for j in range(N_JOINTS))
    return Calibration(friction, np.zeros(N_JOINTS))


def _plain(v):
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def resolve_calibration(value: str | Path | Calibration | None) -> Calibration | None:
    """A Calibration from a parameter value: '' or None -> None, a path -> loaded, or as is."""
    if value is None or isinstance(value, Calibration):
        return value
    if isinstance(value, (str, Path)) and str(value) == "":
        return None
    return load_calibration(value)


# --------------------------------------------------------------------------------------------------
# Application to Pinocchio
# --------------------------------------------------------------------------------------------------
def apply_to_pinocchio(cal: Calibration, model) -> None:
    """Apply ``links``, ``payload`` and ``armature`` of ``cal`` to a pinocchio Model in place."""
    import pinocchio as pin

    if cal.links is not None:
        for j, link in enumerate(cal.links, start=1):
            model.inertias[j] = pin.Inertia(link.mass, np.array(link.com), link.inertia_matrix())
    if cal.payload is not None and cal.payload.mass > 0.0:
        frame = model.frames[model.getFrameId(FLANGE_FRAME)]
        c_joint = frame.placement.act(np.array(cal.payload.com))
        parent = frame.parentJoint
        model.inertias[parent] = model.inertias[parent] + pin.Inertia(
            cal.payload.mass, c_joint, np.zeros((3, 3)))
    if cal.armature is not None:
        model.armature = np.array(cal.armature, dtype=float)
