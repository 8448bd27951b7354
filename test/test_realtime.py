"""Realtime mode: the communication_constraints_violation reflex (driven cycle by cycle, so
nothing depends on the machine's speed: the controller is paused by not spinning it, the clock is
not), the timing log, and the graph benchmark's report (keys and sane values; no timed
assertion)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_utils import spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from sensorless_impedance.benchmarks.graph import (
    _reflexes,
    format_graph_benchmark,
    loop_figures,
    plant_figures,
)
from sensorless_impedance.nodes import qos
from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode
from sensorless_impedance.nodes.panda_sim import PandaSim
from sensorless_impedance.nodes.runtime import make_executor
from sensorless_impedance.nodes.timing import TimingLog

MAX_MISSED = 5  # [cycles]


@pytest.fixture
def loop(ros_context, executor, tmp_path):
    """panda_sim (realtime, ticked by the test) on ``executor``; the controller on its own
    executor (paused: not spun); a probe node with the status topic and a command publisher."""
    from rclpy.parameter import Parameter

    sim = PandaSim(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("scenario", value="none"),
        Parameter("autostart", value=False), Parameter("max_missed_cycles", value=MAX_MISSED),
        Parameter("stats_file", value=str(tmp_path / "plant.npz")),
        # the tests command the plant from the controller and from the probe
        Parameter("commander", value="*")])
    ctrl = ImpedanceControllerNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("wrench_topic", value="")])
    ctrl_executor = make_executor(ros_context)
    ctrl_executor.add_node(ctrl)
    probe = __import__("rclpy").create_node("reflex_probe", context=ros_context)
    status: list[str] = []
    probe.create_subscription(String, "/panda_sim/status", lambda m: status.append(m.data),
                              qos.STATUS)
    cmd_pub = probe.create_publisher(Float64MultiArray, "/effort_command", qos.REALTIME_STREAM)
    recovery = probe.create_client(Trigger, "/panda_sim/error_recovery")
    executor.add_node(sim)
    executor.add_node(probe)
    yield sim, ctrl, ctrl_executor, status, cmd_pub, recovery
    ctrl_executor.shutdown()
    for node in (probe, ctrl, sim):
        node.destroy_node()


def _cycle(sim, executor, ctrl_executor=None, timeout_s=10.0) -> bool:
    """One realtime cycle, as the 1 kHz timer runs it; with ``ctrl_executor``, first spin the
    controller and the plant until the command for the sample published last is in."""
    if ctrl_executor is not None:
        def fresh():
            ctrl_executor.spin_once(timeout_sec=0.001)
            return sim.loop.commands_in_cycle > 0
        if not spin_until(executor, fresh, timeout_s=timeout_s, step_s=0.001):
            return False
    sim._on_tick()
    return True


def test_the_reflex_brakes_ignores_commands_and_needs_recovery(loop, executor):
    sim, ctrl, ctrl_executor, status, cmd_pub, recovery = loop
    assert spin_until(executor, lambda: status == ["ok"], timeout_s=30.0)
    assert spin_until(executor, lambda: sim._connected() and cmd_pub.get_subscription_count(),
                      timeout_s=30.0)
    sim.start()
    sim._rt_timer.cancel()  # the test ticks the plant itself (the timer never fires unspun)
    for _ in range(50):  # the closed loop, every cycle fresh
        assert _cycle(sim, executor, ctrl_executor)
    assert sim.loop.reflex is None and sim.loop.consecutive_missed == 0
    assert ctrl.pipeline.cycles >= 50

    # Pause the controller: no command any more. The reflex comes at the MAX_MISSED-th miss.
    for i in range(MAX_MISSED):
        assert sim.loop.reflex is None, f"reflex after {i} misses"
        _cycle(sim, executor)
    assert sim.loop.reflex is not None
    assert sim.loop.reflex.startswith("communication_constraints_violation")
    assert spin_until(executor, lambda: len(status) == 2, timeout_s=10.0)
    assert status[-1] == sim.loop.reflex

    # Braking: the arm holds the position of the reflex, and commands are ignored.
    q_hold = sim.plant.q.copy()
    push = Float64MultiArray()
    push.data = [20.0] * 7  # [Nm]: would move the arm a lot in 0.5 s
    for _ in range(500):
        cmd_pub.publish(push)
        executor.spin_once(timeout_sec=0.001)
        _cycle(sim, executor)
    assert sim.loop.ignored_commands > 0
    assert np.abs(sim.plant.q - q_hold).max() < 0.01  # [rad]
    assert np.abs(sim.plant.qd).max() < 0.05  # [rad/s]

    # Recovery; the controller runs again and the cycles are fresh.
    future = recovery.call_async(Trigger.Request())
    assert spin_until(executor, future.done, timeout_s=10.0)
    assert future.result().success
    assert sim.loop.reflex is None
    assert spin_until(executor, lambda: status[-1] == "ok", timeout_s=10.0)
    # The controller's first joint state after its pause comes after a gap: refused as such.
    def gap_seen():
        ctrl_executor.spin_once(timeout_sec=0.001)
        return ctrl.gate.rejected["gap"] == 1
    assert spin_until(executor, gap_seen, timeout_s=10.0, step_s=0.001)
    sim._on_tick()
    n = sim.loop.k
    for _ in range(20):
        assert _cycle(sim, executor, ctrl_executor)
    assert sim.loop.reflex is None and sim.loop.consecutive_missed == 0 and sim.loop.k == n + 20
    sim.timing.save()  # as destroy_node() does
    data = np.load(sim.params.active.node["stats_file"])
    assert len(data["reflex"]) == 1 and len(data["tick"]) == sim.loop.k


def test_the_plant_applies_a_command_waiting_in_its_reader_at_its_tick(loop, executor):
    """A command that has reached the plant's reader when its tick runs is applied in that
    tick, even though the executor has not dispatched its event yet (in one process the event
    can sit behind the timer's): the cycle is fresh, not a held command. The event then finds
    no message: the command counts once."""
    sim, ctrl, ctrl_executor, status, cmd_pub, recovery = loop
    assert spin_until(executor, lambda: sim._connected() and cmd_pub.get_subscription_count(),
                      timeout_s=30.0)
    sim.start()
    sim._rt_timer.cancel()  # the test ticks the plant itself
    command = Float64MultiArray()
    for i in range(20):
        tau = sim.plant.tau_applied + 0.01 * (i + 1)  # within the torque-rate limit
        command.data = tau.tolist()
        cmd_pub.publish(command)  # same process: in the plant's reader at once, not dispatched
        missing = sim.loop.missing_commands
        sim._on_tick()
        assert sim.loop.missing_commands == missing, \
            f"cycle {i}: the waiting command was not taken"
        np.testing.assert_array_equal(sim.plant.tau_applied, tau)
    received = sim.timing._n["cmd_recv"]
    for _ in range(20):  # the commands' events, dispatched now, find nothing
        executor.spin_once(timeout_sec=0.001)
    assert sim.loop.commands_in_cycle == 0 and sim.timing._n["cmd_recv"] == received == 20
    assert sim.loop.late_commands == 0


def test_the_ground_truth_waits_for_the_command_not_the_joint_state(loop, executor):
    """Realtime: the truth of a step is published once the command for the joint state after
    it is in, not between that joint state and its command (the loop's critical path); with no
    command, at the next tick. None is lost and each carries its step's stamp."""
    from sensorless_impedance.core.conventions import Topics
    from sensorless_impedance.formats import cdr

    sim, ctrl, ctrl_executor, status, cmd_pub, recovery = loop
    stamps: list[int] = []
    deep = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    sub = sim.create_subscription(JointState, Topics.TRUTH_TORQUES,
                                  lambda data: stamps.append(cdr.header_stamp(data)), deep,
                                  raw=True)
    assert spin_until(executor, lambda: sim._connected() and cmd_pub.get_subscription_count(),
                      timeout_s=30.0)
    sim.start()
    sim._rt_timer.cancel()  # the test ticks the plant itself
    n0 = sim.published[Topics.TRUTH_TORQUES]
    command = Float64MultiArray()
    for k in range(3):  # a command answers each joint state
        sim._on_tick()  # steps sample k, publishes joint state k+1
        assert sim.published[Topics.TRUTH_TORQUES] == n0 + k, \
            f"cycle {k}: the truth went out between the joint state and its command"
        command.data = sim.plant.tau_applied.tolist()
        cmd_pub.publish(command)
        assert spin_until(executor, lambda: sim.loop.commands_in_cycle > 0, timeout_s=10.0)
        assert sim.published[Topics.TRUTH_TORQUES] == n0 + k + 1
    for k in range(3, 5):  # no command: the truth of the last step goes out at the next tick
        sim._on_tick()
        assert sim.published[Topics.TRUTH_TORQUES] == n0 + k
    sim._on_tick()
    assert sim.published[Topics.TRUTH_TORQUES] == n0 + 5
    assert spin_until(executor, lambda: len(stamps) >= 5, timeout_s=10.0)
    assert stamps[:5] == [k * 1_000_000 for k in range(5)]  # step k's truth, stamped t_k
    sim.destroy_subscription(sub)


def test_timing_log_keeps_rows_up_to_its_capacity(tmp_path):
    log = TimingLog(str(tmp_path / "t.npz"), ("a", "b"), capacity=3)
    for k in range(5):
        log.add("a", k)
    log.add("b", 7, 42)
    log.save()
    data = np.load(tmp_path / "t.npz")
    assert data["a"][:, 0].tolist() == [0, 1, 2]
    assert np.all(np.diff(data["a"][:, 1]) >= 0)
    assert data["b"].tolist() == [[7, 42]]


def test_figures_from_synthetic_timing_files():
    """Cycle k's tick steps from joint state k; its command must be in before it. Here the
    commands for samples 500-529 come one cycle late: the plant still receives one command in
    every cycle but the first of them (it cannot tell which sample a command answers), while
    the benchmark, pairing each command with its joint state, counts 30 late cycles."""
    n = 1000
    k = np.arange(n)
    pub = 1_000_000_000 + k * 1_000_000  # joint state k published
    tick = pub + 990_000  # the tick stepping [k, k+1]
    recv = pub + 300_000
    late = (k >= 500) & (k < 530)
    recv[late] = pub[late] + 1_100_000  # after tick k, before tick k+1
    n_cmd = np.ones(n, dtype=np.int64)
    n_cmd[500] = 0  # the cycle in which the late run starts receives nothing
    n_cmd[530] = 2  # and the one after it two
    plant = {"tick": np.c_[k, tick], "commands": np.c_[k, n_cmd],
             "js_pub": np.c_[k, pub], "cmd_recv": np.c_[k, recv],
             "reflex": np.zeros((0, 2), dtype=np.int64)}
    ctrl = {"cmd_pub": np.c_[k * 1_000_000, pub + 200_000],
            "wrench_recv": np.c_[k * 1_000_000, pub + 150_000]}
    f = plant_figures(plant)
    assert f["no_command_cycle_ratio"] == pytest.approx(1 / n)
    assert f["no_command_min_success_rate"] == pytest.approx(0.99)
    assert f["period_us"]["p50"] == pytest.approx(1000.0)
    g = loop_figures(plant, ctrl)
    assert g["late_cycle_ratio"] == pytest.approx(30 / n)
    assert g["min_success_rate"] == pytest.approx(0.7)
    assert g["reflexes"] == 1 and _reflexes(np.ones(10, bool)) == 0
    assert g["latency_us"]["p50"] == pytest.approx(300.0)
    assert g["latency_us"]["max"] == pytest.approx(1100.0)
    assert g["observer_latency_us"]["p50"] == pytest.approx(150.0)
    assert g["unanswered"] == 0
    # A command lost on the way (the best-effort stream): unanswered, and its cycle late.
    kept = k != 700
    g = loop_figures({**plant, "cmd_recv": np.c_[k[kept], recv[kept]]}, ctrl)
    assert g["unanswered"] == 1 and g["late_cycle_ratio"] == pytest.approx(31 / n)
    assert g["latency_us"]["max"] == pytest.approx(1100.0)


def test_graph_benchmark_reports_finite_figures(tmp_path):
    exe = os.path.join(os.path.dirname(sys.executable), "sensorless-impedance")
    if not os.path.isfile(exe):
        pytest.skip(f"{exe} is not installed")
    out = subprocess.run([exe, "benchmark", "--graph", "--seconds", "2", "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    for key in ("latency_p50_us", "latency_p99_us", "latency_p999_us",
                "baseline_latency_p99_us", "bringup_latency_p99_us", "lockstep_real_time_factor"):
        assert math.isfinite(r[key]) and r[key] > 0.0, key
    lockstep = r["runs"]["lockstep"]
    assert lockstep["samples"] == 2000 and lockstep["simulated_s"] == pytest.approx(1.999)
    ratio = r["latency_p99_us"] / r["baseline_latency_p99_us"]
    assert f"graph {ratio:.2f}x" in format_graph_benchmark(r)
    for key in ("late_cycle_ratio", "min_success_rate"):
        assert 0.0 <= r[key] <= 1.0, key
    for run in r["runs"].values():
        assert run["cpu_share"] and all(v >= 0.0 for v in run["cpu_share"].values())


def _free_motion(seconds: float):
    """The core plant under the core controller in free motion, no observer: per sample the
    joint state (CDR bytes, the plant's) and the controller's reference (CDR bytes)."""
    from sensorless_impedance.core.controller import ImpedanceController
    from sensorless_impedance.core.conventions import DT, JOINT_NAMES, Q_READY
    from sensorless_impedance.core.params import make_config
    from sensorless_impedance.core.plant import PandaPlant
    from sensorless_impedance.core.robot_model import RobotModel
    from sensorless_impedance.formats import cdr

    plant = PandaPlant(make_config("plant"), DT)
    plant.reset(np.array(Q_READY))
    ctrl = ImpedanceController(RobotModel(), make_config("controller"), DT)
    js_enc, ref_enc = cdr.JointStateEncoder(JOINT_NAMES), cdr.Float64MultiArrayEncoder(21)
    for k in range(int(round(seconds / DT))):
        q, qd, effort = plant.measure()
        if k == 0:
            ctrl.reset(q)
        tau = ctrl.step(q, qd, np.zeros(6))
        yield js_enc.encode(k * 1_000_000, q, qd, effort), ref_enc.encode(ctrl.reference())
        plant.step(tau, np.zeros(6))


def _observer(ros_context, deferred: bool):
    from rclpy.parameter import Parameter

    from sensorless_impedance.nodes.ekf_observer import ObserverNode

    return ObserverNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("controller_node", value=""),
        Parameter("process_on_reference", value="always" if deferred else "never")])


@pytest.mark.parametrize("deferred", [False, True])
def test_an_ekf_started_after_the_controller_estimates_no_phantom_torque(ros_context, deferred):
    """Realtime: the EKF joins 1.5 s after the controller (whose PID integrates q since its own
    start). Its int q is taken from the reference, so in free motion the estimate stays near
    zero; with int q = dt q (a fresh start) Ki times the missed integral, ~300 Nm on joint 4,
    would be the estimate."""
    ekf = _observer(ros_context, deferred)
    try:
        estimates = []
        for k, (js, ref) in enumerate(_free_motion(1.8)):
            if k < 1500:
                continue  # the observer is not running yet
            ekf._on_joint_state(js)
            ekf._on_reference(ref)
            if ekf.pipeline.observer.filter.initialized:
                estimates.append(ekf.pipeline.observer.filter.tau_ext.copy())
        assert len(estimates) > 250
        worst = np.abs(np.array(estimates[-100:])).max()
        assert worst < 0.5, f"phantom external torque {worst:.3g} Nm"
    finally:
        ekf.destroy_node()


def test_processing_on_the_reference_gives_the_same_estimates_later(ros_context):
    """``process_on_reference``: joint state k waits for the reference of k (it is published
    right after the command) and is then processed with the reference of k-1, as without it."""
    at_once, deferred = _observer(ros_context, False), _observer(ros_context, True)
    try:
        for js, ref in _free_motion(0.3):
            for node in (at_once, deferred):
                node._on_joint_state(js)
            # k waits for its reference (a joint state before any reference is dropped)
            assert deferred.cycles == max(0, at_once.cycles - 1)
            for node in (at_once, deferred):
                node._on_reference(ref)
            assert deferred.cycles == at_once.cycles
            if at_once.pipeline.observer.filter.initialized:
                np.testing.assert_array_equal(deferred.pipeline.observer.filter.x,
                                              at_once.pipeline.observer.filter.x)
        assert at_once.cycles > 250
    finally:
        at_once.destroy_node()
        deferred.destroy_node()


@pytest.mark.parametrize("deferred", [False, True])
def test_the_ekf_restarts_after_a_gap_in_the_joint_states(ros_context, deferred):
    """Joint states 400-449 are lost: the first one after the gap is refused as such, the filter
    restarts at the next (no prediction over 50 ms as one step) keeping its estimate."""
    ekf = _observer(ros_context, deferred)
    try:
        for k, (js, ref) in enumerate(_free_motion(0.6)):
            if 400 <= k < 450:
                continue
            if k == 451:
                kept = ekf.pipeline.observer.filter.tau_ext.copy()
            ekf._on_joint_state(js)
            ekf._on_reference(ref)
            if k == 450:
                gate = ekf.pipeline.gate
                assert gate.rejected["gap"] == 1 and "gap of 51 ms" in gate.last_reason
                assert ekf.pipeline.faults.counts["restart"] == 0
            if k == 451:
                # restarted at 451, the estimate kept
                assert ekf.pipeline.faults.counts["restart"] == 1
                np.testing.assert_array_equal(ekf.pipeline.observer.filter.tau_ext, kept)
        assert ekf.pipeline.faults.counts["restart"] == 1
        assert np.abs(ekf.pipeline.observer.filter.tau_ext).max() < 0.5
    finally:
        ekf.destroy_node()


def test_autostart_waits_for_every_subscriber_and_the_settling_delay(ros_context, executor):
    """autostart_subscribers / autostart_delay: the plant starts only once that many
    /joint_states subscribers are matched (so that none joins the running loop), and not before
    the delay has passed since then."""
    import time as _time

    import rclpy
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    sim = PandaSim(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("scenario", value="none"),
        Parameter("autostart_subscribers", value=2), Parameter("autostart_delay", value=0.3)])
    probe = rclpy.create_node("autostart_probe", context=ros_context)
    try:
        probe.create_publisher(Float64MultiArray, "/effort_command", qos.REALTIME_STREAM)
        probe.create_subscription(JointState, "/joint_states", lambda m: None,
                                  qos.REALTIME_STREAM)
        executor.add_node(sim)
        executor.add_node(probe)
        assert spin_until(executor, lambda: sim._pub_js.get_subscription_count() == 1
                          and sim._sub_cmd.get_publisher_count() == 1, timeout_s=30.0)
        spin_until(executor, lambda: sim.loop.started, timeout_s=0.5)
        assert not sim.loop.started  # one subscriber of the two
        probe.create_subscription(JointState, "/joint_states", lambda m: None,
                                  qos.REALTIME_STREAM)
        assert spin_until(executor, lambda: sim.starter.connected_at is not None, timeout_s=30.0)
        connected = sim.starter.connected_at
        assert spin_until(executor, lambda: sim.loop.started, timeout_s=30.0)
        assert _time.monotonic() - connected >= 0.3
    finally:
        for node in (probe, sim):
            executor.remove_node(node)
            node.destroy_node()


