"""The ROS 2 graph in one process: panda_sim, impedance_controller and ekf_observer (and the
momentum observer, the recorder) on one executor, in lockstep, against the ROS-free runner."""

from __future__ import annotations

import numpy as np
import pytest
import rclpy
import yaml
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rosgraph_utils import NS_PER_SAMPLE, Probe, runner_log, spin_until, stacked
from std_msgs.msg import Float64

from sensorless_impedance.analysis.report import analyze_bag
from sensorless_impedance.core import metrics
from sensorless_impedance.core.config_file import (
    NODE_ONLY_PARAMS,
    SIM_TIME_NODES,
    node_specs,
    params_file_text,
)
from sensorless_impedance.core.conventions import OBSERVER_PREFIX, Topics
from sensorless_impedance.core.operator import ScriptedOperator, load_scenario
from sensorless_impedance.core.params import CONTROLLER_SPECS, spec_defaults
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.formats.recording import config_yaml_text, write_run_bag
from sensorless_impedance.nodes.bringup import make_graph
from sensorless_impedance.nodes.ekf_observer import ObserverNode
from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode
from sensorless_impedance.nodes.panda_sim import PandaSim
from sensorless_impedance.nodes.recorder import Recorder
from sensorless_impedance.nodes.visualizer import Visualizer

SCENARIO = "push_hold"
#: The observers of the runner, each as a node.
OBSERVERS = tuple(OBSERVER_PREFIX.values())


def test_lockstep_graph_reproduces_the_runner(ros_context, executor, nodes, tmp_path):
    """The graph (with every observer of the runner as a node) gives exactly the runner's
    numbers; the EKF tracks the truth and the TCP yields F/K within 5% under the push; the
    recorder's bag holds every message published and analyses like the runner's."""
    sc = load_scenario(SCENARIO)
    n = int(round(sc.duration * 1000))
    graph = make_graph(context=ros_context, momentum=True, commanded_torque_ekf=True,
                       record=str(tmp_path / "bag"),
                       overrides={"panda_sim": {"scenario": SCENARIO}})
    sim, controller, ekf, momentum, commanded, recorder = graph
    probe = Probe(ros_context)
    nodes.add(*graph, probe)
    assert spin_until(executor, lambda: sim.loop.done, timeout_s=120.0), \
        f"stuck at sample {sim.loop.k}"
    published = {**sim.published, **controller.published, **ekf.published, **momentum.published,
                 **commanded.published}
    assert spin_until(executor, lambda: all(recorder.counts.get(t) == c
                                            for t, c in published.items()), timeout_s=10.0), \
        f"recorded {recorder.counts}, published {published}"
    recorder.close()
    assert sim.loop.k == n
    assert spin_until(executor, lambda: probe.complete(n, observers=OBSERVERS), timeout_s=10.0)

    log, settings = runner_log(SCENARIO, n)
    stamps = np.array([s for s, *_ in probe.js])
    np.testing.assert_array_equal(stamps, np.arange(n) * NS_PER_SAMPLE)
    np.testing.assert_array_equal(np.array([q for _, q, _, _ in probe.js]), log.q)
    np.testing.assert_array_equal(np.array([e for *_, e in probe.js]), log.effort)
    np.testing.assert_array_equal(np.array(probe.commands), log.command)
    for prefix in OBSERVERS:
        s, tau = stacked(probe.est_tau[prefix])
        np.testing.assert_array_equal(s, stamps)
        np.testing.assert_array_equal(tau, log.estimates[prefix][0])
        np.testing.assert_array_equal(stacked(probe.est_wrench[prefix])[1],
                                      log.estimates[prefix][1])
    s, truth = stacked(probe.truth_tau)
    np.testing.assert_array_equal(s, stamps)
    np.testing.assert_array_equal(truth, log.truth_tau)

    # The EKF tracks the ground truth (the foundation's bounds).
    _, est_w = stacked(probe.est_wrench["ekf_observer"])
    _, true_w = stacked(probe.truth_wrench)
    w_rmse = metrics.rmse(est_w, true_w)
    assert np.all(w_rmse[:3] <= 0.5) and np.all(w_rmse[3:] <= 0.1), w_rmse
    _, est_tau = stacked(probe.est_tau["ekf_observer"])
    loaded = truth.std(axis=0) > 1.0  # joints the push loads [Nm]
    assert np.all(metrics.nrmse(est_tau, truth)[loaded] <= 0.05)

    # Under the constant push the TCP yields F/K within 5%.
    hold = ScriptedOperator(sc).holds()[0]
    _, p = stacked(probe.pose)
    t = stamps * 1e-9
    before = p[(t > hold.t_start - 1.0) & (t < hold.t_start - 0.5)].mean(axis=0)
    settled = p[(t > hold.t_start + 1.0) & (t < hold.t_end)].mean(axis=0)
    expected = hold.wrench[:3] / np.asarray(settings.controller.stiffness[:3])
    assert np.linalg.norm(settled - before - expected) <= 0.05 * np.linalg.norm(expected)

    # The recorder's bag: analyze gives the runner bag's numbers.
    write_run_bag(log, tmp_path / "runner_bag", config_yaml_text(settings))
    ours = analyze_bag(tmp_path / "bag")
    theirs = analyze_bag(tmp_path / "runner_bag")
    for prefix in OBSERVERS:
        assert ours["observers"][prefix] == theirs["observers"][prefix]
    assert [h["actual"] for h in ours["holds"]] == [h["actual"] for h in theirs["holds"]]
    assert len(ours["holds"]) == 1


