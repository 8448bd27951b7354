"""The plant's mismatch knobs and ground truth with contact and viewer perturbations, and the
interaction metrics of a table-contact run."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sensorless_impedance.core.conventions import Q_READY
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.plant import PandaPlant, body_mass_scale
from sensorless_impedance.core.robot_model import RobotModel

DT = 1e-3


def _hold_torque(model, q, qd, q0, kp=800.0, kd=40.0):
    return model.gravity(q) + kp * (q0 - q) - kd * qd


def test_truth_wrench_at_rest_on_the_table_is_the_table_pushing_up():
    """The robot presses 10 N down onto a table touching its fingertips; the truth wrench is the
    table on the robot: fz = +10 N (up), and truth tau_ext = J^T h."""
    model = RobotModel()
    probe = PandaPlant(make_config("plant"))
    probe.reset(Q_READY)
    top = probe.lowest_point_z()
    plant = PandaPlant(make_config("plant", {"surface": True, "surface_height": top,
                                             "noise_position": 0.0, "noise_velocity": 0.0}))
    plant.reset(Q_READY)
    push = np.array([0.0, 0.0, -10.0, 0.0, 0.0, 0.0])  # the robot pushes down with 10 N
    for _ in range(1500):
        q, qd = plant.q.copy(), plant.qd.copy()
        J = model.jacobian(q)
        plant.step(_hold_torque(model, q, qd, Q_READY) - J.T @ -push, np.zeros(6))
    h = plant.truth_wrench
    assert plant.data.ncon > 0
    assert 9.0 < h[2] < 11.0, h  # up, about the pushing force
    assert np.abs(h[:2]).max() < 1.0
    J = model.jacobian(plant.q)
    assert np.allclose(plant.truth_tau_ext, J.T @ h, atol=0.05)


def test_without_contact_truth_is_the_operator_wrench():
    model = RobotModel()
    plant = PandaPlant(make_config("plant"))
    plant.reset(Q_READY)
    h = np.array([5.0, -3.0, 2.0, 0.5, 0.0, -0.2])
    plant.step(model.gravity(Q_READY), h)
    assert np.allclose(plant.truth_wrench, h)
    assert np.allclose(plant.truth_tau_ext, model.jacobian(Q_READY).T @ h, atol=1e-6)


def test_per_link_mass_scales_match_a_scaled_pinocchio_model():
    scales = (1.1, 0.9, 1.1, 0.9, 1.1, 0.9, 1.2)
    config = make_config("plant", {"link_mass_scales": scales, "link_mass_scale": 1.0})
    assert body_mass_scale(config, "panda_link3") == pytest.approx(1.1)
    assert body_mass_scale(config, "panda_hand") == pytest.approx(1.2)
    assert body_mass_scale(config, "panda_link0") == 1.0
    plant = PandaPlant(config)
    q = Q_READY + 0.2
    plant.reset(q)
    M = np.zeros((7, 7))
    mujoco.mj_fullM(plant.model, plant.data, M)
    import pinocchio as pin

    model = RobotModel()
    for j, s in enumerate(scales, start=1):
        model.model.inertias[j] = pin.Inertia.FromDynamicParameters(
            s * model.model.inertias[j].toDynamicParameters())
    model.data = model.model.createData()
    assert np.allclose(M, model.mass_matrix(q), atol=1e-6)
    assert np.allclose(plant.data.qfrc_bias, model.gravity(q), atol=1e-6)


def test_viewer_perturbation_reaches_the_ground_truth():
    """A force MuJoCo's viewer applies (xfrc_applied at a body's centre of mass) is in the truth."""
    model = RobotModel()
    plant = PandaPlant(make_config("plant"))
    plant.reset(Q_READY)
    body = plant.model.body("panda_link5").id
    plant.data.xfrc_applied[body] = [0.0, 8.0, 0.0, 0.0, 0.0, 0.5]
    plant.step(model.gravity(Q_READY), np.zeros(6))
    expected = np.zeros(7)
    mujoco.mj_applyFT(plant.model, plant.data, np.array([0.0, 8.0, 0.0]), np.array([0.0, 0.0, 0.5]),
                      plant.data.xipos[body], body, expected)
    assert np.abs(plant.truth_tau_ext).max() > 0.5
    assert np.allclose(plant.truth_tau_ext, expected)
    assert np.allclose(plant.truth_wrench[:3], [0.0, 8.0, 0.0])


@pytest.fixture(scope="module")
def contact_run(tmp_path_factory):
    from sensorless_impedance.studies.experiment import run_experiment

    out = tmp_path_factory.mktemp("contact")
    return run_experiment("table_contact", out_dir=out, progress=False)


def test_table_contact_holds_k_times_commanded_penetration(contact_run):
    m = contact_run["interaction"]
    assert m["commanded_penetration_mm"] == pytest.approx(10.0, abs=0.2)
    assert m["expected_force_n"] == pytest.approx(20.0, abs=0.5)
    assert m["achieved_force_n"] == pytest.approx(m["expected_force_n"], rel=0.1)
    assert m["contact_s"] > 5.0
    for prefix in ("ekf_observer", "ekf_commanded_torque_observer", "momentum_observer"):
        o = m["observers"][prefix]
        assert abs(o["fz_error_mean_n"]) < 1.0, (prefix, o)
        assert o["wrench_rmse"]["fz"] < 2.0