_NO_COMPILE_IN_THE_LOOP = """
import json, sys
import rclpy
from numba.core.registry import CPUDispatcher
from sensorless_impedance.nodes.bringup import make_graph
from sensorless_impedance.nodes.runtime import make_executor

def signatures():
    found = {}
    for name, module in list(sys.modules.items()):
        if name.startswith("sensorless_impedance"):
            for attr, value in vars(module).items():
                if isinstance(value, CPUDispatcher):
                    found[f"{name}.{attr}"] = [str(s) for s in value.signatures]
    return found

rclpy.init()
graph = make_graph(commanded_torque_ekf=True, overrides={
    "panda_sim": {"scenario": "paper", "duration": 0.3, "exit_when_done": True}})
before = signatures()
executor = make_executor()
for node in graph:
    executor.add_node(node)
sim = graph[0]
while not sim.finished.done():
    executor.spin_until_future_complete(sim.finished, timeout_sec=1.0)
after = signatures()
print(json.dumps({"samples": sim.loop.k, "kernels": sum(map(len, before.values())),
                  "new": {k: [s for s in v if s not in before.get(k, [])]
                          for k, v in after.items() if v != before.get(k)}}))
for node in reversed(graph):
    node.destroy_node()
rclpy.shutdown()
"""


def test_no_kernel_is_compiled_or_loaded_in_the_loop(ros_domain):
    """Every numba kernel of the 1 kHz path is loaded while the nodes are built: its first call
    (0.05-0.5 s) would stall a realtime loop (a kernel the plant's joint-limit check called only
    from its first step held the first commands ~50 ms). A fresh process (nothing loaded yet)
    runs the whole graph, every observer included, for 300 samples in lockstep."""
    out = subprocess.run([sys.executable, "-c", _NO_COMPILE_IN_THE_LOOP], capture_output=True,
                         text=True, timeout=300, env=dict(os.environ))
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["samples"] == 300
    assert result["kernels"] >= 10  # the warm-ups loaded them
    assert result["new"] == {}, result["new"]