# --------------------------------------------------------------------------------------------
# Live parameters, external wrench, equilibrium pose
# --------------------------------------------------------------------------------------------


DEFAULTS = spec_defaults(CONTROLLER_SPECS)


def _open_loop_graph(ros_context, nodes, **sim):
    """panda_sim without an operator, the controller and the EKF, and a probe."""
    graph = make_graph(context=ros_context, momentum=False,
                       overrides={"panda_sim": {"scenario": "none", **sim}})
    probe = Probe(ros_context)
    nodes.add(*graph, probe)
    return (*graph, probe)


def _push(probe, executor, force, frame="panda_link0"):
    pub = probe.create_publisher(WrenchStamped, Topics.APPLY_WRENCH, 10)
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout_s=10.0)
    msg = WrenchStamped()
    msg.header.frame_id = frame
    msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = force
    pub.publish(msg)
    return pub


def _set(executor, client, **values):
    assert spin_until(executor, client.services_are_ready, timeout_s=10.0)
    future = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
    assert spin_until(executor, future.done, timeout_s=10.0)
    return future.result().results


def _mean_z(probe, t0, t1) -> float:
    s, p = stacked(probe.pose)
    t = s * 1e-9
    return float(p[(t >= t0) & (t < t1), 2].mean())


def test_raising_stiffness_halves_the_displacement(ros_context, executor, nodes):
    sim, controller, ekf, probe = _open_loop_graph(ros_context, nodes)
    assert spin_until(executor, lambda: probe.t >= 0.3, timeout_s=30.0)
    z0 = _mean_z(probe, 0.1, 0.3)
    _push(probe, executor, (0.0, 0.0, -20.0))
    assert spin_until(executor, lambda: probe.t >= 1.8, timeout_s=30.0)
    d1 = _mean_z(probe, 1.3, 1.8) - z0
    stiffness = list(DEFAULTS["stiffness"])
    stiffness[:3] = [2 * k for k in stiffness[:3]]
    client = AsyncParameterClient(probe, "impedance_controller")
    (result,) = _set(executor, client, stiffness=stiffness)
    assert result.successful, result.reason
    t_change = probe.t
    assert spin_until(executor, lambda: probe.t >= t_change + 1.5, timeout_s=30.0)
    d2 = _mean_z(probe, t_change + 1.0, t_change + 1.5) - z0
    assert d1 == pytest.approx(-20.0 / DEFAULTS["stiffness"][2], rel=0.05)
    assert d2 / d1 == pytest.approx(0.5, rel=0.05)
    assert list(controller.controller.config.stiffness) == stiffness


