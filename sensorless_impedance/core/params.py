"""Every tunable number of the package, declared once with type, default, unit, range and length.

The specs here are the single source of the defaults: the runner builds its configuration from
them, the ROS nodes declare their parameters (with descriptors) from them, and
``config/panda.yaml`` must hold the same values (a test checks that).

``validate`` functions raise ``ValueError`` naming the parameter and what is wrong; the previous
values are never modified (configs are frozen, a change makes a new one).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default, description (with unit), bounds and fixed length."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    length: int | None = None  # fixed length of a vector parameter
    read_only: bool = False
    choices: tuple | None = None

    @property
    def kind(self) -> type:
        d = self.default
        if isinstance(d, tuple):
            return tuple
        return type(d)

    def validate(self, value: Any) -> Any:
        """Checked and normalised value (tuple of floats for vectors); ValueError otherwise."""
        n = self.name
        if self.kind is tuple:
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
                raise ValueError(f"{n}: expected a list of {self.length} numbers, got {value!r}")
            vals = list(value)
            if self.length is not None and len(vals) != self.length:
                raise ValueError(f"{n}: expected {self.length} values, got {len(vals)}")
            out = []
            for i, v in enumerate(vals):
                if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                    raise ValueError(f"{n}[{i}]: expected a number, got {v!r}")
                out.append(self._check_number(float(v), f"{n}[{i}]"))
            return tuple(out)
        if self.kind is bool:
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{n}: expected true or false, got {value!r}")
            return bool(value)
        if self.kind is str:
            if not isinstance(value, str):
                raise ValueError(f"{n}: expected a string, got {value!r}")
            if self.choices is not None and value not in self.choices:
                raise ValueError(f"{n}: {value!r} is not one of {list(self.choices)}")
            return value
        if self.kind is int:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{n}: expected an integer, got {value!r}")
            return int(self._check_number(int(value), n))
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"{n}: expected a number, got {value!r}")
        return self._check_number(float(value), n)

    def _check_number(self, v: float, label: str) -> float:
        if not math.isfinite(v):
            raise ValueError(f"{label}: {v} is not finite")
        if self.low is not None and v < self.low:
            raise ValueError(f"{label}: {v} is below the minimum {self.low}")
        if self.high is not None and v > self.high:
            raise ValueError(f"{label}: {v} is above the maximum {self.high}")
        return v


def _vec(x, n=7) -> tuple:
    return tuple(float(v) for v in (x if hasattr(x, "__len__") else [x] * n))


# --- the specs --------------------------------------------------------------------------------
CONTROLLER_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("mass", _vec([10.0, 10.0, 10.0, 10.0, 10.0, 10.0]),
              "impedance inertia M per axis [kg, kg, kg, kg m^2, kg m^2, kg m^2]", 1e-3, 1e4, 6),
    ParamSpec("stiffness", _vec([2000.0, 2000.0, 2000.0, 100.0, 100.0, 100.0]),
              "impedance stiffness K per axis [N/m x3, Nm/rad x3]", 1.0, 1e5, 6),
    ParamSpec("damping_ratio", _vec([1.0] * 6),
              "impedance damping ratio h per axis, D = 2 h sqrt(M K) [-]", 0.05, 10.0, 6),
    ParamSpec("kp", _vec([400.0, 400.0, 400.0, 400.0, 9200.0, 3700.0, 22000.0]),
              "joint PID proportional gains Kp [1/s^2], accelerations: the torque is B(q) "
              "(Kp e + Kd e_dot + Ki int e)", 0.0, 1e5, 7),
    ParamSpec("kd", _vec([40.0, 40.0, 40.0, 40.0, 230.0, 370.0, 370.0]),
              "joint PID derivative gains Kd [1/s] (dt Kd < 1 keeps a joint stable with its "
              "command one sample late)", 0.0, 2000.0, 7),
    ParamSpec("ki", _vec([8.0, 8.0, 8.0, 8.0, 920.0, 550.0, 6000.0]),
              "joint PID integral gains Ki [1/s^3]", 0.0, 1e5, 7),
    ParamSpec("k_pc", 5.0,
              "CLIK gain K_pc on the pose error x_imp - x(q_measured) [1/s]; the loop's margin "
              "with it is checked against core/stability.py at run time", 0.0, 60.0),
    ParamSpec("k_null", 1.0,
              "null-space gain pulling q_d to the start configuration [1/s]", 0.0, 50.0),
    ParamSpec("wrench_sigma_threshold", 0.03,
              "smallest singular value of the TCP Jacobian [-] below which the wrench the "
              "impedance yields to is scaled down along the near-singular directions (by "
              "(s_i / threshold)^2, see core/controller.py); 0 turns the conditioning off",
              0.0, 0.5),
    ParamSpec("pinv_damping", 1e-3,
              "damping lambda of the TCP Jacobian's damped pseudo-inverse [-]", 0.0, 1.0),
    ParamSpec("compensate_gravity", True,
              "add g(q) to the command (false when the robot compensates gravity itself, as "
              "Franka's torque interface does)", read_only=True),
    ParamSpec("compensate_friction", True, "add the friction model tau_f(qd) to the command"),
    ParamSpec("armature", _vec(0.0),
              "rotor inertia added to B(q)'s diagonal in the model [kg m^2]", 0.0, 10.0, 7,
              read_only=True),
)

# Observer-model parameters every observer has.
_OBSERVER_MODEL_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("armature", _vec(0.0),
              "rotor inertia in the observer's model [kg m^2]", 0.0, 10.0, 7, read_only=True),
    ParamSpec("calibration", "",
              "calibration file (YAML, see core/calibration.py) applied to the observer's model, "
              "or empty for the nominal model [path]", read_only=True),
)


def _ekf_specs(process_noise_torque: ParamSpec, tau_ext_default, with_integral: bool
               ) -> tuple[ParamSpec, ...]:
    """The covariance parameters of an EKF on [qd, q, (int q,) tau_ext] measured by [qd, q]."""
    integral = (ParamSpec("process_noise_integral", _vec(1e-16),
                          "Q block of int q: variance per step [(rad s)^2]", 1e-24, 1.0, 7),)
    return (
        process_noise_torque,
        ParamSpec("process_noise_velocity", _vec(1e-10),
                  "Q block of qd: variance per 1 ms step [(rad/s)^2]", 1e-16, 1.0, 7),
        ParamSpec("process_noise_position", _vec(1e-12),
                  "Q block of q: variance per step [rad^2]", 1e-20, 1.0, 7),
        *(integral if with_integral else ()),
        ParamSpec("process_noise_tau_ext", _vec(tau_ext_default),
                  "Q block of tau_ext (random walk): variance per step [Nm^2]", 1e-12, 1e4, 7),
        ParamSpec("measurement_noise_velocity", _vec(1e-6),
                  "R block of measured qd: variance [(rad/s)^2]", 1e-16, 1.0, 7),
        ParamSpec("measurement_noise_position", _vec(1e-8),
                  "R block of measured q: variance [rad^2]", 1e-20, 1.0, 7),
        ParamSpec("initial_covariance_tau_ext", 1.0,
                  "initial variance of the tau_ext state [Nm^2]", 1e-12, 1e6),
        *_OBSERVER_MODEL_SPECS,
    )


EKF_SPECS: tuple[ParamSpec, ...] = _ekf_specs(
    ParamSpec("process_noise_torque", _vec([2.2e-4, 4.8e-4, 4.6e-4, 5e-4, 3.4e-5, 1.6e-5, 4.6e-6]),
              "variance per step of the unmodelled joint torque [Nm^2], entering the state "
              "through d f / d tau (dt B(q)^-1 on qd). Default: about 2% of a joint PID's torque "
              "response to the default measurement noise, Kp^2 sigma_q^2 + Kd^2 sigma_qd^2 in "
              "joint-torque gains (the paper's on joints 1-4, the defaults at the ready pose's "
              "inertia on 5-7)", 0.0, 1e4, 7),
    [8e-4, 5e-3, 8e-4, 8e-4, 3e-4, 3e-4, 3e-4], with_integral=True)

EKF_COMMANDED_SPECS: tuple[ParamSpec, ...] = _ekf_specs(
    ParamSpec("process_noise_torque", _vec(0.0),
              "variance per step of an unmodelled joint torque entering like the input [Nm^2] "
              "(through dt B(q)^-1 on qd; the input is the applied torque itself, so 0 by default)",
              0.0, 1e4, 7),
    [6e-4, 6e-4, 6e-4, 6e-4, 3e-4, 3e-4, 3e-4], with_integral=False)

MOMENTUM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("k_o", _vec(50.0), "momentum observer gain K_O per joint [1/s]", 0.1, 1000.0, 7),
    *_OBSERVER_MODEL_SPECS,
)

PLANT_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("seed", 0, "seed of the measurement noise [-]", 0, 2**31 - 1, read_only=True),
    ParamSpec("noise_position", 1e-4, "std of the Gaussian noise on measured q [rad]", 0.0, 0.1),
    ParamSpec("noise_velocity", 1e-3, "std of the noise on measured qd [rad/s]", 0.0, 1.0),
    ParamSpec("friction_scale", 1.0, "scale of the plant's Gaz friction (1 = the model's) [-]",
              0.0, 10.0, read_only=True),
    ParamSpec("link_mass_scale", 1.0,
              "scale of every link's mass and inertia in the plant (1 = the model's) [-]",
              0.1, 10.0, read_only=True),
    ParamSpec("link_mass_scales", _vec(1.0),
              "per-body scale of mass and inertia in the plant, multiplying link_mass_scale: entry "
              "i for the body moved by joint i+1 (panda_link1..7; the last also scales the hand "
              "and fingers rigidly attached to panda_link7) [-]", 0.1, 10.0, 7, read_only=True),
    ParamSpec("armature", _vec(0.0), "rotor inertia of the plant's joints [kg m^2]", 0.0, 10.0, 7,
              read_only=True),
    ParamSpec("payload_mass", 0.0, "mass at the TCP unknown to the model [kg]", 0.0, 5.0,
              read_only=True),
    ParamSpec("torque_limits", True, "apply Franka's torque and torque-rate limits"),
    ParamSpec("gravity_compensation", False,
              "franka-like: the plant adds g(q) itself, commands exclude gravity", read_only=True),
    ParamSpec("surface", False, "simulate a stiff horizontal table under the TCP", read_only=True),
    ParamSpec("surface_height", 0.2, "height of the table's top in the base frame [m]", -0.5, 1.5,
              read_only=True),
    ParamSpec("max_applied_force", 300.0,
              "largest force a simulated person applies at the TCP (norm of a scenario's pushes, "
              "overlapping ones summed, and of a /panda_sim/apply_wrench force; beyond it the "
              "scenario is refused, the message ignored): ISO/TS 15066's transient contact limit "
              "for hands and arms (2x 140-160 N), about the most one arm pushes [N]",
              1.0, 1e4, read_only=True),
    ParamSpec("max_applied_torque", 30.0,
              "largest torque about the TCP a simulated person applies (norm, as "
              "max_applied_force, for twists): max_applied_force at a 0.1 m lever arm of a hand "
              "on a hand-held TCP [Nm]", 0.1, 1e3, read_only=True),
)

SPECS: dict[str, tuple[ParamSpec, ...]] = {
    "controller": CONTROLLER_SPECS,
    "ekf": EKF_SPECS,
    "ekf_commanded": EKF_COMMANDED_SPECS,
    "momentum": MOMENTUM_SPECS,
    "plant": PLANT_SPECS,
}


def spec_defaults(specs: tuple[ParamSpec, ...]) -> dict[str, Any]:
    return {s.name: s.default for s in specs}


def validate(specs: tuple[ParamSpec, ...], values: Mapping[str, Any], *, where: str,
             base: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Merge ``values`` over ``base`` (default: the specs' defaults) and validate every field.

    Raises ValueError ``"<where>: <name>: <problem>"``; an unknown name lists the known ones.
    """
    by_name = {s.name: s for s in specs}
    out = dict(base) if base is not None else spec_defaults(specs)
    for key, value in values.items():
        spec = by_name.get(key)
        if spec is None:
            raise ValueError(f"{where}: unknown parameter {key!r} (known: {sorted(by_name)})")
        try:
            out[key] = spec.validate(value)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    return out