def test_a_late_reference_steps_the_ekf_at_the_next_reference(ros_context, executor):
    """``process_on_reference``: when joint state k+1 is out before the reference of k (a late
    cycle), the EKF steps k at the next reference, not in a callback that in one process can
    come before the controller's for k+1 or the plant's for its command: (a) k+1 waits in its
    reader when the reference of k comes, (b) k+1's callback comes first. Its estimates stay
    those of the undeferred filter fed the same messages in the same order, step for step."""
    from sensor_msgs.msg import JointState as JointStateMsg

    at_once, deferred = _observer(ros_context, False), _observer(ros_context, True)
    executor.add_node(deferred)
    probe = __import__("rclpy").create_node("js_probe", context=ros_context)
    js_pub = probe.create_publisher(JointStateMsg, "/joint_states", qos.REALTIME_STREAM)
    try:
        assert spin_until(executor, lambda: js_pub.get_subscription_count() >= 2, timeout_s=30.0)
        samples = list(_free_motion(0.2))
        delivered = {at_once: set(), deferred: set()}  # joint states each already has
        behind = False  # a step of the deferred EKF waits for the next reference
        for k, (js, ref) in enumerate(samples):
            last = k + 1 == len(samples)
            for node in (at_once, deferred):
                if k not in delivered[node]:
                    node._on_joint_state(js)
            if k % 10 == 8 and not last and deferred.scheduler._js:  # (b): k+1's callback first
                before = deferred.cycles
                for node in (at_once, deferred):
                    node._on_joint_state(samples[k + 1][0])
                assert deferred.cycles == before, f"sample {k}: stepped in a joint state's call"
                delivered[at_once].add(k + 1)
                delivered[deferred].add(k + 1)
                behind = True
            elif k % 10 == 5 and not last and deferred.scheduler._js:  # (a): k+1 in the reader
                js_pub.publish(samples[k + 1][0])
                before = deferred.cycles
                deferred._on_reference(ref)
                at_once._on_reference(ref)
                for _ in range(20):  # k+1's event, dispatched: the EKF took its message
                    executor.spin_once(timeout_sec=0.001)
                assert deferred.cycles == before, f"sample {k}: stepped in front of k+1"
                delivered[deferred].add(k + 1)
                behind = True
                continue
            at_once._on_reference(ref)
            deferred._on_reference(ref)
            assert deferred.cycles == at_once.cycles, f"sample {k}"
            np.testing.assert_array_equal(deferred.pipeline.observer.filter.x,
                                          at_once.pipeline.observer.filter.x)
            behind = False
        assert not behind and at_once.cycles > 150
        lates = sum(1 for k in range(len(samples) - 1) if k % 10 in (5, 8))
        assert deferred.scheduler.postponed_steps == lates
    finally:
        for node in (probe, at_once, deferred):
            node.destroy_node()