def test_invalid_parameters_are_refused_and_the_loop_goes_on(ros_context, executor, nodes):
    sim, controller, ekf, probe = _open_loop_graph(ros_context, nodes)
    log = []
    probe.create_subscription(Log, "/rosout", log.append, 100)
    assert spin_until(executor, lambda: probe.t >= 0.2, timeout_s=30.0)
    client = AsyncParameterClient(probe, "impedance_controller")
    refused = {
        "stiffness": ([3000.0] * 5, "expected 6 values"),
        "damping_ratio": ([1.0, 1.0, 1.0, 1.0, 1.0, 99.0], "above the maximum"),
        "kp": (["a"] * 7, "type"),
        "k_pc": (100.0, "k_pc"),
        "compensate_gravity": (False, "read-only"),
        "mass": ([1e-3] * 6, "unstable"),
    }
    for name, (value, reason) in refused.items():
        (result,) = _set(executor, client, **{name: value})
        assert not result.successful, name
        assert reason in result.reason, (name, result.reason)
    ekf_client = AsyncParameterClient(probe, "ekf_observer")
    (result,) = _set(executor, ekf_client, process_noise_velocity=[0.0] * 7)
    assert not result.successful and "below the minimum" in result.reason, result.reason

    # The old values are in force and the loop runs on; a valid change applies.
    k = sim.loop.k
    (result,) = _set(executor, client, k_pc=25.0)
    assert result.successful, result.reason
    assert spin_until(executor, lambda: sim.loop.k >= k + 100, timeout_s=30.0)
    cfg = controller.controller.config
    assert cfg.k_pc == 25.0
    assert tuple(cfg.stiffness) == DEFAULTS["stiffness"]
    assert tuple(cfg.mass) == DEFAULTS["mass"]
    assert tuple(controller.get_parameter("stiffness").value) == DEFAULTS["stiffness"]

    # A degenerate quaternion on the equilibrium pose is refused, with the reason logged.
    pub = probe.create_publisher(PoseStamped, Topics.EQUILIBRIUM_POSE, 10)
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout_s=10.0)
    pose = PoseStamped()
    pose.header.frame_id = "panda_link0"
    pose.pose.position.x = 0.3
    pose.pose.orientation.w = 0.0  # (0, 0, 0, 0)
    pub.publish(pose)
    assert spin_until(executor, lambda: any("not a unit quaternion" in m.msg for m in log),
                      timeout_s=10.0)
    assert controller.pipeline.faults.counts["equilibrium_refused"] == 1
    k = sim.loop.k
    assert spin_until(executor, lambda: sim.loop.k >= k + 100, timeout_s=30.0)


def test_moving_the_equilibrium_moves_the_tcp(ros_context, executor, nodes):
    sim, controller, ekf, probe = _open_loop_graph(ros_context, nodes)
    assert spin_until(executor, lambda: probe.t >= 0.2, timeout_s=30.0)
    z0 = _mean_z(probe, 0.1, 0.2)
    _, R = controller.model.forward_kinematics(probe.js[-1][1])
    from sensorless_impedance.core.rotations import quaternion_xyzw_from_matrix

    pub = probe.create_publisher(PoseStamped, Topics.EQUILIBRIUM_POSE, 10)
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout_s=10.0)
    pose = PoseStamped()
    pose.header.frame_id = "panda_link0"
    p = probe.pose[-1][1]
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = p[0], p[1], z0 + 0.02
    o = pose.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in quaternion_xyzw_from_matrix(R))
    pub.publish(pose)
    t = probe.t
    assert spin_until(executor, lambda: probe.t >= t + 1.2, timeout_s=30.0)
    assert _mean_z(probe, t + 0.9, t + 1.2) - z0 == pytest.approx(0.02, abs=0.002)


