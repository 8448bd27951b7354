"""The external-torque observers behind one interface, and the one registry that builds them.

An observer (:class:`Observer`) estimates ``tau_ext`` (7,) [Nm], the torque the environment
applies to the joints (:mod:`.conventions`), one sample at a time from the measurement
(qd [rad/s], q [rad]) and an input u, which is either

- ``"reference"``: the position controller's reference of the previous sample
  ``[qd_d; q_d; int q_d]`` (21,) (the paper's EKF, :class:`PaperEkfObserver`), or
- ``"applied_torque"``: the joint state's effort (7,) [Nm], the torque the motors applied over
  the last period (the commanded-torque EKF, :class:`CommandedEkfObserver`, and the momentum
  observer, :class:`MomentumBankObserver`).

:data:`OBSERVERS` maps each observer name (the ``observer`` choice of the nodes, the CLI and the
runner; their topic prefixes are :data:`.conventions.OBSERVER_PREFIX`) to its entry, and
:func:`make_observer` builds one from its configuration; each entry also names the observer's
linearisation at rest, its part of the loop that :mod:`.stability` analyses
(:mod:`.observer_linearisation`). The per-sample pipeline around an
observer (joint-state gate, health monitor, restart after a gap, wrench) is
:class:`.observer_pipeline.ObserverPipeline`.

Besides the observers, this module has what each needs besides its filter: its model (with an
optional calibration) and, for the paper's EKF, the controller's compensation error under a
calibrated model.

The paper's EKF assumes that the controller's compensation ``C qd + g + tau_f`` is exact, so the
closed loop is ``B qdd = tau_PID + tau_ext``. When the model is wrong that is not so: the robot
obeys ``B qdd = tau_PID + d(q, qd) + tau_ext`` with ``d`` the controller's compensation minus
the true one, and the filter's estimate is ``d + tau_ext``. With a calibration, ``d`` is known as
the controller's compensation minus the calibrated model's (:class:`CompensationResidual`), and
the estimate is corrected at its output, ``tau_ext = estimate - d(q, qd)``; the filter itself is
unchanged (its B is the calibrated one).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .calibration import Calibration, resolve_calibration
from .conventions import DT, N_JOINTS, OBSERVER_PREFIX
from .ekf import JointTorqueEKF, PaperEKF
from .ekf_commanded import CommandedTorqueEKF
from .momentum_observer import MomentumObserver, momentum_terms
from .observer_linearisation import (
    CommandedEkfLinearisation,
    MomentumLinearisation,
    ObserverLinearisation,
    PaperEkfLinearisation,
)
from .params import ControllerConfig, make_config
from .robot_model import RobotModel

N = N_JOINTS
#: Input u of an observer: the controller's reference of the previous sample (21,).
REFERENCE = "reference"
#: Input u of an observer: the joint state's effort (7,) [Nm].
APPLIED_TORQUE = "applied_torque"
_NO_DIAGNOSTICS = np.zeros(0)
_NO_DIAGNOSTICS.flags.writeable = False


def observer_model(armature, calibration: str | Calibration | None) -> RobotModel:
    """The observer's RobotModel: ``armature`` [kg m^2] and the calibration (path, object or
    empty/None for the nominal model)."""
    return RobotModel(armature=armature, calibration=resolve_calibration(calibration))


def compensation(model: RobotModel, config: ControllerConfig, q: np.ndarray,
                 qd: np.ndarray) -> np.ndarray:
    """The controller's compensation torque (7,) [Nm] computed with ``model``: ``C qd + g``
    (without g if the controller does not compensate gravity) plus ``tau_f`` if it compensates
    friction, as :mod:`.position_controller` adds it."""
    out = model.nonlinear_effects(q, qd)
    if not config.compensate_gravity:
        out = out - model.gravity(q)
    if config.compensate_friction:
        out = out + model.friction(qd)
    return out


class CompensationResidual:
    """``d(q, qd)`` (7,) [Nm] = the controller's compensation (its nominal model) minus the same
    compensation with the calibrated model: the torque the paper's EKF attributes to the
    environment although it is model error."""

    def __init__(self, controller_model: RobotModel, calibrated_model: RobotModel,
                 config: ControllerConfig):
        self.controller_model = controller_model
        self.calibrated_model = calibrated_model
        self.config = config

    def __call__(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return (compensation(self.controller_model, self.config, q, qd)
                - compensation(self.calibrated_model, self.config, q, qd))


# --------------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------------
class Observer(Protocol):
    """What the pipeline (:class:`.observer_pipeline.ObserverPipeline`) needs of an observer.

    Attributes:
        input: which u :meth:`step` takes: :data:`REFERENCE` or :data:`APPLIED_TORQUE`.
        model: the observer's robot model (its kinematics also give the wrench).
        filter: the Kalman filter the health monitor (:class:`.safety.EkfHealth`) checks and
            recovers, or None (no health monitor).
        initialized: whether the observer has had its first sample.
    """

    input: str
    model: RobotModel
    filter: JointTorqueEKF | None

    @property
    def initialized(self) -> bool: ...

    def step(self, qd: np.ndarray, q: np.ndarray, u: np.ndarray | None) -> np.ndarray:
        """One sample: the measurement qd (7,) [rad/s], q (7,) [rad] and the input u; returns
        tau_ext (7,) [Nm] (an array the observer may reuse: read it before the next call)."""

    def reset(self, qd: np.ndarray, q: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """Restart at this measurement KEEPING tau_ext (the restart after a gap in the samples;
        at the first sample, the start); returns tau_ext (7,) [Nm] as :meth:`step`."""

    def current(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """The estimate tau_ext (7,) [Nm] at the measurement of the last step, as it is now (after
        the health monitor recovered the filter in place)."""

    def set_config(self, config) -> None:
        """New parameters (the observer's config group, :mod:`.params`), the state kept."""

    def replay(self, qd: np.ndarray, q: np.ndarray, u: np.ndarray, start: int, stop: int,
               health, tau: np.ndarray) -> tuple[int, int] | None:
        """Samples ``start .. stop - 1`` of a recording with the health test in one compiled
        call (:meth:`.ekf.JointTorqueEKF.run`, which says what it takes and returns; row k of u
        is the input sample k takes), or None where this observer has none (then the pipeline
        steps each sample)."""

    def diagnostics(self) -> np.ndarray:
        """What the observer has to say of its last step: for the EKFs (3,) [|innovation of qd|
        [rad/s], |innovation of q| [rad], NIS [-]], else empty (0,)."""


class _KalmanObserver:
    """What both EKF observers share: the filter, its config and its diagnostics."""

    input = APPLIED_TORQUE

    def __init__(self, kf: JointTorqueEKF):
        self.filter = kf
        self.model = kf.model
        self._diagnostics = np.zeros(3)

    @property
    def initialized(self) -> bool:
        return self.filter.initialized

    def set_config(self, config) -> None:
        self.filter.set_config(config)

    def current(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return self.filter.tau_ext

    def replay(self, qd, q, u, start, stop, health, tau):
        return self.filter.run(qd, q, u, start, stop, health, tau)

    def diagnostics(self) -> np.ndarray:
        kf, d = self.filter, self._diagnostics
        y = kf.y
        d[0] = np.sqrt(y[:N] @ y[:N])
        d[1] = np.sqrt(y[N:] @ y[N:])
        d[2] = kf.nis
        return d


class PaperEkfObserver(_KalmanObserver):
    """The paper's EKF (:class:`.ekf.PaperEKF`), input the controller's reference of the previous
    sample (21,), and, under a calibrated model, its output corrected by the controller's
    compensation error (:class:`CompensationResidual`): ``tau_ext = estimate - d(q, qd)``.

    Args:
        model: the filter's model (with its calibration, if any).
        config: the EKF's covariances (:data:`.params.EKF_SPECS`).
        pid_gains: (kp, kd, ki) (7,) each, the controller's PID gains.
        dt: sample period [s].
        controller: the controller's configuration (its armature shapes its PID, its
            compensation switches the correction); None until :meth:`set_controller`.
        controller_model: the controller's model, if at hand (else built from ``controller``).
    """

    input = REFERENCE

    def __init__(self, model: RobotModel, config, pid_gains, dt: float,
                 controller: ControllerConfig | None = None,
                 controller_model: RobotModel | None = None):
        super().__init__(PaperEKF(model, config, pid_gains, dt))
        #: ``d(q, qd)`` under a calibrated model (None: the output is the filter's).
        self.correction: CompensationResidual | None = None
        if controller is not None:
            self.set_controller(controller, controller_model)

    def set_controller(self, config: ControllerConfig,
                       controller_model: RobotModel | None = None) -> None:
        """The controller's configuration is known: its model (whose B(q) shapes its PID) and,
        under a calibrated model, the compensation error. The PID gains are not taken from it
        (see :meth:`set_pid_gains`)."""
        cm = RobotModel(armature=config.armature) if controller_model is None else controller_model
        self.filter.set_pid_model(cm)
        self.correction = (CompensationResidual(cm, self.model, config)
                           if self.model.calibration is not None else None)

    def set_pid_gains(self, kp, kd, ki) -> None:
        """The controller's PID gains, from the next step on (:meth:`.ekf.PaperEKF.set_pid_gains`
        says when to call it)."""
        self.filter.set_pid_gains(kp, kd, ki)

    def step(self, qd, q, u):
        te = self.filter.step(qd, q, u)
        return te if self.correction is None else te - self.correction(q, qd)

    def reset(self, qd, q, u=None):
        """Restart at the measurement keeping tau_ext; with u (the reference of the previous
        sample) int q is the reference's int q_d plus dt q, the controller's integral at this
        sample (zero integral error assumed), as a filter that starts after the controller
        must have it (else Ki times the missed integral would appear as tau_ext); without u,
        ``dt q`` (the controller's integral after its first sample)."""
        kf = self.filter
        kf.reset(qd, q, int_q=None if u is None else u[2 * N:] + kf.dt * q,
                 tau_ext=kf.tau_ext.copy())
        return self.current(q, qd)

    def current(self, q, qd):
        te = self.filter.tau_ext
        return te if self.correction is None else te - self.correction(q, qd)

    def replay(self, qd, q, u, start, stop, health, tau):
        # The compensation error's correction is Python's: each sample stepped then.
        return None if self.correction is not None else \
            self.filter.run(qd, q, u, start, stop, health, tau)


class CommandedEkfObserver(_KalmanObserver):
    """The commanded-torque EKF (:class:`.ekf_commanded.CommandedTorqueEKF`), input the joint
    state's effort (7,) [Nm]."""

    def __init__(self, model: RobotModel, config, dt: float):
        super().__init__(CommandedTorqueEKF(model, config, dt))

    def step(self, qd, q, u):
        return self.filter.step(qd, q, u)

    def reset(self, qd, q, u=None):
        self.filter.reset(qd, q, tau_ext=self.filter.tau_ext.copy())
        return self.filter.tau_ext


class MomentumBankObserver:
    """The momentum observer (:class:`.momentum_observer.MomentumObserver`), input the joint
    state's effort (7,) [Nm], as a bank of gains run in one vectorised step: row 0 is the
    configured ``k_o`` (the estimate), rows 1.. the gains of ``sweep`` [1/s] (all joints).

    Attributes:
        bank: the residuals of every row (m, 7) [Nm] after the last step.
    """

    input = APPLIED_TORQUE
    filter = None

    def __init__(self, model: RobotModel, k_o, dt: float, sweep=()):
        self.model = model
        gains = np.vstack([np.broadcast_to(np.asarray(k_o, dtype=float), (N,))]
                          + [np.full(N, float(k)) for k in sweep])
        self.momentum = MomentumObserver(model, gains, dt)

    @property
    def initialized(self) -> bool:
        return self.momentum.initialized

    @property
    def bank(self) -> np.ndarray:
        return self.momentum.r

    def step(self, qd, q, u):
        p, beta = momentum_terms(self.model, q, qd)
        return self.momentum.step(p, beta, u)[0]

    def reset(self, qd, q, u=None):
        """Restart at the measurement keeping the residuals
        (:meth:`.momentum_observer.MomentumObserver.restart`)."""
        p, beta = momentum_terms(self.model, q, qd)
        return self.momentum.restart(p, beta)[0]

    def current(self, q, qd):
        return self.momentum.r[0]

    def replay(self, qd, q, u, start, stop, health, tau):
        return None

    def set_config(self, config) -> None:
        """New ``k_o`` of row 0 (the sweep's rows kept)."""
        gains = self.momentum.k_o.copy()
        gains[0] = config.k_o
        self.momentum.set_gain(gains)

    def diagnostics(self) -> np.ndarray:
        return _NO_DIAGNOSTICS


# --------------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObserverEntry:
    """One observer of the registry.

    Attributes:
        name: the observer's name (a key of :data:`.conventions.OBSERVER_PREFIX`).
        prefix: its topic prefix.
        group: its configuration group (:func:`.params.make_config`; also the field of
            :class:`.runner.RunSettings` and the section of a bag's run configuration).
        input: the u its step takes (:data:`REFERENCE` or :data:`APPLIED_TORQUE`).
        factory: ``(model, config, dt, controller, controller_model, sweep) -> Observer``.
        linearisation: the observer linearised at rest as a block of the loop analysed by
            :mod:`.stability`, ``(config, controller, model, dt) -> ObserverLinearisation``
            (:mod:`.observer_linearisation`).
    """

    name: str
    group: str
    input: str
    factory: Callable[..., Observer]
    linearisation: Callable[..., ObserverLinearisation]

    @property
    def prefix(self) -> str:
        return OBSERVER_PREFIX[self.name]


def _paper_ekf(model, config, dt, controller, controller_model, sweep):
    gains = controller if controller is not None else make_config("controller")
    return PaperEkfObserver(model, config, (gains.kp, gains.kd, gains.ki), dt, controller,
                            controller_model)


def _commanded_ekf(model, config, dt, controller, controller_model, sweep):
    return CommandedEkfObserver(model, config, dt)


def _momentum(model, config, dt, controller, controller_model, sweep):
    return MomentumBankObserver(model, config.k_o, dt, sweep)


#: Observer name -> its entry; the one place that knows which class each name is.
OBSERVERS: dict[str, ObserverEntry] = {e.name: e for e in (
    ObserverEntry("ekf", "ekf", REFERENCE, _paper_ekf, PaperEkfLinearisation),
    ObserverEntry("ekf_commanded_torque", "ekf_commanded", APPLIED_TORQUE, _commanded_ekf,
                  CommandedEkfLinearisation),
    ObserverEntry("momentum", "momentum", APPLIED_TORQUE, _momentum, MomentumLinearisation),
)}
assert set(OBSERVERS) == set(OBSERVER_PREFIX), "every observer name has a topic prefix"


def observer_entry(name: str) -> ObserverEntry:
    """The registry's entry of ``name``; ValueError naming the choices if there is none."""
    try:
        return OBSERVERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"observer: {name!r} is not one of {list(OBSERVERS)}") from None


def make_observer(name: str, config, dt: float = DT, *, model: RobotModel | None = None,
                  controller: ControllerConfig | None = None,
                  controller_model: RobotModel | None = None, sweep=()) -> Observer:
    """The observer ``name`` (a key of :data:`OBSERVERS`) built from its configuration.

    Args:
        config: the observer's configuration (its entry's ``group``).
        dt: sample period [s].
        model: the observer's model; default :func:`observer_model` of ``config``'s armature
            and calibration.
        controller: the controller's configuration, for the observers whose model includes the
            controller (the paper's EKF: its PID gains, armature and compensation switches);
            None: the default gains, the controller's model unknown until
            :meth:`PaperEkfObserver.set_controller`.
        controller_model: the controller's model, if at hand.
        sweep: extra gains [1/s] of a bank (the momentum observer's rows 1..).

    Raises:
        ValueError: ``name`` is not an observer (the message names the choices).
    """
    entry = observer_entry(name)
    if model is None:
        model = observer_model(config.armature, config.calibration)
    return entry.factory(model, config, dt, controller, controller_model, tuple(sweep))