@pytest.mark.parametrize("shared", [True, False])
def test_process_on_reference_auto_is_on_with_the_controller_on_the_same_executor(
        ros_context, executor, shared):
    """'auto' (the default): the EKF processes on the reference when the controller node shares
    its executor (one process: bringup), and at once when the controller is on another
    executor (as in its own process)."""
    from rclpy.parameter import Parameter

    from sensorless_impedance.nodes.ekf_observer import ObserverNode

    ekf = ObserverNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime")])
    ctrl = ImpedanceControllerNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime")])
    other = make_executor(ros_context)
    executor.add_node(ekf)
    (executor if shared else other).add_node(ctrl)

    def spin() -> bool:
        other.spin_once(timeout_sec=0.001)
        return ekf.gains.known
    try:
        assert spin_until(executor, spin, timeout_s=30.0)  # the controller's PID gains
        samples = _free_motion(0.01)
        js, ref = next(samples)
        ekf._on_joint_state(js)
        ekf._on_reference(ref)
        js, ref = next(samples)
        ekf._on_joint_state(js)  # the filter has a reference: steps now unless deferred
        assert ekf.scheduler.deferred is shared
        assert ekf.cycles == (0 if shared else 1)
        ekf._on_reference(ref)
        assert ekf.cycles == 1
    finally:
        other.shutdown()
        for node in (ctrl, ekf):
            node.destroy_node()


