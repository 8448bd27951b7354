"""Calibration by least squares on synthetic free-motion data from a known, mismatched robot."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from sensorless_impedance.core.calibration import load_calibration
from sensorless_impedance.core.conventions import FRICTION_P1, Q_READY
from sensorless_impedance.core.identification import (
    FitData,
    calibrate,
    gaz_shape,
    link_feasibility,
    nominal_parameters,
    prepare,
)
from sensorless_impedance.core.reference import MultiSine
from sensorless_impedance.core.robot_model import RobotModel, friction_torque

DT = 1e-3
SCALES = (1.1, 0.9, 1.1, 0.9, 1.1, 0.9, 1.1)
ARMATURE = np.array([0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05])


def _true_robot():
    """The nominal Panda with link parameters scaled, a 0.5 kg payload at the TCP, armature."""
    model = RobotModel().model
    for j, s in enumerate(SCALES, start=1):
        model.inertias[j] = pin.Inertia.FromDynamicParameters(
            s * model.inertias[j].toDynamicParameters())
    tcp = model.frames[model.getFrameId("panda_hand_tcp")]
    model.inertias[7] = model.inertias[7] + pin.Inertia(0.5, tcp.placement.translation,
                                                        np.zeros((3, 3)))
    model.armature = ARMATURE.copy()
    return model


@pytest.fixture(scope="module")
def recording():
    """24 s of a smooth multi-sine, torques from inverse dynamics, seeded noise on q and qd."""
    traj = MultiSine(tuple(Q_READY), (0.4, 0.35, 0.4, 0.4, 0.5, 0.4, 0.5), (0.13, 0.23, 0.37),
                     0.0, 24.0, 1.0)
    t = np.arange(0.0, 24.0, DT)
    q = np.array([traj(ti) for ti in t])
    qd = np.gradient(q, DT, axis=0)
    qdd = np.gradient(qd, DT, axis=0)
    model = _true_robot()
    data = model.createData()
    tau = np.array([pin.rnea(model, data, q[k], qd[k], qdd[k]) for k in range(len(t))])
    tau += 1.5 * friction_torque(qd)
    # The bag's effort is the torque over the period BEFORE each sample.
    effort = np.vstack([tau[:1], 0.5 * (tau[:-1] + tau[1:])])
    rng = np.random.default_rng(3)
    q_meas = q + 1e-4 * rng.standard_normal(q.shape)
    qd_meas = qd + 1e-3 * rng.standard_normal(qd.shape)
    return prepare(t, q_meas, qd_meas, effort, decimate=20)


def test_prepare_splits_into_blocks_and_differentiates(recording):
    d = recording
    assert set(np.unique(d.block)) == {"train", "val", "test"}
    assert 0.55 < np.mean(d.block == "train") < 0.7  # 3 of 5 blocks, the last one partial
    assert d.qdd.shape == d.q.shape and np.all(np.isfinite(d.qdd))
    with pytest.raises(ValueError, match="too short"):
        prepare(np.arange(0, 0.5, DT), np.zeros((500, 7)), np.zeros((500, 7)), np.zeros((500, 7)))


@pytest.fixture(scope="module")
def results(recording):
    return {level: calibrate(recording, level=level) for level in ("payload", "inertial")}


@pytest.mark.parametrize("level", ["payload", "inertial"])
def test_calibration_halves_held_out_error_of_joints_2_and_4(results, level):
    result = results[level]
    before, after = result.rmse_before, result.rmse_after
    assert before[1] > 0.5 and before[3] > 0.5  # the mismatch is large on the gravity joints
    assert after[1] <= 0.5 * before[1] and after[3] <= 0.5 * before[3], (before, after)
    assert np.mean(after) < 0.25 * np.mean(before)
    # Friction x1.5 is found on the Gaz joints (p1 scaled, shape kept).
    for j, f in enumerate(result.calibration.friction):
        if f.model == "gaz" and j in (1, 3):
            assert abs(f.params["p1"] / FRICTION_P1[j] - 1.5) < 0.25, f.params
    if level == "payload":
        assert abs(result.calibration.payload.mass - 0.5) < 0.15
    else:
        assert link_feasibility(np.concatenate([
            pin.Inertia(l.mass, np.array(l.com), l.inertia_matrix()).toDynamicParameters()
            for l in result.calibration.links])) == []
        assert np.all(result.calibration.armature >= 0.0)


def test_saved_file_predicts_like_the_fit(recording, results, tmp_path):
    from sensorless_impedance.core.calibration import save_calibration

    result = results["inertial"]
    # The richer model wins where the plant differs in every link.
    assert np.mean(results["inertial"].rmse_after) < np.mean(results["payload"].rmse_after)
    path = save_calibration(result.calibration, tmp_path / "cal.yaml")
    model = RobotModel(calibration=load_calibration(path))
    test = recording.subset(recording.block == "test")
    data = model.model.createData()
    pred = np.array([pin.rnea(model.model, data, test.q[k], test.qd[k], test.qdd[k])
                     + model.friction(test.qd[k]) for k in range(len(test.t))])
    # RNEA of the calibrated Pinocchio model includes its armature (Pinocchio 3 rnea does not):
    pred += model.model.armature * test.qdd if not _rnea_has_armature() else 0.0
    rmse = np.sqrt(np.mean((pred - test.tau) ** 2, axis=0))
    assert np.allclose(rmse, result.rmse_after, rtol=1e-3, atol=1e-4)


def _rnea_has_armature() -> bool:
    model = RobotModel(armature=1.0).model
    data = model.createData()
    q = Q_READY
    return bool(abs(pin.rnea(model, data, q, np.zeros(7), np.ones(7))[0]
                    - pin.rnea(RobotModel().model, RobotModel().model.createData(), q, np.zeros(7),
                               np.ones(7))[0]) > 0.5)


def test_gaz_shape_and_feasibility_detection():
    qd = np.linspace(-1, 1, 11)
    assert np.allclose(gaz_shape(qd, 5.0, 0.0)[5], 0.0)
    assert np.all(np.diff(gaz_shape(qd, 5.0, 0.03)) > 0.0)
    pi = nominal_parameters(RobotModel().model)
    assert link_feasibility(pi) == []
    bad = pi.copy()
    bad[10] = -1.0  # link 2's mass
    assert "panda_joint2: mass" in link_feasibility(bad)[0]
    bad = pi.copy()
    bad[4 + 20] *= 10.0  # link 3's Ixx far beyond Iyy + Izz
    assert any("panda_joint3" in p for p in link_feasibility(bad))


def test_forced_friction_choice_is_validated(recording):
    with pytest.raises(ValueError, match="friction: expected 7"):
        calibrate(recording, level="friction", friction=("gaz",) * 6)
    with pytest.raises(ValueError, match="level"):
        calibrate(recording, level="everything")
    small = FitData(*(getattr(recording, f)[:30] for f in ("t", "q", "qd", "qdd", "tau", "block")))
    with pytest.raises(ValueError, match="too few"):
        calibrate(small, level="friction")
