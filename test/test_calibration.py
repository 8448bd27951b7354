"""The calibration file: round trip, clear errors for bad files, and what it does to the model."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import yaml

from sensorless_impedance.core.calibration import (
    Calibration,
    JointFriction,
    LinkInertial,
    Payload,
    check_inertial,
    inertial_problems,
    load_calibration,
    nominal_calibration,
    save_calibration,
)
from sensorless_impedance.core.conventions import JOINT_NAMES, Q_READY
from sensorless_impedance.core.robot_model import RobotModel, friction_torque


def _example() -> Calibration:
    cal = nominal_calibration(1.5)
    friction = list(cal.friction)
    friction[3] = JointFriction("coulomb_viscous", {"coulomb": 0.9, "viscous": 0.2,
                                                     "smoothing": 0.02})
    model = RobotModel().model
    links = []
    for j in range(1, 8):
        I = model.inertias[j]
        M = I.inertia
        links.append(LinkInertial(1.05 * I.mass, tuple(I.lever),
                                  (M[0, 0], M[0, 1], M[1, 1], M[0, 2], M[1, 2], M[2, 2])))
    return Calibration(tuple(friction), np.linspace(-0.3, 0.3, 7), np.full(7, 0.1),
                       Payload(0.5, (0.0, 0.0, 0.05)), tuple(links), {"note": "test"})


def test_round_trip(tmp_path):
    cal = _example()
    path = save_calibration(cal, tmp_path / "cal.yaml")
    back = load_calibration(path)
    assert back.to_dict() == cal.to_dict()
    assert back.friction[3].model == "coulomb_viscous"
    assert back.payload == cal.payload


def _write(tmp_path, data) -> str:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return str(path)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="other"), "format: must be 'sensorless_impedance_calibration'"),
    (lambda d: d.update(version=2), "version: unsupported version 2"),
    (lambda d: d.update(joints=list(reversed(JOINT_NAMES))), "joints: must be"),
    (lambda d: d["friction"]["panda_joint3"].update(p2=-1.0),
     "friction.panda_joint3.p2: must be > 0"),
    (lambda d: d["friction"]["panda_joint3"].update(model="magic"),
     "friction.panda_joint3: needs 'model'"),
    (lambda d: d["friction"].pop("panda_joint5"), "friction: missing key 'panda_joint5'"),
    (lambda d: d.update(offset=[0.0] * 6), "offset: must be a list of 7 finite numbers"),
    (lambda d: d.update(armature=[-0.1] * 7), "armature: every value must be >= 0"),
    (lambda d: d.update(extra=1), "unknown key 'extra'"),
    (lambda d: d["payload"].update(com=[3.0, 0.0, 0.0]), "payload.com: is 3.000 m from the flange"),
    (lambda d: d["links"]["panda_joint2"].update(inertia=[0.01, 0.0, 0.01, 0.0, 0.0, 0.05]),
     "links.panda_joint2: not physically consistent: principal moments"),
    (lambda d: d["links"]["panda_joint2"].update(mass=-1.0),
     "links.panda_joint2: not physically consistent: mass"),
])
def test_bad_file_gives_a_clear_error(tmp_path, edit, message):
    data = _example().to_dict()
    edit(data)
    path = _write(tmp_path, data)
    with pytest.raises(ValueError) as err:
        load_calibration(path)
    assert path in str(err.value) and message in str(err.value)


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_calibration(tmp_path / "none.yaml")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_calibration(_write(tmp_path, "format: [unclosed\n"))


def test_physical_consistency_checks():
    assert inertial_problems(1.0, np.diag([0.1, 0.1, 0.1])) == []
    assert "not positive" in inertial_problems(0.0, np.eye(3) * 0.1)[0]
    assert "positive-definite" in inertial_problems(1.0, np.diag([0.1, -0.1, 0.1]))[0]
    assert "triangle" in inertial_problems(1.0, np.diag([0.01, 0.01, 0.05]))[0]
    with pytest.raises(ValueError, match="link 3: not physically consistent"):
        check_inertial(1.0, np.diag([0.01, 0.01, 0.05]), "link 3")


def test_nominal_calibration_leaves_the_model_unchanged():
    rng = np.random.default_rng(0)
    nominal, cal = RobotModel(), RobotModel(calibration=nominal_calibration())
    for _ in range(3):
        q, qd = Q_READY + rng.uniform(-0.3, 0.3, 7), rng.uniform(-1, 1, 7)
        assert np.allclose(cal.mass_matrix(q), nominal.mass_matrix(q))
        assert np.allclose(cal.nonlinear_effects(q, qd), nominal.nonlinear_effects(q, qd))
        assert np.allclose(cal.friction(qd), friction_torque(qd))


def test_calibration_applies_friction_offset_armature_and_payload():
    cal = _example()
    model = RobotModel(calibration=cal)
    qd = np.linspace(-0.5, 0.5, 7)
    expected = np.array([f.torque(v) for f, v in zip(cal.friction, qd, strict=True)]) + cal.offset
    assert np.allclose(model.friction(qd), expected)
    h = 1e-6
    numeric = (model.friction(qd + h) - model.friction(qd - h)) / (2 * h)
    assert np.allclose(model.friction_jacobian_diag(qd), numeric, atol=1e-6)
    assert np.allclose(model.model.armature, 0.1)
    # Payload: the extra gravity torque of a point mass m at p(q) is J_p^T (m 9.81 e_z).
    links_only = RobotModel(calibration=Calibration(cal.friction, cal.offset, cal.armature, None,
                                                    cal.links))
    q = Q_READY + 0.1
    frame = links_only.model.getFrameId("panda_link8")
    pin.framesForwardKinematics(links_only.model, links_only.data, q)
    oMf = links_only.data.oMf[frame]
    J = pin.computeFrameJacobian(links_only.model, links_only.data, q, frame,
                                 pin.LOCAL_WORLD_ALIGNED)
    r = oMf.rotation @ np.array(cal.payload.com)  # com offset from the flange, base axes
    J_point = J[:3] - pin.skew(r) @ J[3:]
    extra = J_point.T @ np.array([0.0, 0.0, 0.5 * 9.81])
    assert np.allclose(model.gravity(q) - links_only.gravity(q), extra, atol=1e-9)


def test_paper_ekf_correction_is_the_compensation_error():
    from sensorless_impedance.core.observers import CompensationResidual, observer_model
    from sensorless_impedance.core.params import make_config

    ctrl = RobotModel()
    config = make_config("controller")
    qd = np.linspace(-0.4, 0.4, 7)
    # Nominal calibration: no correction.
    same = CompensationResidual(ctrl, observer_model(0.0, nominal_calibration()), config)
    assert np.allclose(same(Q_READY, qd), 0.0)
    # Calibrated friction 1.5 x nominal: the controller under-compensates by 0.5 tau_f.
    more = CompensationResidual(ctrl, observer_model(0.0, nominal_calibration(1.5)), config)
    assert np.allclose(more(Q_READY, qd), -0.5 * friction_torque(qd))
    # A payload: the controller misses its gravity torque.
    cal = nominal_calibration()
    heavy = Calibration(cal.friction, cal.offset, None, Payload(0.5, (0.0, 0.0, 0.1)))
    d = CompensationResidual(ctrl, observer_model(0.0, heavy), config)(Q_READY, np.zeros(7))
    assert np.allclose(d, ctrl.gravity(Q_READY) - RobotModel(calibration=heavy).gravity(Q_READY))
    assert abs(d[1]) > 0.1


def test_runner_observers_load_the_calibration_file(tmp_path):
    from sensorless_impedance.core.runner import ClosedLoop
    from sensorless_impedance.studies.experiment import build_settings

    path = save_calibration(nominal_calibration(1.5), tmp_path / "cal.yaml")
    loop = ClosedLoop(build_settings(calibration=str(path)), lambda t: np.zeros(6), Q_READY)
    qd = np.full(7, 0.3)
    for model in (loop.ekf.model, loop.ekf_commanded.model, loop.mo_model):
        assert np.allclose(model.friction(qd), 1.5 * friction_torque(qd))
    assert loop.ekf_correction is not None
    assert np.allclose(loop.model.friction(qd), friction_torque(qd))  # the controller's is nominal
    with pytest.raises(FileNotFoundError, match="calibration file"):
        ClosedLoop(build_settings(calibration=str(tmp_path / "missing.yaml")),
                   lambda t: np.zeros(6), Q_READY)