def test_pid_gain_change_keeps_the_estimate_continuous(ros_context, executor, nodes):
    graph = make_graph(context=ros_context, momentum=False,
                       overrides={"panda_sim": {"scenario": SCENARIO, "duration": 3.2}})
    sim, controller, ekf = graph
    probe = Probe(ros_context)
    nodes.add(*graph, probe)
    assert spin_until(executor, lambda: probe.t >= 2.0, timeout_s=60.0)
    kp = [1.5 * v for v in DEFAULTS["kp"]]
    (result,) = _set(executor, AsyncParameterClient(probe, "impedance_controller"), kp=kp)
    assert result.successful, result.reason
    t_change = probe.t
    assert spin_until(executor, lambda: sim.loop.done and probe.complete(sim.loop.k),
                      timeout_s=60.0)
    np.testing.assert_array_equal(ekf.gains.pid_gains[0], kp)
    # Exactly the runner's numbers with the change at the sample the controller applied it,
    # the EKF following one sample later (its first prediction over a new command).
    m = controller.config_applied_at_ns // NS_PER_SAMPLE
    log, _ = runner_log(SCENARIO, sim.loop.k, controller_changes={m: {"kp": tuple(kp)}})
    np.testing.assert_array_equal(np.array(probe.commands), log.command)
    np.testing.assert_array_equal(stacked(probe.est_tau["ekf_observer"])[1],
                                  log.estimates["ekf_observer"][0])
    s, est = stacked(probe.est_tau["ekf_observer"])
    _, truth = stacked(probe.truth_tau)
    t = s * 1e-9
    # No jump: step-to-step changes stay at the noise's scale (a reset would be ~10 Nm).
    step = np.abs(np.diff(est, axis=0))
    around = (t[1:] > t_change - 0.05) & (t[1:] < t_change + 0.3)
    assert np.all(step[around] <= 0.5), step[around].max(axis=0)
    # The model follows: not following, the error on joints 2 and 4 grows to ~4.5 Nm (the PID
    # torque changes by 0.5 Kp (q_d - q) under the push); following, it stays below 1 Nm (a
    # transient of the plant's 1000 Nm/s torque-rate limit on the command's step, unmodelled).
    after = t > t_change
    assert np.all(np.abs(est[after] - truth[after]).max(axis=0) <= 1.0)


def test_applied_wrench_shows_in_truth_and_estimate(ros_context, executor, nodes):
    sim, controller, ekf, probe = _open_loop_graph(ros_context, nodes, apply_wrench_duration=0.8)
    assert spin_until(executor, lambda: probe.t >= 0.2, timeout_s=30.0)
    _push(probe, executor, (10.0, 0.0, 0.0))
    assert spin_until(executor, lambda: sim.loop.applied_from is not None, timeout_s=10.0)
    t_on = sim.loop.applied_from
    assert spin_until(executor, lambda: probe.t >= t_on + 1.2, timeout_s=30.0)
    s, truth = stacked(probe.truth_wrench)
    t = s * 1e-9
    on = (t >= t_on + 1e-9) & (t < t_on + 0.8 - 1e-9)
    np.testing.assert_allclose(truth[on], np.tile([10.0, 0, 0, 0, 0, 0], (on.sum(), 1)))
    assert np.all(truth[t > t_on + 0.801] == 0.0)
    s, est = stacked(probe.est_wrench["ekf_observer"])
    t = s * 1e-9
    settled = (t > t_on + 0.5) & (t < t_on + 0.8)
    assert est[settled, 0].mean() == pytest.approx(10.0, rel=0.05)
    assert np.abs(est[t > t_on + 1.1, 0]).max() < 1.0


# --------------------------------------------------------------------------------------------
# Parameters file, realtime mode
# --------------------------------------------------------------------------------------------