def _arrays(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (np.array(v) if isinstance(v, tuple) else v) for k, v in d.items()}


@dataclass(frozen=True)
class ControllerConfig:
    """Gains of the impedance + position controller (arrays are read-only views)."""

    mass: np.ndarray
    stiffness: np.ndarray
    damping_ratio: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    ki: np.ndarray
    k_pc: float
    k_null: float
    wrench_sigma_threshold: float
    pinv_damping: float
    compensate_gravity: bool
    compensate_friction: bool
    armature: np.ndarray

    @property
    def damping(self) -> np.ndarray:
        """D = 2 h sqrt(M K) (6,) [N s/m, Nm s/rad]."""
        return 2.0 * self.damping_ratio * np.sqrt(self.mass * self.stiffness)


@dataclass(frozen=True)
class EkfConfig:
    process_noise_torque: np.ndarray
    process_noise_velocity: np.ndarray
    process_noise_position: np.ndarray
    process_noise_integral: np.ndarray
    process_noise_tau_ext: np.ndarray
    measurement_noise_velocity: np.ndarray
    measurement_noise_position: np.ndarray
    initial_covariance_tau_ext: float
    armature: np.ndarray
    calibration: str


@dataclass(frozen=True)
class EkfCommandedConfig:
    """Covariances of the commanded-torque EKF (:mod:`.ekf_commanded`)."""

    process_noise_torque: np.ndarray
    process_noise_velocity: np.ndarray
    process_noise_position: np.ndarray
    process_noise_tau_ext: np.ndarray
    measurement_noise_velocity: np.ndarray
    measurement_noise_position: np.ndarray
    initial_covariance_tau_ext: float
    armature: np.ndarray
    calibration: str