def test_the_controller_commands_before_it_publishes_its_records(ros_context, executor):
    """Realtime: the command goes out in the joint state's callback; the reference and the
    TCP pose at the executor's next turn, so that in one process the plant's command callback
    (queued by the command) runs before those two publications."""
    from rclpy.parameter import Parameter

    from sensorless_impedance.core.conventions import JOINT_NAMES, Q_READY, Topics
    from sensorless_impedance.formats import cdr

    ctrl = ImpedanceControllerNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("wrench_topic", value="")])
    executor.add_node(ctrl)
    probe = __import__("rclpy").create_node("ref_probe", context=ros_context)
    decode = cdr.Float64MultiArrayDecoder(21).decode
    got: list[np.ndarray] = []
    probe.create_subscription(Float64MultiArray, Topics.REFERENCE,
                              lambda data: got.append(decode(data).copy()),
                              QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT),
                              raw=True)
    executor.add_node(probe)
    try:
        assert spin_until(executor, lambda: ctrl._pub_ref.get_subscription_count() >= 1,
                          timeout_s=30.0)
        enc = cdr.JointStateEncoder(JOINT_NAMES)
        q, zero = np.array(Q_READY), np.zeros(len(JOINT_NAMES))
        for k in range(3):
            ctrl._on_joint_state(enc.encode(k * 1_000_000, q, zero, zero))
            assert ctrl.published[Topics.EFFORT_COMMAND] == k + 1
            assert ctrl.published[Topics.REFERENCE] == k, "the reference went out before"
            ref = ctrl.controller.position.ref.copy()
            assert spin_until(executor, lambda k=k: ctrl.published[Topics.REFERENCE] == k + 1,
                              timeout_s=10.0)
            assert ctrl.published[Topics.CURRENT_POSE] == k + 1
            assert spin_until(executor, lambda k=k: len(got) == k + 1, timeout_s=10.0)
            np.testing.assert_array_equal(got[k], ref)  # the reference of that command
    finally:
        for node in (probe, ctrl):
            node.destroy_node()


