"""The commanded-torque EKF: analytic Jacobian against finite differences, filter behaviour on
the plant, diagnostics, and its slot in the closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.calibration import JointFriction, nominal_calibration
from sensorless_impedance.core.conventions import Q_READY
from sensorless_impedance.core.ekf_commanded import NX, PREFIX, CommandedTorqueEKF
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.runner import ClosedLoop, RunSettings

DT = 1e-3


def _numeric_jacobian(ekf, x, u, eps=1e-6):
    F = np.zeros((NX, NX))
    for i in range(NX):
        d = np.zeros(NX)
        d[i] = eps
        F[:, i] = ((ekf.transition(x + d, u, False)[0] - ekf.transition(x - d, u, False)[0])
                   / (2 * eps))
    return F


def _calibrated_model():
    cal = nominal_calibration(1.3)
    friction = list(cal.friction)
    friction[2] = JointFriction("coulomb_viscous",
                                {"coulomb": 0.7, "viscous": 0.3, "smoothing": 0.05})
    return RobotModel(calibration=type(cal)(tuple(friction), np.full(7, 0.2), np.full(7, 0.05)))


@pytest.mark.parametrize("model_factory", [lambda: RobotModel(), lambda: RobotModel(armature=0.1),
                                           _calibrated_model],
                         ids=["nominal", "armature", "calibrated"])
def test_jacobian_matches_finite_differences(model_factory):
    rng = np.random.default_rng(7)
    ekf = CommandedTorqueEKF(model_factory(), make_config("ekf_commanded"), DT)
    for _ in range(5):
        q = Q_READY + rng.uniform(-0.5, 0.5, 7)
        x = np.concatenate([rng.uniform(-1.0, 1.0, 7), q, rng.normal(0.0, 3.0, 7)])
        u = rng.normal(0.0, 10.0, 7)
        _, F = ekf.transition(x, u)
        Fn = _numeric_jacobian(ekf, x, u)
        assert np.abs(F - Fn).max() < 1e-6 * max(1.0, np.abs(F).max())
        # The chain q+ = q + dt qd+ and the random walk of tau_ext are in F.
        assert np.allclose(F[14:, 14:], np.eye(7)) and np.allclose(F[14:, :14], 0.0)


def test_transition_is_semi_implicit_euler_of_the_dynamics():
    model = RobotModel()
    ekf = CommandedTorqueEKF(model, make_config("ekf_commanded"), DT)
    rng = np.random.default_rng(1)
    qd, q, tau_ext, u = (rng.normal(0, 0.3, 7), Q_READY.copy(), rng.normal(0, 1, 7),
                         rng.normal(0, 5, 7))
    xn, _ = ekf.transition(np.concatenate([qd, q, tau_ext]), u)
    B = model.mass_matrix(q)
    qdd = np.linalg.solve(B, u - model.nonlinear_effects(q, qd) - model.friction(qd) + tau_ext)
    assert np.allclose(xn[:7], qd + DT * qdd, atol=1e-10)
    assert np.allclose(xn[7:14], q + DT * xn[:7], atol=1e-12)
    assert np.array_equal(xn[14:], tau_ext)


def _push_run(seconds, wrench, **settings):
    loop = ClosedLoop(RunSettings(wrench_source="none", **settings),
                      lambda t: wrench if t > 0.2 else np.zeros(6), Q_READY)
    return loop, loop.run(int(seconds / DT))


def test_recovers_a_constant_external_torque_on_the_plant():
    wrench = np.array([0.0, 0.0, -15.0, 0.0, 0.0, 0.0])
    loop, log = _push_run(1.2, wrench)
    est = log.estimates[PREFIX][0]
    tail = slice(-300, None)
    err = np.abs(est[tail].mean(axis=0) - log.truth_tau[tail].mean(axis=0))
    assert np.abs(log.truth_tau[tail]).max() > 3.0  # a real push
    assert err.max() < 0.1, err
    # Diagnostics (filterpy-style) have the documented shapes; P stays symmetric PD.
    ekf = loop.ekf_commanded
    assert ekf.x.shape == (21,) and ekf.P.shape == (21, 21) and ekf.K.shape == (21, 14)
    assert ekf.y.shape == (14,) and ekf.S.shape == (14, 14) and np.isfinite(ekf.nis)
    assert np.allclose(ekf.P, ekf.P.T) and np.linalg.eigvalsh(ekf.P).min() > 0.0
    assert ekf.x_prior.shape == (21,) and ekf.P_prior.shape == (21, 21)


def test_estimate_closes_the_loop_when_selected():
    wrench = np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    loop = ClosedLoop(RunSettings(wrench_source="ekf_commanded_torque"),
                      lambda t: wrench if t > 0.1 else np.zeros(6), Q_READY)
    p0 = loop.model.forward_kinematics(Q_READY)[0]
    log = loop.run(1500)
    assert PREFIX in log.estimates and log.estimates[PREFIX][1] is not None
    # The robot yields along +x by about F/K = 5 mm.
    dx = loop.model.forward_kinematics(log.q_true[-1])[0][0] - p0[0]
    assert 0.003 < dx < 0.007, dx
    assert np.allclose(loop.h_est, log.estimates[PREFIX][1][-1])


def test_disabled_observer_is_not_logged_and_cannot_close_the_loop():
    loop = ClosedLoop(RunSettings(commanded_torque_ekf=False), lambda t: np.zeros(6), Q_READY)
    assert PREFIX not in loop.prefixes
    with pytest.raises(ValueError, match="ekf_commanded_torque"):
        RunSettings(wrench_source="ekf_commanded_torque", commanded_torque_ekf=False)