def _all_nodes(context, tmp_path, overrides=lambda name: []):
    return [
        PandaSim(context=context, parameter_overrides=overrides("panda_sim")),
        ImpedanceControllerNode(context=context,
                                parameter_overrides=overrides("impedance_controller")),
        ObserverNode("ekf_observer", context=context,
                     parameter_overrides=overrides("ekf_observer")),
        ObserverNode("momentum_observer", context=context,
                     parameter_overrides=overrides("momentum_observer")),
        ObserverNode("ekf_commanded_torque_observer", context=context,
                     parameter_overrides=overrides("ekf_commanded_torque_observer")),
        Recorder(context=context, output=tmp_path / "bag",
                 parameter_overrides=overrides("recorder")),
        Visualizer(context=context, parameter_overrides=overrides("visualizer")),
    ]


def _check_defaults(node_objects):
    names = [n.get_name() for n in node_objects]
    assert sorted(names) == sorted(NODE_ONLY_PARAMS)
    for node in node_objects:
        for spec in node_specs(node.get_name()):
            value = node.get_parameter(spec.name).value
            value = tuple(value) if isinstance(spec.default, tuple) else value
            assert value == spec.default, (node.get_name(), spec.name)
            assert node.describe_parameter(spec.name).read_only == spec.read_only
        assert node.get_parameter("use_sim_time").value == (node.get_name() in SIM_TIME_NODES)
    controller = next(n for n in node_objects if n.get_name() == "impedance_controller")
    d = controller.describe_parameter("k_pc")
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.0, 60.0)
    assert "[1/s]" in d.description
    assert "exactly 6 values" in controller.describe_parameter("stiffness").additional_constraints


def test_params_file_holds_the_code_defaults_and_every_node_loads_it(ros_domain, tmp_path):
    path = config_dir() / "panda.yaml"
    assert path.read_text() == params_file_text(), \
        "config/panda.yaml is stale: sensorless-impedance params-file > config/panda.yaml"
    # As `--ros-args --params-file config/panda.yaml` gives it to the nodes...
    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=context,
               domain_id=ros_domain)
    try:
        created = _all_nodes(context, tmp_path / "a")
        _check_defaults(created)
        for node in created:
            node.destroy_node()
    finally:
        context.try_shutdown()
    # ... and as parameter_overrides.
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        # (Not rclpy's parameter_dict_from_yaml_file: it re-reads each value from its Python
        # repr, and YAML 1.1 takes the repr 4e-05 of a float for a string.)
        sections = yaml.safe_load(path.read_text())

        def overrides(name):
            return [Parameter(k, value=list(v) if isinstance(v, list) else v)
                    for k, v in sections[name]["ros__parameters"].items()]

        created = _all_nodes(context, tmp_path / "b", overrides)
        _check_defaults(created)
        for node in created:
            node.destroy_node()
    finally:
        context.try_shutdown()


def test_realtime_mode_holds_the_command_and_reports_the_success_rate(ros_context, executor,
                                                                      nodes):
    realtime = {"mode": "realtime"}
    graph = make_graph(context=ros_context, momentum=False, overrides={
        "panda_sim": {**realtime, "scenario": "none", "duration": 0.5},
        "impedance_controller": realtime, "ekf_observer": realtime})
    sim, controller, ekf = graph
    probe = Probe(ros_context, mode="realtime")
    rates = []
    probe.create_subscription(Float64, Topics.CONTROL_SUCCESS_RATE,
                              lambda m: rates.append(m.data), 10)
    nodes.add(*graph, probe)
    assert spin_until(executor, lambda: sim.loop.done and len(rates) >= 4, timeout_s=30.0)
    assert sim.loop.k == 500
    assert all(0.0 <= r <= 1.0 for r in rates)
    assert controller.pipeline.cycles > 0 and ekf.cycles > 0
    assert sim.loop.missing_commands <= sim.loop.k