@pytest.mark.parametrize("publish_clock", [True, False])
def test_a_realtime_plant_publishes_clock_only_when_asked(ros_context, executor, publish_clock):
    """Realtime ``publish_clock``: /clock t_k before each joint state k when true; none when
    false (nodes on the wall clock, as with a robot), the joint states unchanged."""
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock as ClockMsg

    from sensorless_impedance.core.conventions import Topics

    sim = PandaSim(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("scenario", value="none"),
        Parameter("autostart", value=False), Parameter("publish_clock", value=publish_clock)])
    probe = __import__("rclpy").create_node("clock_probe", context=ros_context)
    clocks: list[int] = []
    states: list[int] = []
    deep = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    probe.create_subscription(ClockMsg, Topics.CLOCK, lambda m: clocks.append(
        m.clock.sec * 1_000_000_000 + m.clock.nanosec), deep)
    probe.create_subscription(JointState, Topics.JOINT_STATES, lambda m: states.append(
        m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec), deep)
    executor.add_node(sim)
    executor.add_node(probe)
    try:
        assert spin_until(executor, lambda: sim._pub_js.get_subscription_count() > 0
                          and sim._pub_clock.get_subscription_count() > 0, timeout_s=30.0)
        sim.start()
        sim._rt_timer.cancel()  # the test ticks the plant itself
        for _ in range(4):
            sim._on_tick()
            executor.spin_once(timeout_sec=0.001)
        assert spin_until(executor, lambda: len(states) >= 5, timeout_s=10.0)
        for _ in range(50):  # let any /clock in flight arrive
            executor.spin_once(timeout_sec=0.001)
        assert states == [k * 1_000_000 for k in range(5)]
        assert clocks == (states if publish_clock else [])
        assert sim.published[Topics.CLOCK] == len(clocks)
    finally:
        executor.remove_node(probe)
        executor.remove_node(sim)
        probe.destroy_node()
        sim.destroy_node()