@dataclass(frozen=True)
class MomentumConfig:
    k_o: np.ndarray
    armature: np.ndarray
    calibration: str


@dataclass(frozen=True)
class PlantConfig:
    seed: int
    noise_position: float
    noise_velocity: float
    friction_scale: float
    link_mass_scale: float
    link_mass_scales: np.ndarray
    armature: np.ndarray
    payload_mass: float
    torque_limits: bool
    gravity_compensation: bool
    surface: bool
    surface_height: float
    max_applied_force: float
    max_applied_torque: float


_CONFIG_CLASSES = {
    "controller": ControllerConfig,
    "ekf": EkfConfig,
    "ekf_commanded": EkfCommandedConfig,
    "momentum": MomentumConfig,
    "plant": PlantConfig,
}


def make_config(group: str, values: Mapping[str, Any] | None = None, *, where: str | None = None,
                base=None):
    """Validated frozen config of ``group`` ('controller', 'ekf', 'ekf_commanded', 'momentum',
    'plant')."""
    specs = SPECS[group]
    base_dict = None if base is None else to_dict(base)
    checked = validate(specs, values or {}, where=where or group, base=base_dict)
    cfg = _CONFIG_CLASSES[group](**_arrays(checked))
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    return cfg


def to_dict(cfg) -> dict[str, Any]:
    """Plain values (tuples for vectors) of a config, as YAML and ROS parameters hold them."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = tuple(float(x) for x in v) if isinstance(v, np.ndarray) else v
    return out
