"""Scripted motion of the impedance equilibrium: scenario validation, the multi-sine, the
Cartesian moves, and their effect in the closed loop."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from sensorless_impedance.core.conventions import Q_MAX, Q_MIN, Q_READY, QD_MAX
from sensorless_impedance.core.operator import ScriptedOperator, load_scenario, parse_scenario
from sensorless_impedance.core.reference import EquilibriumDriver, driver_for
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.runner import ClosedLoop
from sensorless_impedance.studies.experiment import build_settings

BASE = {
    "name": "t", "duration": 10.0, "events": [],
    "joint_trajectory": {"kind": "multisine", "amplitude": [0.3] * 7, "frequencies": [0.2, 0.3],
                         "start": 0.5, "duration": 9.0, "ramp": 1.0},
}


def _with(path, value):
    data = copy.deepcopy(BASE)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize("path, value, message", [
    (("joint_trajectory", "kind"), "chirp", "joint_trajectory.kind: unknown kind 'chirp'"),
    (("joint_trajectory", "amplitude"), [0.3] * 6,
     "joint_trajectory.amplitude: must be a list of 7"),
    (("joint_trajectory", "amplitude"), [0.3, 1.2, 0.3, 0.3, 0.3, 0.3, 0.3],
     "joint 2 would reach"),
    (("joint_trajectory", "frequencies"), [3.0], "above 0.5 x its velocity limit"),
    (("joint_trajectory", "frequencies"), [], "must be a non-empty list"),
    (("joint_trajectory", "ramp"), 6.0, "joint_trajectory.ramp: must be in [0, duration / 2"),
    (("joint_trajectory", "duration"), 20.0, "past the scenario's duration"),
    (("joint_trajectory", "speed"), 1.0, "joint_trajectory.speed: unknown field 'speed'"),
    (("equilibrium_moves",), [{"translation": [0, 0, -0.01], "start": 1.0, "duration": 1.0}],
     "equilibrium_moves: cannot be combined with joint_trajectory"),
])
def test_bad_reference_gives_a_clear_error(path, value, message):
    with pytest.raises(ValueError) as err:
        parse_scenario(_with(path, value), source="s.yaml")
    assert "s.yaml" in str(err.value) and message in str(err.value)


@pytest.mark.parametrize("moves, message", [
    ([{"translation": [0, 0, -0.01], "start": 1.0}],
     "equilibrium_moves[0]: missing field 'duration'"),
    ([{"translation": [0, 0, -0.5], "start": 1.0, "duration": 1.0}], "more than the 0.3 m"),
    ([{"translation": [0, 0, -0.01], "start": 1.0, "duration": 2.0},
      {"translation": [0, 0, 0.0], "start": 2.0, "duration": 1.0}], "before the previous one ends"),
    ([{"translation": [0, 0, -0.01], "start": 1.0, "duration": 0.0}], "duration: must be > 0"),
])
def test_bad_moves_give_a_clear_error(moves, message):
    data = {"name": "t", "duration": 10.0, "events": [], "equilibrium_moves": moves}
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_scenario(data, source="s.yaml")


def test_file_errors_carry_the_line(tmp_path):
    data = _with(("joint_trajectory", "kind"), "chirp")
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ValueError, match=r"bad\.yaml:\d+: joint_trajectory\.kind"):
        load_scenario(str(path))


def test_excitation_scenario_stays_within_limits_and_is_smooth():
    sc = load_scenario("excitation")
    traj = sc.joint_trajectory
    t = np.arange(0.0, sc.duration, 1e-3)
    q = np.array([traj(ti) for ti in t])
    assert np.allclose(q[0], Q_READY) and np.allclose(q[-1], Q_READY)
    assert np.all(q >= Q_MIN + 0.1 - 1e-9) and np.all(q <= Q_MAX - 0.1 + 1e-9)
    qd = np.gradient(q, 1e-3, axis=0)
    assert np.all(np.abs(qd) <= 0.5 * QD_MAX + 1e-6)
    assert np.all(np.abs(qd).max(axis=0) <= traj.velocity_bound() + 1e-6)
    assert np.all(q.max(axis=0) - q.min(axis=0) > 0.3)  # every joint is excited
    assert np.abs(np.diff(qd, axis=0)).max() < 1e-2  # no steps in velocity (C1)


def test_moves_profile():
    sc = load_scenario("table_contact")
    moves = sc.equilibrium_moves
    assert np.allclose(moves(0.5), 0.0)
    assert np.allclose(moves(2.0), [0.0, 0.0, -0.010])
    assert np.allclose(moves(5.0), [0.0, 0.0, -0.020])
    assert np.allclose(moves(11.5), 0.0)


def test_joint_trajectory_moves_the_robot_without_contact():
    sc = load_scenario("excitation")
    model = RobotModel()
    driver = driver_for(sc, model)
    loop = ClosedLoop(build_settings(scenario=sc, wrench_source="none"),
                      ScriptedOperator(sc).wrench, np.array(sc.initial_configuration),
                      reference=driver)
    log = loop.run(3000)
    p0 = model.forward_kinematics(Q_READY)[0]
    p_ref = model.forward_kinematics(sc.joint_trajectory(2.999))[0]
    p = model.forward_kinematics(log.q_true[-1])[0]
    # The TCP follows the moving equilibrium (lagging through the impedance dynamics) ...
    assert np.linalg.norm(p_ref - p0) > 0.1
    assert np.linalg.norm(p - p_ref) < 0.3 * np.linalg.norm(p_ref - p0)
    assert np.abs(log.q_true[-1] - Q_READY).max() > 0.1
    assert np.abs(log.truth_tau).max() < 1e-9  # ... in free motion


def test_driver_refuses_both_references():
    sc = load_scenario("excitation")
    with pytest.raises(ValueError, match="cannot be combined"):
        EquilibriumDriver(RobotModel(), sc.joint_trajectory,
                          load_scenario("table_contact").equilibrium_moves)
    assert driver_for(load_scenario("push_hold"), RobotModel()) is None