@pytest.mark.parametrize("period", [1, 4])
def test_the_ekf_publishes_the_diagnostics_of_every_nth_step(ros_context, executor, period):
    """``diagnostics_period``: the diagnostics of the first step, then of every period-th, each
    the filter's own innovation norms and NIS of that step; the estimates go out every step."""
    from rclpy.parameter import Parameter

    from sensorless_impedance.core.conventions import Topics
    from sensorless_impedance.nodes.ekf_observer import ObserverNode

    ekf = ObserverNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("controller_node", value=""),
        Parameter("diagnostics_period", value=period)])
    probe = __import__("rclpy").create_node("diagnostics_probe", context=ros_context)
    received: list[np.ndarray] = []
    deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
    probe.create_subscription(Float64MultiArray, Topics.diagnostics("ekf_observer"),
                              lambda m: received.append(np.array(m.data)), deep)
    executor.add_node(probe)
    try:
        assert spin_until(executor, lambda: ekf._pub_diag.get_subscription_count() > 0,
                          timeout_s=30.0)
        expected = []
        for js, ref in _free_motion(0.1):
            before = ekf.cycles
            ekf._on_joint_state(js)
            ekf._on_reference(ref)
            if ekf.cycles > before and (ekf.cycles - 1) % period == 0:
                y = ekf.pipeline.observer.filter.y
                expected.append([np.linalg.norm(y[:7]), np.linalg.norm(y[7:]),
                                 ekf.pipeline.observer.filter.nis])
            executor.spin_once(timeout_sec=0.0005)
        assert ekf.cycles > 90
        n = len(expected)
        assert n == -(-ekf.cycles // period)
        assert spin_until(executor, lambda: len(received) >= n, timeout_s=10.0)
        assert ekf.published[Topics.diagnostics("ekf_observer")] == n
        assert ekf.published[Topics.estimate_torques("ekf_observer")] == ekf.cycles
        np.testing.assert_allclose(np.array(received), np.array(expected), rtol=1e-12, atol=0)
    finally:
        executor.remove_node(probe)
        probe.destroy_node()
        ekf.destroy_node()


def test_a_command_taken_before_its_publish_call_returns_counts_as_answered(
        ros_context, executor, tmp_path):
    """The benchmark's pairing of commands with receipts: the plant (another process, a higher
    priority) can take a command and log it before the controller's publish() returns. Here the
    plant takes every command inside that call; each must still count as answered, on time."""
    from rclpy.parameter import Parameter

    sim = PandaSim(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("scenario", value="none"),
        Parameter("autostart", value=False), Parameter("stats_file",
                                                       value=str(tmp_path / "plant.npz"))])
    ctrl = ImpedanceControllerNode(context=ros_context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("wrench_topic", value=""),
        Parameter("stats_file", value=str(tmp_path / "controller.npz"))])
    taken = []

    class PlantTakesDuringTheCall:
        def __init__(self, pub):
            self._pub = pub

        def publish(self, msg):
            self._pub.publish(msg)
            before = sim.loop.commands_in_cycle
            sim.scheduler.take_waiting()  # the plant runs before publish() returns
            taken.append(sim.loop.commands_in_cycle > before)

    ctrl._pub_cmd = PlantTakesDuringTheCall(ctrl._pub_cmd)
    executor.add_node(sim)
    executor.add_node(ctrl)
    n = 30
    try:
        assert spin_until(executor, lambda: sim._connected(), timeout_s=30.0)
        sim.start()
        sim._rt_timer.cancel()  # the test ticks the plant itself
        for k in range(n):
            assert spin_until(executor, lambda k=k: len(taken) > k, timeout_s=10.0), k
            sim._on_tick()
        assert all(taken), "the plant did not find the command in its reader during the call"
    finally:
        for node in (ctrl, sim):
            executor.remove_node(node)
            node.destroy_node()
    with np.load(tmp_path / "plant.npz") as plant, np.load(tmp_path / "controller.npz") as c:
        figures = loop_figures(plant, c)
    # every joint state answered but the last one published (its command was not awaited)
    assert figures["joint_states"] == n + 1 and figures["unanswered"] == 1, figures
    assert figures["late_cycle_ratio"] == 0.0, figures
