"""Faults in the ROS graph: every bad input reaching a node gets a defined answer (docs/faults.md).
Each test runs in lockstep on one executor, with small test nodes standing in for the plant, the
controller or the observer where the fault is theirs to make."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from rosgraph_utils import FaultyController, Probe, params_of, spin_until, stacked
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sensorless_impedance.core.controller import ImpedanceController
from sensorless_impedance.core.conventions import (
    DT,
    JOINT_NAMES,
    Q_READY,
    TAU_MAX,
    TAU_RATE_MAX,
    Topics,
)
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.safety import (
    is_spd,
)
from sensorless_impedance.nodes import qos
from sensorless_impedance.nodes.bringup import make_graph, sim_time
from sensorless_impedance.nodes.ekf_observer import ObserverNode
from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode
from sensorless_impedance.nodes.panda_sim import PandaSim
from sensorless_impedance.nodes.runtime import set_stamp

NS = int(round(DT * 1e9))

STREAM = qos.LOCKSTEP_STREAM
DEFAULT_PID = tuple(np.array(getattr(make_config("controller"), n)) for n in ("kp", "kd", "ki"))


def test_bad_commands_are_held_or_saturated_and_never_applied(ros_context, executor, nodes):
    n = 200
    nan7, big = [math.nan] * 7, [1000.0, -1000.0, 0, 0, 50.0, 0, 0]

    def commands(k):
        return {10: nan7, 11: [0.0] * 6, 12: [math.inf] + [0.0] * 6, 13: [0.0] * 8}.get(
            k, big if 50 <= k < 150 else [0.0] * 7)

    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario="none", duration=n * DT, lockstep_observers=[""]))
    applied = []
    step = sim.plant.step

    def recording_step(tau, h):
        step(tau, h)
        applied.append(sim.plant.tau_applied.copy())

    sim.plant.step = recording_step
    # The saturated commands spin joint 5 past its velocity limit within ~50 ms: the limit
    # reflex (its own test below) would brake and ignore the commands this test is about.
    sim.joint_limits.check = lambda q, qd: None
    fake = FaultyController(ros_context, commands)
    nodes.add(sim, fake)
    assert spin_until(executor, lambda: sim.loop.done, timeout_s=60.0), f"stuck at {sim.loop.k}"
    applied = np.array(applied)
    assert len(applied) == n and np.all(np.isfinite(applied))
    assert sim.loop.rejected_commands == 4 and "wrong length" in sim.loop.last_command_fault
    for k in (10, 11, 12, 13):  # refused: the previous torque is held
        np.testing.assert_array_equal(applied[k], applied[k - 1])
    assert np.all(np.abs(applied) <= TAU_MAX + 1e-12)
    assert np.all(np.abs(np.diff(applied, axis=0)) <= TAU_RATE_MAX * DT + 1e-9)
    np.testing.assert_allclose(np.abs(applied[140, [0, 1, 4]]), [87.0, 87.0, 12.0])
    assert sim.plant.n_torque_limited > 0 and sim.plant.n_rate_limited > 0
    assert all(np.all(np.isfinite(np.concatenate(js))) for js in fake.js)


class FakePlant(Node):
    """Publishes /clock and /joint_states as the test says."""

    def __init__(self, context):
        super().__init__("fake_plant", context=context)
        self.pub_js = self.create_publisher(JointState, Topics.JOINT_STATES, STREAM)
        self.pub_clock = self.create_publisher(ClockMsg, Topics.CLOCK, STREAM)
        self.commands = []
        self.create_subscription(Float64MultiArray, Topics.EFFORT_COMMAND,
                                 lambda m: self.commands.append(np.array(m.data)), STREAM)

    def clock(self, k):
        msg = ClockMsg()
        set_stamp(msg.clock, k * NS)
        self.pub_clock.publish(msg)

    def joint_state(self, k, q, qd, effort=None, names=JOINT_NAMES):
        msg = JointState()
        set_stamp(msg.header.stamp, k * NS)
        msg.name = list(names)
        msg.position = [float(v) for v in q]
        msg.velocity = [float(v) for v in qd]
        msg.effort = [float(v) for v in (np.zeros(len(q)) if effort is None else effort)]
        self.pub_js.publish(msg)


def test_bad_joint_states_are_refused_and_reordered_names_mapped(ros_context, executor, nodes):
    controller = ImpedanceControllerNode(context=ros_context,
                                         parameter_overrides=params_of(wrench_topic=""))
    observer = ObserverNode("momentum_observer", context=ros_context)
    plant = FakePlant(ros_context)
    nodes.add(controller, observer, plant)
    assert spin_until(executor, lambda: plant.pub_js.get_subscription_count() >= 2,
                      timeout_s=10.0)
    q0, qd0 = Q_READY.copy(), np.zeros(7)
    q1 = Q_READY + 0.01 * np.arange(1, 8)
    qd1 = 0.05 * np.arange(1, 8)
    nan = q1.copy()
    nan[3] = math.nan
    perm = [6, 2, 0, 4, 1, 5, 3]
    plant.joint_state(0, q0, qd0)
    plant.joint_state(1, nan, qd1)                                        # not finite
    plant.joint_state(1, q1[:6], qd1, np.zeros(7))                        # wrong length
    plant.joint_state(1, q1, qd1, names=JOINT_NAMES[:6] + ("joint_x",))   # wrong names
    plant.joint_state(1, q1, qd1, names=())                               # no names
    plant.pub_js.publish(b"\x00\x01\x00\x00\x40\x42\x0f")                  # truncated CDR
    plant.joint_state(1, q1[perm], qd1[perm], names=[JOINT_NAMES[i] for i in perm])  # mapped
    plant.joint_state(0, q0, qd0)                                         # stamp backwards
    expected = {"finite": 1, "length": 1, "names": 2, "stamp": 1, "malformed": 1}
    assert spin_until(executor, lambda: dict(controller.gate.rejected) == expected
                      and dict(observer.pipeline.gate.rejected) == expected
                      and len(plant.commands) == 2, timeout_s=10.0), \
        (controller.gate.rejected, observer.pipeline.gate.rejected)
    assert controller.pipeline.cycles == 2 and observer.cycles == 2
    # The reordered sample gives the command of the same state in URDF order.
    core = ImpedanceController(RobotModel(), make_config("controller"), DT)
    core.reset(q0)
    core.step(q0, qd0, np.zeros(6))
    np.testing.assert_array_equal(plant.commands[1], core.step(q1, qd1, np.zeros(6)))


def test_stale_joint_states_stop_the_commands_with_a_reason(ros_context, executor, nodes):
    controller = ImpedanceControllerNode(context=ros_context, parameter_overrides=sim_time()
                                         + params_of(wrench_topic=""))
    plant = FakePlant(ros_context)
    nodes.add(controller, plant)
    assert spin_until(executor, lambda: plant.pub_js.get_subscription_count() >= 1,
                      timeout_s=10.0)
    for k in range(100):  # joint states stop at sample 30; the clock goes on
        plant.clock(k)
        if k < 30:
            plant.joint_state(k, Q_READY, np.zeros(7))
            assert spin_until(executor, lambda k=k: len(plant.commands) == k + 1, timeout_s=10.0)
        else:
            executor.spin_once(timeout_sec=0.001)
    assert spin_until(executor, lambda: bool(controller.stop_reason), timeout_s=10.0)
    assert "no valid joint state" in controller.stop_reason
    assert len(plant.commands) == 30
    plant.joint_state(100, Q_READY, np.zeros(7))  # back, after a gap: refused as such
    assert spin_until(executor, lambda: controller.gate.rejected["gap"] == 1, timeout_s=10.0)
    assert "gap of 71 ms" in controller.gate.last_reason and len(plant.commands) == 30
    plant.joint_state(101, Q_READY, np.zeros(7))  # commanding again
    assert spin_until(executor, lambda: len(plant.commands) == 31, timeout_s=10.0)
    assert controller.stop_reason == ""


class FakeObserver(Node):
    """Publishes, for each joint state k, the wrench ``wrench(k)`` stamped k."""

    def __init__(self, context, wrench):
        super().__init__("fake_observer", context=context)
        self.wrench = wrench
        self._pub = self.create_publisher(WrenchStamped, "/fake_observer/wrench", STREAM)
        self.create_subscription(JointState, Topics.JOINT_STATES, self._on_js, STREAM)

    def _on_js(self, msg):
        h = self.wrench(int(round((msg.header.stamp.sec * 1e9 + msg.header.stamp.nanosec) / NS)))
        out = WrenchStamped()
        out.header.stamp = msg.header.stamp
        f, m = out.wrench.force, out.wrench.torque
        f.x, f.y, f.z, m.x, m.y, m.z = (float(v) for v in h)
        self._pub.publish(out)


def test_invalid_wrench_estimate_holds_position_and_ramps_back(ros_context, executor, nodes):
    n = 1500
    push = np.array([0.0, 0.0, -20.0, 0.0, 0.0, 0.0])

    def wrench(k):
        return np.full(6, math.nan) if 500 <= k < 900 else push

    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario="none", duration=n * DT, lockstep_observers=[""]))
    controller = ImpedanceControllerNode(context=ros_context, parameter_overrides=sim_time()
                                         + params_of(wrench_topic="/fake_observer/wrench"))
    fake = FakeObserver(ros_context, wrench)
    cmds = []
    controller.create_subscription(Float64MultiArray, Topics.EFFORT_COMMAND,
                                   lambda m: cmds.append(np.array(m.data)), STREAM)
    poses = []
    controller.create_subscription(PoseStamped, Topics.CURRENT_POSE,
                                   lambda m: poses.append(m.pose.position.z), STREAM)
    nodes.add(sim, controller, fake)
    assert spin_until(executor, lambda: sim.loop.done and len(cmds) == n and len(poses) == n,
                      timeout_s=60.0), sim.loop.k
    gate = controller.pipeline.wrench_gate
    assert gate.fallbacks == 1 and not gate.fallback and gate.reason == ""
    z = np.array(poses)
    k_z = make_config("controller").stiffness[2]
    z0 = z[:5].mean()
    # Compliant (yields F/K once the impedance, 14 rad/s critically damped, has settled), stiff
    # hold while the estimate is invalid, compliant again.
    assert z[400:500].mean() - z0 == pytest.approx(-20.0 / k_z, rel=0.05)
    assert abs(z[850:900].mean() - z0) <= 0.1 * 20.0 / k_z
    assert z[1300:1500].mean() - z0 == pytest.approx(-20.0 / k_z, rel=0.05)
    step = np.abs(np.diff(np.array(cmds), axis=0)).max(axis=1)
    # Back to compliance (from sample 901, ramped over 0.1 s) without a jump in the command.
    assert step[895:1100].max() <= 2.0 * step[400:500].max() + 0.05, step[895:1100].max()


def test_diverged_ekf_is_reset_reported_and_recovers(ros_context, executor, nodes):
    """A corrupted filter (tau_ext 200 Nm off) is flagged by the NIS test, reset, reported on
    /ekf_observer/health, and tracks again; a corrupted covariance is repaired, never used."""
    from diagnostic_msgs.msg import DiagnosticStatus

    graph = make_graph(context=ros_context, momentum=False,
                       overrides={"panda_sim": {"scenario": "none", "duration": 1.5}})
    sim, controller, ekf = graph
    probe = Probe(ros_context)
    statuses = []
    probe.create_subscription(DiagnosticStatus, Topics.health("ekf_observer"), statuses.append,
                              qos.LOW_RATE)
    nodes.add(*graph, probe)
    assert spin_until(executor, lambda: ekf.cycles >= 300, timeout_s=60.0)
    ekf.pipeline.observer.filter.x[21:] += 200.0  # the fault: a diverged tau_ext
    k_fault = ekf.cycles
    assert spin_until(executor, lambda: ekf.pipeline.health.divergences >= 1, timeout_s=30.0)
    assert ekf.cycles - k_fault <= ekf.pipeline.health.window + 1
    ekf.pipeline.observer.filter.P[0, 1] += 1.0  # the fault: a covariance that is not symmetric
    assert spin_until(executor, lambda: ekf.pipeline.health.repairs >= 1, timeout_s=30.0)
    assert is_spd(ekf.pipeline.observer.filter.P)
    assert spin_until(executor, lambda: sim.loop.done and len(statuses) >= 2, timeout_s=60.0)
    assert statuses[0].level == DiagnosticStatus.WARN and "divergence" in statuses[0].message
    assert any("repaired" in s.message for s in statuses)
    assert spin_until(executor, lambda: probe.complete(sim.loop.k), timeout_s=10.0)
    _, est = stacked(probe.est_tau["ekf_observer"])
    _, truth = stacked(probe.truth_tau)
    assert np.all(np.isfinite(est))
    assert np.abs(est[-200:] - truth[-200:]).max() < 1.0  # tracking again


def test_bringup_refuses_sim_time_nodes_without_clock(ros_context):
    """Realtime bringup with ``publish_clock`` false: a node on use_sim_time would get no time
    (its stale-joint-state check would never fire), so the graph is refused, naming it; with
    every node on the wall clock it is built."""
    plant = {"mode": "realtime", "scenario": "none", "autostart": False, "publish_clock": False}
    with pytest.raises(ValueError, match="impedance_controller run on use_sim_time"):
        make_graph(context=ros_context, momentum=False, overrides={
            "panda_sim": plant, "impedance_controller": {"mode": "realtime", "use_sim_time": True},
            "ekf_observer": {"mode": "realtime"}})
    graph = make_graph(context=ros_context, momentum=False, overrides={
        "panda_sim": plant, "impedance_controller": {"mode": "realtime"},
        "ekf_observer": {"mode": "realtime"}})
    try:
        assert [n.get_name() for n in graph] == ["panda_sim", "impedance_controller",
                                                 "ekf_observer"]
    finally:
        for node in graph:
            node.destroy_node()


# --------------------------------------------------------------------------------------------
# Start-up: a bad parameter or file ends the process with code 2 and a message naming it
# --------------------------------------------------------------------------------------------

BAD_FILES = {
    "out_of_range": ("impedance_controller", "impedance_controller", "k_pc: 100.0",
                     "k_pc out of range"),
    "wrong_type": ("impedance_controller", "impedance_controller", 'k_pc: "fast"', "'k_pc'"),
    "wrong_length": ("impedance_controller", "impedance_controller", "stiffness: [1.0, 2.0]",
                     "stiffness: expected 6 values"),
    "not_positive_definite": ("ekf_observer", "ekf_observer",
                              "measurement_noise_position: [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]",
                              "measurement_noise_position[0]: 0.0 is below the minimum"),
    "does_not_parse": ("impedance_controller", "impedance_controller", "k_pc: [1.0\n  x: : :",
                       "near line 3"),
    "clock_off_in_lockstep": ("panda_sim", "panda_sim", "publish_clock: false",
                              "publish_clock: false is refused in lockstep mode"),
    "unstable_pid": ("impedance_controller", "impedance_controller",
                     "kd: [60.0, 26.0, 30.0, 47.0, 230.0, 370.0, 1500.0]",
                     "joint PID of joint 7 (panda_joint7): kp 22000, kd 1500, ki 6000"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_params_file_exits_non_zero_naming_the_parameter(case, ros_domain, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script, node, line, message = BAD_FILES[case]
    exe = Path(sys.executable).parent / script
    if not exe.is_file():
        pytest.skip(f"{exe} is not installed")
    path = tmp_path / "bad.yaml"
    path.write_text(f"{node}:\n  ros__parameters:\n    {line}\n")
    out = subprocess.run([str(exe), "--ros-args", "--params-file", str(path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_bad_scenario_field_exits_non_zero_naming_the_line(ros_domain, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / "panda_sim"
    if not exe.is_file():
        pytest.skip(f"{exe} is not installed")
    path = tmp_path / "scenario.yaml"
    path.write_text("name: bad\nduration: 1.0\nspeed: 3\n")
    out = subprocess.run([str(exe), "--ros-args", "-p", f"scenario:={path}"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert f"{path}:3: speed: unknown key" in out.stderr, out.stderr


def _pose_msg(p, R):
    from sensorless_impedance.core.rotations import quaternion_xyzw_from_matrix

    msg = PoseStamped()
    msg.header.frame_id = "panda_link0"
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in quaternion_xyzw_from_matrix(R))
    return msg


@pytest.mark.parametrize("policy", ["refuse", "approach"])
def test_far_equilibrium_is_refused_or_approached_at_bounded_speed(policy, ros_context,
                                                                   executor, nodes):
    n = 1500
    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario="none", duration=n * DT, lockstep_observers=[""]))
    controller = ImpedanceControllerNode(context=ros_context, parameter_overrides=sim_time()
                                         + params_of(wrench_topic="", equilibrium_policy=policy,
                                                   equilibrium_speed=0.1))
    poses = []
    controller.create_subscription(PoseStamped, Topics.CURRENT_POSE,
                                   lambda m: poses.append(m.pose.position.z), STREAM)
    pub = controller.create_publisher(PoseStamped, Topics.EQUILIBRIUM_POSE, qos.LOW_RATE)
    nodes.add(sim, controller)
    assert spin_until(executor, lambda: sim.loop.k >= 100, timeout_s=30.0)
    imp = controller.controller.impedance
    p0, R0 = imp.p_d.copy(), imp.R_d.copy()
    degenerate = _pose_msg(p0, R0)
    degenerate.pose.orientation.w = degenerate.pose.orientation.x = 0.0
    degenerate.pose.orientation.y = degenerate.pose.orientation.z = 0.0
    pub.publish(degenerate)
    faults = controller.pipeline.faults
    assert spin_until(executor, lambda: faults.counts["equilibrium_refused"] == 1,
                      timeout_s=10.0)
    assert "not a unit quaternion" in controller.pipeline.faults.last["equilibrium_refused"]
    pub.publish(_pose_msg(p0 + [0.0, 0.0, 0.05], R0))  # 5 cm up: within the step
    assert spin_until(executor, lambda: imp.p_d[2] > p0[2] + 0.049, timeout_s=10.0)
    p1 = imp.p_d.copy()
    moves = []
    set_equilibrium = controller.controller.set_equilibrium
    controller.controller.set_equilibrium = lambda p, R: (moves.append(p.copy()),
                                                          set_equilibrium(p, R))
    k = len(poses)
    pub.publish(_pose_msg(p1 - [0.0, 0.0, 0.15], R0))  # 15 cm down: beyond the 0.1 m step
    assert spin_until(executor, lambda: sim.loop.done, timeout_s=60.0)
    if policy == "refuse":
        assert faults.counts["equilibrium_refused"] == 2
        assert "0.15 m" in faults.last["equilibrium_refused"]
        np.testing.assert_array_equal(controller.controller.impedance.p_d, p1)
    else:
        assert controller.pipeline.faults.counts["equilibrium_refused"] == 1
        # The equilibrium descends at 0.1 m/s (0.1 mm per sample) and the TCP follows it.
        z_d = np.array([p[2] for p in moves])
        np.testing.assert_allclose(np.diff(z_d), -0.1 * DT, rtol=1e-9)
        assert z_d[-1] < p1[2] - 0.1 and len(z_d) >= len(poses) - k - 2
        assert np.mean(poses[-50:]) == pytest.approx(z_d[-1], abs=0.025)  # lags ~D/K x speed


def test_estimated_force_above_the_limit_stops_yielding(ros_context, executor, nodes):
    n = 2000
    push = np.array([0.0, 0.0, -400.0, 0.0, 0.0, 0.0])  # ramped in over 0.8 s from sample 100
    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario="none", duration=n * DT, lockstep_observers=[""]))
    controller = ImpedanceControllerNode(context=ros_context, parameter_overrides=sim_time()
                                         + params_of(wrench_topic="/fake_observer/wrench"))
    fake = FakeObserver(ros_context, lambda k: push * min(1.0, max(0.0, (k - 100) / 800)))
    poses = []
    controller.create_subscription(PoseStamped, Topics.CURRENT_POSE,
                                   lambda m: poses.append(m.pose.position.z), STREAM)
    nodes.add(sim, controller, fake)
    assert spin_until(executor, lambda: sim.loop.done and len(poses) == n, timeout_s=60.0)
    limited = controller.pipeline.faults.counts["wrench_force_limited"]
    assert limited == pytest.approx(n - 400, abs=3)
    assert "above the limit 150 N" in controller.pipeline.wrench_limit_reason
    k_z = make_config("controller").stiffness[2]
    z = np.array(poses)
    # The compliant frame yields 150 N / K, not 400 N / K (the limit is crossed at sample 400).
    assert z[1400:].mean() - z[:100].mean() == pytest.approx(-150.0 / k_z, rel=0.05)


def test_unstable_pid_gains_are_refused_at_run_time_naming_the_joint(ros_context, executor,
                                                                     nodes):
    from rclpy.parameter_client import AsyncParameterClient

    controller = ImpedanceControllerNode(context=ros_context,
                                         parameter_overrides=params_of(wrench_topic=""))
    probe = Node("pid_probe", context=ros_context)
    nodes.add(controller, probe)
    client = AsyncParameterClient(probe, "impedance_controller")
    assert spin_until(executor, client.services_are_ready, timeout_s=10.0)
    kp, kd, ki = (g.tolist() for g in DEFAULT_PID)
    unstable = [  # (values, the joint and gains named, when it fails)
        # The paper's joint 7 damping on the hand: stable on time, not one sample late.
        ({"kd": kd[:6] + [1500.0]}, "joint 7 (panda_joint7): kp 22000, kd 1500, ki 6000",
         "1 sample late"),
        # ki above kp kd on joint 1: one change of two gains.
        ({"kp": [10.0] + kp[1:], "ki": [1000.0] + ki[1:]},
         "joint 1 (panda_joint1): kp 10, kd 40, ki 1000", "on time"),
    ]
    for values, named, when in unstable:
        future = client.set_parameters_atomically(
            [Parameter(k, value=v) for k, v in values.items()])
        assert spin_until(executor, future.done, timeout_s=10.0)
        result = future.result().result
        assert not result.successful, values
        assert (f"joint PID of {named} make the 1000 Hz position loop unstable with its "
                f"commands {when}"
                in result.reason), result.reason
    # The old values stay, and the defaults (in force) are accepted.
    for name, value in zip(("kp", "kd", "ki"), (kp, kd, ki), strict=True):
        assert list(controller.get_parameter(name).value) == value
        assert list(getattr(controller.params.active.core, name)) == value
    future = client.set_parameters([Parameter("kd", value=kd[:6] + [300.0])])
    assert spin_until(executor, future.done, timeout_s=10.0)
    assert future.result().results[0].successful


def _publish_joint_state(node, pub, q, k=1):
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 0, int(k * 1e6)
    msg.name = list(JOINT_NAMES)
    msg.position = [float(v) for v in q]
    msg.velocity = [0.0] * 7
    msg.effort = [0.0] * 7
    pub.publish(msg)


def test_a_gain_change_without_margin_is_refused_by_the_node(ros_context, executor, nodes):
    """With the arm's configuration known (one joint state), kd 900 1/s on every joint passes each
    joint's own check but leaves the whole loop without its delay margin there: refused with the
    margin; the old value stays, and a change with margin is accepted."""
    from rclpy.parameter_client import AsyncParameterClient

    controller = ImpedanceControllerNode(context=ros_context,
                                         parameter_overrides=params_of(wrench_topic=""))
    probe = Node("margin_probe", context=ros_context)
    nodes.add(controller, probe)
    pub = probe.create_publisher(JointState, Topics.JOINT_STATES, STREAM)
    client = AsyncParameterClient(probe, "impedance_controller")
    assert spin_until(executor, client.services_are_ready, timeout_s=10.0)
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout_s=10.0)
    _publish_joint_state(probe, pub, Q_READY)
    assert spin_until(executor, lambda: controller.pipeline.q_now is not None, timeout_s=10.0)
    kd = [float(v) for v in DEFAULT_PID[1]]
    future = client.set_parameters([Parameter("kd", value=[900.0] * 7)])
    assert spin_until(executor, future.done, timeout_s=30.0)
    result = future.result().results[0]
    assert not result.successful
    assert re.search(r"delay margin [01] sample\(s\) \(required 2\)", result.reason), result.reason
    assert list(controller.get_parameter("kd").value) == kd
    future = client.set_parameters([Parameter("kd", value=kd[:6] + [300.0])])
    assert spin_until(executor, future.done, timeout_s=30.0)
    assert future.result().results[0].successful


def test_the_controller_node_reports_reduced_compliance(ros_context, executor, nodes):
    """A joint state near a singularity: the controller says compliance is reduced, in its log
    and on /impedance_controller/status (WARN with the smallest singular value); at the ready pose
    it is full (OK) again."""
    from diagnostic_msgs.msg import DiagnosticStatus

    from sensorless_impedance.core.stability import WorkspaceSampler

    sampler = WorkspaceSampler()
    rng = np.random.default_rng(3)
    while True:
        q = sampler.low + (sampler.high - sampler.low) * rng.random(7)
        if 0.002 < sampler.sigma(q) < 0.02 and not sampler.self_collision(q):
            break
    controller = ImpedanceControllerNode(context=ros_context,
                                         parameter_overrides=params_of(wrench_topic=""))
    probe = Node("status_probe", context=ros_context)
    nodes.add(controller, probe)
    statuses = []
    probe.create_subscription(DiagnosticStatus, Topics.CONTROLLER_STATUS, statuses.append,
                              qos.LOW_RATE)
    pub = probe.create_publisher(JointState, Topics.JOINT_STATES, STREAM)
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout_s=10.0)
    _publish_joint_state(probe, pub, q, k=1)
    assert spin_until(executor, lambda: statuses, timeout_s=10.0)
    s = statuses[-1]
    assert s.level == DiagnosticStatus.WARN and controller.pipeline.compliance_reduced
    assert "compliance reduced near a singularity" in s.message
    sigma = float(next(kv.value for kv in s.values if kv.key == "sigma_min"))
    assert sigma == pytest.approx(sampler.sigma(q), rel=1e-4)  # printed to 6 digits
    controller.controller.reset(Q_READY)  # the arm elsewhere: its reference restarts there
    controller.pipeline.restart()
    _publish_joint_state(probe, pub, Q_READY, k=2)
    assert spin_until(executor, lambda: statuses[-1].level == DiagnosticStatus.OK,
                      timeout_s=10.0)
    assert not controller.pipeline.compliance_reduced and statuses[-1].message == "full compliance"


class LimitPusher(Node):
    """A joint PD controller (the plant compensates gravity) answering joint state k with
    ``torque(k, q, qd)``; it keeps joint state ``pause_at`` unanswered (the lockstep plant waits)
    until :meth:`release`."""

    KP = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 20.0])  # [Nm/rad]
    KD = np.array([50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 2.0])  # [Nm s/rad]

    def __init__(self, context, torque, pause_at=None):
        super().__init__("limit_pusher", context=context)
        self.torque, self.pause_at = torque, pause_at
        self.k = 0
        self.paused = None
        self._pub = self.create_publisher(Float64MultiArray, Topics.EFFORT_COMMAND, STREAM)
        self.create_subscription(JointState, Topics.JOINT_STATES, self._on_js, STREAM)

    @staticmethod
    def pd(target, q, qd):
        return LimitPusher.KP * (target - q) - LimitPusher.KD * qd

    def _on_js(self, msg):
        sample = (self.k, np.array(msg.position), np.array(msg.velocity))
        self.k += 1
        if sample[0] == self.pause_at:
            self.paused = sample
            return
        self._answer(*sample)

    def _answer(self, k, q, qd):
        out = Float64MultiArray()
        out.data = [float(v) for v in self.torque(k, q, qd)]
        self._pub.publish(out)

    def release(self):
        sample, self.paused = self.paused, None
        self._answer(*sample)


@pytest.mark.parametrize("limit", ["position", "velocity"])
def test_joint_limit_reflex_brakes_reports_and_needs_recovery(limit, ros_context, executor,
                                                              nodes, tmp_path):
    """Joint 7 driven into its position limit (at 0.5 rad/s) or past its velocity limit (a
    1.5 Nm step): the plant raises the reflex, brakes and ignores the commands that go on
    pushing, reports it on /panda_sim/status, and after ~/error_recovery follows the commands
    again (here: back to the start)."""
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from sensorless_impedance.core.conventions import Q_MAX, QD_MAX

    n, pause_at = 1500, 1000
    q0 = Q_READY.copy()
    if limit == "position":
        q0[6] = 2.6  # [rad], 0.3 rad from the limit
    scenario = tmp_path / "limit.yaml"
    scenario.write_text(f"name: limit\nduration: {n * DT}\nevents: []\n"
                        f"initial_configuration: {q0.tolist()}\n")
    recovered = [False]

    def torque(k, q, qd):
        target = q0.copy()
        if recovered[0]:
            return LimitPusher.pd(target, q, qd)  # back to the start
        if limit == "position":
            target[6] = min(q0[6] + 0.5 * k * DT, Q_MAX[6] + 0.3)
            return LimitPusher.pd(target, q, qd)
        tau = LimitPusher.pd(target, q, qd)
        tau[6] = 1.5  # [Nm]: joint 7 (0.0067 kg m^2) passes 2.61 rad/s within ~15 ms
        return tau

    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario=str(scenario), lockstep_observers=[""], gravity_compensation=True,
        autostart=False))
    pusher = LimitPusher(ros_context, torque, pause_at=pause_at)
    probe = Node("reflex_probe", context=ros_context)
    status = []
    probe.create_subscription(String, "/panda_sim/status", lambda m: status.append(m.data),
                              qos.STATUS)
    recovery = probe.create_client(Trigger, "/panda_sim/error_recovery")
    states, step = [], sim.plant.step

    def recording_step(tau, h):
        step(tau, h)
        states.append((sim.plant.q.copy(), sim.plant.qd.copy(), sim.loop.reflex is not None))

    sim.plant.step = recording_step
    nodes.add(sim, pusher, probe)
    # /panda_sim/status keeps only its last message: start once the probe has the first.
    assert spin_until(executor, lambda: status == ["ok"] and sim._connected(), timeout_s=10.0)
    sim.start()
    assert spin_until(executor, lambda: pusher.paused is not None, timeout_s=60.0), sim.loop.k
    assert spin_until(executor, lambda: len(status) == 2, timeout_s=10.0), status
    reflex = sim.loop.reflex
    name = "joint_position_limits_violation" if limit == "position" \
        else "joint_velocity_violation"
    assert status == ["ok", reflex] and reflex.startswith(f"{name}: joint 7 at ")
    assert "braking, commands ignored until ~/error_recovery" in reflex
    q = np.array([s[0] for s in states])
    qd = np.array([s[1] for s in states])
    braking = np.array([s[2] for s in states])
    k_reflex = int(np.argmax(braking))  # the first step taken with the brake
    assert not braking[:k_reflex].any() and braking[k_reflex:].all()
    assert sim.loop.ignored_commands == pause_at - k_reflex  # every command since, consumed
    if limit == "position":
        assert 0.4 < k_reflex * DT < 0.8  # 0.3 rad at 0.5 rad/s, plus the PD's lag
        assert q[:, 6].max() - Q_MAX[6] < 2e-3  # [rad]: nothing moves further past the limit
    else:
        assert k_reflex < 30 and np.abs(q[:, 6] - q0[6]).max() < 0.1
        assert np.abs(qd[k_reflex - 1, 6]) > QD_MAX[6]
    # Held: still at the brake's position, at rest, while the pusher keeps pushing.
    q_hold = q[k_reflex - 1]
    assert np.abs(q[k_reflex + 200:] - q_hold).max() < 0.01  # [rad]
    assert np.abs(qd[-100:]).max() < 1e-3  # [rad/s]

    future = recovery.call_async(Trigger.Request())
    assert spin_until(executor, future.done, timeout_s=10.0)
    assert future.result().success and name in future.result().message
    assert sim.loop.reflex is None
    recovered[0] = True
    pusher.release()
    assert spin_until(executor, lambda: sim.loop.done and status[-1] == "ok", timeout_s=60.0)
    assert len(status) == 3 and sim.loop.reflex is None
    q = np.array([s[0] for s in states])
    np.testing.assert_allclose(q[-1], q0, atol=0.01)  # followed the commands back in
    assert np.all(q[:, 6] <= Q_MAX[6] + 2e-3)


def _wrench_msg(h, frame="panda_link0"):
    msg = WrenchStamped()
    msg.header.frame_id = frame
    f, m = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z, m.x, m.y, m.z = (float(v) for v in h)
    return msg


def test_apply_wrench_beyond_the_bounds_is_refused_and_the_previous_wrench_stays(
        ros_context, executor, nodes):
    """A wrench at the bounds (300 N, 30 Nm) is applied; then the peer's [2.8e-313, 5e228, ..]
    N, 300.1 N and 30.1 Nm are refused with a warning naming the value, the bound and the
    parameter: the plant goes on, every step with the wrench accepted before."""
    n = 100
    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario="none", duration=n * DT, lockstep_observers=[""], gravity_compensation=True,
        autostart=False))
    accepted = np.array([180.0, 240.0, 0.0, 0.0, 18.0, 24.0])
    refused = [np.array([2.8e-313, 5.0e228, 0.0, 0.0, 0.0, 0.0]),
               np.array([0.0, 0.0, 300.1, 0.0, 0.0, 0.0]),
               np.array([0.0, 0.0, 0.0, 0.0, 0.0, 30.1])]
    warnings, applied, step = [], [], sim.plant.step
    sim.get_logger().warning = warnings.append
    sim.plant.step = lambda tau, h: (applied.append(h.copy()), step(tau, h))
    sim.joint_limits.check = lambda q, qd: None  # 300 N on an unheld arm: not this test's fault
    controller = FaultyController(ros_context, lambda k: [0.0] * 7)
    probe = Node("wrench_probe", context=ros_context)
    pub = probe.create_publisher(WrenchStamped, Topics.APPLY_WRENCH, 10)
    nodes.add(sim, controller, probe)
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout_s=10.0)
    pub.publish(_wrench_msg(accepted))
    assert spin_until(executor, lambda: sim.loop.applied_from is not None, timeout_s=10.0)
    for h in refused:
        pub.publish(_wrench_msg(h))
    assert spin_until(executor, lambda: sim.loop.refused_wrenches == 3, timeout_s=10.0)
    assert sim.loop.last_wrench_refusal == "torque 30.1 Nm is above max_applied_torque 30 Nm"
    assert warnings and warnings[0].startswith("apply_wrench [2.8e-313, 5e+228, ")
    assert "force 5e+228 N is above max_applied_force 300 N" in warnings[0]
    assert "the previous wrench stays" in warnings[0]
    sim.start()
    assert spin_until(executor, lambda: sim.loop.done, timeout_s=60.0), f"stuck at {sim.loop.k}"
    np.testing.assert_array_equal(applied, np.tile(accepted, (n, 1)))
    assert sim.loop.applied_from == 0.0 and sim.loop.reflex is None


def test_panda_sim_refuses_a_scenario_beyond_the_wrench_bound(ros_context, tmp_path):
    path = tmp_path / "strong.yaml"
    path.write_text("name: strong\nduration: 2.0\nevents:\n  - kind: twist\n"
                    "    vector: [0.0, 0.0, 31.0]\n    start: 0.5\n    duration: 1.0\n"
                    "    ramp: 0.2\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:5: events[0].vector: torque 31 Nm "
                                                   "is above max_applied_torque 30 Nm")):
        PandaSim(context=ros_context, parameter_overrides=params_of(scenario=str(path)))
    raised = PandaSim(context=ros_context, parameter_overrides=params_of(  # the bound decides
        scenario=str(path), max_applied_torque=31.0, autostart=False))
    raised.destroy_node()


@pytest.mark.parametrize("bounded", [True, False])
def test_wrench_step_is_followed_at_a_bounded_rate(bounded, ros_context, executor, nodes):
    """A 400 N step of the estimate after a person's push: with the rate bound (default) the
    impedance law gets it at 5 N a sample and the TCP yields the force limit's 150 N / K and no
    further; without it (rates 0) the law gets the whole step in one sample. The push before it,
    noise included, reaches the impedance law unchanged, bit for bit."""
    n, k_step = 1600, 1000
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, [0.5] * 3 + [0.05] * 3, size=(n, 6))  # [N, Nm], estimator-like

    def wrench(k):
        s = min(1.0, max(0.0, (k - 100) / 300))  # 25 N push, 0.3 s raised-cosine onset
        push = np.array([0.0, 0.0, -25.0, 0.0, 0.0, 0.0]) * 0.5 * (1.0 - np.cos(np.pi * s))
        step = np.array([0.0, 0.0, -400.0, 0.0, 0.0, 0.0]) * (k >= k_step)
        return push + step + noise[k]

    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario="none", duration=n * DT, lockstep_observers=[""]))
    off = {} if bounded else {"max_wrench_force_rate": 0.0, "max_wrench_torque_rate": 0.0}
    controller = ImpedanceControllerNode(context=ros_context, parameter_overrides=sim_time()
                                         + params_of(wrench_topic="/fake_observer/wrench", **off))
    fake = FakeObserver(ros_context, wrench)
    used, z = [], []  # the wrench the impedance law got, the TCP height
    core_step = controller.controller.step
    controller.controller.step = lambda q, qd, h: (used.append(h.copy()), core_step(q, qd, h))[1]
    controller.create_subscription(PoseStamped, Topics.CURRENT_POSE,
                                   lambda m: z.append(m.pose.position.z), STREAM)
    nodes.add(sim, controller, fake)
    assert spin_until(executor, lambda: sim.loop.done and len(z) == n, timeout_s=60.0), sim.loop.k
    used, z = np.array(used), np.array(z)
    # The push (k <= k_step uses the estimate of k - 1 < k_step): unchanged.
    np.testing.assert_array_equal(used[1:k_step + 1], [wrench(k) for k in range(k_step)])
    rate = controller.pipeline.wrench_rate_limiter
    k_z = make_config("controller").stiffness[2]
    yielded = z[k_step - 100:k_step].mean() - z[k_step:].min()  # [m] from the 25 N push on
    if bounded:
        assert rate.episodes == 1 and rate.limited_samples < 40  # 125 N more at 5 N a sample
        assert "5000 N/s" in rate.reason
        assert np.abs(np.diff(used[:, :3], axis=0)).max() <= 5.0 + 1e-9  # [N] per sample
        assert yielded == pytest.approx((150.0 - 25.0) / k_z, rel=0.1)  # to the limit: no jump
    else:
        assert rate.limited_samples == 0
        assert np.abs(np.diff(used[:, 2])).max() > 100.0  # [N] in one sample


