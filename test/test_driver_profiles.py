"""A robot driver's shapes, without a graph: joint lists mapped by name (core/joint_map.py), the
joint-state decoding of the nodes (nodes/driver_interface.py), a driver's restart seen by the
gate, and the driver profiles of config/ (every key a declared parameter with a valid value,
the values the nodes share equal, the gravity handled once)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from sensorless_impedance.core.config_file import NODE_ONLY_PARAMS, node_specs
from sensorless_impedance.core.conventions import JOINT_NAMES, Q_READY, Topics
from sensorless_impedance.core.joint_map import (
    DRIVER_SPECS,
    STANDIN_JOINT_STATE_NAMES,
    CommandedTorque,
    CommandOrder,
    JointMap,
    driver_specs,
)
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.safety import JointStateGate
from sensorless_impedance.formats import cdr

PROFILES = ("franka_ros2.yaml", "ros2_control_effort.yaml")
NS = 1_000_000  # [ns] per sample
FINGERS = ("panda_finger_joint1", "panda_finger_joint2")


# --- names and orders --------------------------------------------------------------------------
def test_joint_map_takes_the_model_joints_by_name_and_ignores_extra_ones():
    names = ("panda_finger_joint1", *reversed(JOINT_NAMES), "panda_finger_joint2")
    index = JointMap("joint states on /joint_states").indices(names)
    values = np.array([100.0, 7, 6, 5, 4, 3, 2, 1, 200.0])  # joint i's value is i
    np.testing.assert_array_equal(values[index], np.arange(1.0, 8.0))


def test_a_missing_model_joint_is_refused_naming_it_and_the_topic():
    names = (*FINGERS, *JOINT_NAMES[:3], *JOINT_NAMES[4:])
    with pytest.raises(ValueError) as e:
        JointMap("joint states on /franka/joint_states").indices(names)
    assert "panda_joint4" in str(e.value) and "/franka/joint_states" in str(e.value)
    assert "panda_joint3" not in str(e.value).split("among")[0]  # only the missing one named


def test_command_order_writes_the_command_in_the_controllers_joint_order():
    joints = ("panda_joint3", "panda_joint1", "panda_joint2", "panda_finger_joint1",
              "panda_joint7", "panda_joint6", "panda_joint5", "panda_joint4")
    order = CommandOrder(joints)
    tau = np.arange(1.0, 8.0)  # joint i: i Nm
    cmd = order.to_command(tau).copy()
    np.testing.assert_array_equal(cmd, [3, 1, 2, 0, 7, 6, 5, 4])  # the finger: 0 Nm
    np.testing.assert_array_equal(order.from_command(cmd), tau)
    assert CommandOrder(JOINT_NAMES).to_command(tau) is tau  # the URDF order: no copy
    with pytest.raises(ValueError, match="panda_joint5"):
        CommandOrder(JOINT_NAMES[:4] + JOINT_NAMES[5:])
    with pytest.raises(ValueError, match="more than once"):
        CommandOrder((*JOINT_NAMES, "panda_joint2"))
    with pytest.raises(ValueError, match="expected 8"):
        order.from_command(np.zeros(7))


def test_the_commanded_torque_adds_gravity_only_where_the_robot_adds_it():
    model = RobotModel()
    q, tau = np.array(Q_READY), np.linspace(-1.0, 1.0, 7)
    g = model.gravity(q)
    assert np.abs(g).max() > 1.0  # a gravity torque worth telling apart [Nm]
    franka, plain = CommandedTorque(model, True), CommandedTorque(model, False)
    assert not franka.received
    for c in (franka, plain):
        c.command(tau)
    np.testing.assert_allclose(franka.applied(q), tau + g)
    np.testing.assert_allclose(plain.applied(q), tau)


# --- the nodes' decoding of a driver's joint states -------------------------------------------
def _driver_state(names, stamp_ns=NS, effort=True, frame=""):
    n = len(names)
    # arm joint i (any prefix, "..._joint<i>") at Q_READY[i - 1]; the fingers at 0.04 m
    q = np.array([0.04 if "finger" in j else Q_READY[int(j[-1]) - 1] for j in names])
    qd = 0.01 * np.arange(n)
    tau = np.arange(n, dtype=float) if effort else None
    return cdr.JointStateEncoder(names, frame).encode(stamp_ns, q, qd, tau)


@pytest.fixture
def decoder():
    from sensorless_impedance.nodes.driver_interface import MappedJointStateDecoder

    return MappedJointStateDecoder


def test_a_driver_joint_state_in_interface_order_is_read_in_urdf_order(decoder):
    names = STANDIN_JOINT_STATE_NAMES
    assert names[:2] == FINGERS and tuple(names) != JOINT_NAMES
    dec = decoder(Topics.JOINT_STATES)
    gate = JointStateGate(need_effort=True)
    for k in (1, 2):  # the library's path, then the fast layout learnt from the first
        out = gate.check_message(dec, _driver_state(names, k * NS))
        assert out is not None, gate.last_reason
        q, qd, tau = out
        np.testing.assert_allclose(q, Q_READY)
        np.testing.assert_allclose(qd, 0.01 * np.arange(2, 9))
        np.testing.assert_allclose(tau, np.arange(2.0, 9.0))
    assert dec._fast.names == names  # the second came through the fast layout


def test_driver_joint_names_map_another_robots_names(decoder):
    fr3 = tuple(n.replace("panda", "fr3") for n in JOINT_NAMES)
    dec = decoder("/joint_states", fr3)
    m = dec.decode(_driver_state(("fr3_finger_joint1", *reversed(fr3))))
    np.testing.assert_allclose(m.position, Q_READY)
    assert m.names == JOINT_NAMES
    with pytest.raises(ValueError, match="fr3_joint1"):  # a Panda's names for an FR3 profile
        dec.decode(_driver_state(JOINT_NAMES, 2 * NS))


def test_a_missing_joint_or_effort_is_a_refusal_naming_the_topic_and_the_key(decoder):
    gate = JointStateGate(need_effort=True)
    dec = decoder("/franka/joint_states", need_effort=True)
    assert gate.check_message(dec, _driver_state(JOINT_NAMES[1:])) is None
    assert "panda_joint1" in gate.last_reason and "/franka/joint_states" in gate.last_reason
    assert gate.last_kind == "names"
    assert gate.check_message(dec, _driver_state(JOINT_NAMES, effort=False)) is None
    assert gate.last_kind == "no_effort" and "/franka/joint_states" in gate.last_reason
    assert "applied_torque_input" in gate.last_reason and "no effort" in gate.last_reason
    # Negative control: the same state is taken by a node that does not need the effort.
    assert JointStateGate().check_message(decoder("/franka/joint_states"),
                                          _driver_state(JOINT_NAMES, 2 * NS, effort=False))


def test_a_restarted_driver_is_a_gap_then_its_new_clock_is_followed():
    gate = JointStateGate(max_gap_samples=5)
    q, z = np.array(Q_READY), np.zeros(7)
    t0 = 10_000 * NS
    for k in range(3):
        assert gate.check(JOINT_NAMES, q, z, z, t0 + k * NS) is not None
    assert gate.check(JOINT_NAMES, q, z, z, 2 * NS) is None and gate.last_kind == "new_origin"
    assert "new clock origin" in gate.last_reason
    assert gate.check(JOINT_NAMES, q, z, z, 3 * NS) is not None and gate.after_gap
    assert gate.check(JOINT_NAMES, q, z, z, 4 * NS) is not None and not gate.after_gap
    # Negative control: a sample a little out of order is not a restart, only refused.
    assert gate.check(JOINT_NAMES, q, z, z, 2 * NS) is None and gate.last_kind == "stamp"


# --- the profiles ------------------------------------------------------------------------------
def _profile(name):
    return yaml.safe_load((config_dir() / name).read_text())


def _declared(node: str):
    if node == "franka_standin":
        from sensorless_impedance.nodes.franka_standin import SPECS

        return {s.name: s for s in SPECS}
    assert node in NODE_ONLY_PARAMS, f"{node} is no node of this package"
    return {s.name: s for s in node_specs(node) + driver_specs(node)}


@pytest.mark.parametrize("profile", PROFILES)
def test_every_key_of_a_profile_is_a_declared_parameter_with_a_valid_value(profile):
    for node, section in _profile(profile).items():
        specs = _declared(node)
        for key, value in section["ros__parameters"].items():
            if key == "use_sim_time":
                assert value is False  # a robot publishes no /clock
                continue
            assert key in specs, f"{profile}: {node}: {key} is not a parameter of {node}"
            specs[key].validate(value)


@pytest.mark.parametrize("profile", PROFILES)
def test_the_nodes_of_a_profile_agree_on_the_driver(profile):
    sections = {n: s["ros__parameters"] for n, s in _profile(profile).items()}
    ctrl = sections["impedance_controller"]
    observers = {n: s for n, s in sections.items() if n.endswith("_observer")}
    assert ctrl["wrench_topic"].startswith("/ekf_commanded_torque_observer/")
    for shared in ("mode", "driver_qos", "joint_states_topic", "driver_joint_names"):
        values = {n: s.get(shared) for n, s in {**observers, "ctrl": ctrl}.items()
                  if shared in s}
        assert len(set(map(str, values.values()))) <= 1, (shared, values)
    for node, s in observers.items():
        if "command_topic" in s:
            assert s["command_topic"] == ctrl["command_topic"], node
            assert s["command_joints"] == ctrl["command_joints"], node
            # gravity once: added by the robot or by the controller, and known to the observer
            assert s["robot_adds_gravity"] == (not ctrl["compensate_gravity"]), node
    if "franka_standin" in sections:
        standin = sections["franka_standin"]
        assert standin["command_topic"] == ctrl["command_topic"]
        assert standin["command_joints"] == ctrl["command_joints"]


def test_the_franka_profile_is_the_stand_ins_interface_and_frankas_limits():
    from sensorless_impedance.core.conventions import TAU_MAX, TAU_RATE_MAX

    sections = {n: s["ros__parameters"] for n, s in _profile("franka_ros2.yaml").items()}
    assert sections["impedance_controller"]["compensate_gravity"] is False
    assert sections["ekf_commanded_torque_observer"]["applied_torque_input"] == "effort"
    assert sections["franka_standin"]["torque_limits"] is True
    text = (config_dir() / "franka_ros2.yaml").read_text()
    # the limits the profile states are libfranka's, as the code holds them
    assert f"{TAU_MAX[0]:g} Nm on joints 1-4 and {TAU_MAX[4]:g} Nm on joints 5-7" in text
    assert f"{TAU_RATE_MAX:g} Nm/s" in text
    assert set(DRIVER_SPECS) >= {"impedance_controller", "observer", "panda_sim",
                                 "franka_standin"}
