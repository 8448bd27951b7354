"""What every observer needs besides its filter: its model (with an optional calibration) and,
for the paper's EKF, the controller's compensation error under a calibrated model.

Observer names (the ``observer`` choice of the nodes, the CLI and the runner) and their topic
prefixes are :data:`.conventions.OBSERVER_PREFIX`.

The paper's EKF assumes that the controller's compensation ``C qd + g + tau_f`` is exact, so the
closed loop is ``B qdd = tau_PID + tau_ext``. When the model is wrong that is not so: the robot
obeys ``B qdd = tau_PID + d(q, qd) + tau_ext`` with ``d`` the controller's compensation minus
the true one, and the filter's estimate is ``d + tau_ext``. With a calibration, ``d`` is known as
the controller's compensation minus the calibrated model's (:class:`CompensationResidual`), and
the estimate is corrected at its output, ``tau_ext = estimate - d(q, qd)``; the filter itself is
unchanged (its B is the calibrated one).
"""

from __future__ import annotations

import numpy as np

from .calibration import Calibration, resolve_calibration
from .params import ControllerConfig
from .robot_model import RobotModel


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
