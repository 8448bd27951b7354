"""A participant joining a running realtime graph does not trip a reflex of the plant.

The graph runs as three processes (the installed console scripts, as ``ros2 run`` starts them,
and as the graph benchmark runs them): panda_sim (``mode: realtime``, no operator: the arm
holds its pose), impedance_controller and ekf_observer, on the wall clock, each at the
benchmark's SCHED_FIFO priority (``SENSORLESS_IMPEDANCE_REALTIME``: on a shared 2-core machine
the loop would otherwise lose its cycles to whatever else runs, which is not what this test is
about). Separate processes, not one executor in the test's process: discovery then runs between
participants as it does for a user, and what a joining participant costs the loop is paid by
the loop's own processes, not by the test's.

Ten times in a row a new participant joins and leaves, as ``ros2 topic echo /joint_states`` or a
monitoring tool would: its own rclpy Context, a node that subscribes /joint_states and creates a
publisher on /panda_sim/apply_wrench (publishing nothing), spun until it has received joint
states, then destroyed with its Context. The plant must raise no reflex (its /panda_sim/status
stays 'ok', and its timing file holds no reflex), and the loop's late cycles (the command for
joint state k not in before tick k, ``benchmarks.graph.cycle_on_time``) are counted from the
plant's and the controller's timing files and reported, in total and within the joins. Nothing
here asserts a time: the figures are reported (``record_property``), see docs/late_joiners.md.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.executors import SingleThreadedExecutor
from rosgraph_utils import spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from sensorless_impedance.benchmarks.graph import (
    _process_options,
    cycle_on_time,
    loop_figures,
)
from sensorless_impedance.core.conventions import Topics
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.nodes import qos
from sensorless_impedance.nodes.runtime import REALTIME_ENV

BIN = Path(sys.executable).parent
JOINS = 10
JOINT_STATES_PER_JOIN = 10  # a joiner leaves once it has received this many
SETTLE_RATES = 20  # success-rate messages (100 cycles each) before the first join: 2 s of loop
RATES_BETWEEN_JOINS = 5  # and between a leave and the next join: 500 cycles of the loop
START_TIMEOUT_S = 180.0  # wall time for the processes to start and the loop to settle [s]
JOIN_TIMEOUT_S = 60.0  # wall time for one joiner to receive its joint states [s]
WINDOW_AFTER_S = 0.5  # a join's window: from its Context's init to this long after it left [s]
STATUS = "/panda_sim/status"
#: The plant's communication reflex, raised from a Panda's 20 cycles to 2 s: on this shared VM
#: the loop's processes are descheduled for up to ~35 ms at a time with or without joins (the
#: graph benchmark shows it without any), which would stop the run for reasons this test is not
#: about. What it checks is that the loop stays stable through the joins (no joint position or
#: velocity reflex, no divergence), the late cycles counted; the stall a join itself causes, and
#: what a deployment sets against it, are in docs/late_joiners.md.
MAX_MISSED_CYCLES = 2000
#: The graph's processes run with the UDP-only Fast DDS profile that docs/late_joiners.md gives
#: a deployment: with shared memory, the first sample to a joiner can stall panda_sim's
#: publish() for 333 ms (Fast DDS's port health check), which that page measures. The joiners
#: (this test's process) keep the defaults, as a user's tool does.
DEPLOYMENT_ENV = {"FASTRTPS_DEFAULT_PROFILES_FILE": str(config_dir() / "fastdds_no_shm.xml"),
                  "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}


@pytest.fixture
def monitor(ros_context, executor, nodes):
    """A node of the test's own, there before the graph starts (so not a late joiner): the
    plant's status ('ok' or the reflex) and its control command success rate (every 100
    cycles), each message kept."""
    node = nodes.add(rclpy.create_node("late_joiner_monitor", context=ros_context))
    node.status, node.rates = [], []
    node.create_subscription(String, STATUS, lambda m: node.status.append(m.data), qos.STATUS)
    node.create_subscription(Float64, Topics.CONTROL_SUCCESS_RATE,
                             lambda m: node.rates.append(m.data), qos.LOW_RATE)
    return node


@pytest.fixture
def realtime_graph(monitor, tmp_path):
    """panda_sim, impedance_controller and ekf_observer as processes in realtime mode, with
    their timing files; ``stop()`` ends them (SIGINT) and returns (plant, controller) timing."""
    for name in ("panda_sim", "impedance_controller", "ekf_observer"):
        if not (BIN / name).is_file():
            pytest.skip(f"{BIN / name} is not installed (bash scripts/setup_venv.sh installs it)")
    plant_stats, ctrl_stats = tmp_path / "plant.npz", tmp_path / "controller.npz"
    params = ["--ros-args", "--params-file", str(config_dir() / "panda.yaml")]
    wall_clock = ["-p", "mode:=realtime", "-p", "use_sim_time:=false"]
    argv = {
        "ekf_observer": [*params, *wall_clock],
        "impedance_controller": [*params, *wall_clock, "-p", f"stats_file:={ctrl_stats}"],
        # No operator: the arm holds its pose under the impedance law, so a reflex can only
        # come from the loop itself; until stopped by the test.
        "panda_sim": [*params, "-p", "mode:=realtime", "-p", "scenario:=none",
                      "-p", f"stats_file:={plant_stats}", "-p", "publish_clock:=false",
                      "-p", f"max_missed_cycles:={MAX_MISSED_CYCLES}",
                      "-p", "autostart_subscribers:=2", "-p", "autostart_delay:=1.0"],
    }
    procs: dict[str, subprocess.Popen] = {}
    for name, args in argv.items():
        env = os.environ.copy()  # ROS_DOMAIN_ID of the test (ros_domain), PYTHONPATH
        env[REALTIME_ENV] = _process_options("gc,fifo", name)
        env.update(DEPLOYMENT_ENV)
        procs[name] = subprocess.Popen([str(BIN / name), *args], env=env,
                                       stdout=(tmp_path / f"{name}.log").open("w"),
                                       stderr=subprocess.STDOUT)

    class Graph:
        logs = tmp_path

        @staticmethod
        def errors() -> str:
            """The error lines of the processes' logs (a reflex is logged as one)."""
            return "\n".join(line for name in procs for line in
                             (tmp_path / f"{name}.log").read_text().splitlines()
                             if "ERROR" in line or "FATAL" in line)

        @staticmethod
        def alive() -> bool:
            return all(p.poll() is None for p in procs.values())

        @staticmethod
        def stop():
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for p in procs.values():
                p.wait(timeout=30)
            with np.load(plant_stats) as plant, np.load(ctrl_stats) as ctrl:
                return dict(plant), dict(ctrl)

    yield Graph
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


def join_and_leave(domain: int, index: int) -> tuple[int, int, int]:
    """A new participant (its own Context) subscribes /joint_states and creates a publisher on
    /panda_sim/apply_wrench, spins until it has received JOINT_STATES_PER_JOIN joint states,
    then leaves: (joint states received, monotonic ns at its init, monotonic ns once gone)."""
    joined = time.monotonic_ns()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    executor = SingleThreadedExecutor(context=context)  # rclpy.spin's, as `ros2 topic echo`
    received: list[JointState] = []
    try:
        node = rclpy.create_node(f"late_joiner_{index}", context=context)
        # The best-effort stream's QoS (as `ros2 topic echo` picks for a best-effort publisher).
        node.create_subscription(JointState, Topics.JOINT_STATES, received.append,
                                 qos.REALTIME_STREAM)
        node.create_publisher(WrenchStamped, Topics.APPLY_WRENCH, qos.LOW_RATE)
        executor.add_node(node)
        spin_until(executor, lambda: len(received) >= JOINT_STATES_PER_JOIN,
                   timeout_s=JOIN_TIMEOUT_S)
        executor.remove_node(node)
        node.destroy_node()
    finally:
        executor.shutdown()
        context.try_shutdown()
    return len(received), joined, time.monotonic_ns()


def test_participants_joining_the_running_loop_trip_no_reflex(
        ros_domain, executor, monitor, realtime_graph, record_property):
    def rates_after(n: int):
        return lambda: len(monitor.rates) >= n or not realtime_graph.alive()

    assert spin_until(executor, rates_after(SETTLE_RATES), timeout_s=START_TIMEOUT_S), \
        "the loop did not start"
    assert realtime_graph.alive(), realtime_graph.errors()
    joins = []
    for i in range(JOINS):
        received, joined, left = join_and_leave(ros_domain, i)
        assert received >= JOINT_STATES_PER_JOIN, f"joiner {i} received {received} joint states"
        joins.append((joined, left))
        # The loop goes on between two joins (counted in its own cycles, not in wall time).
        assert spin_until(executor, rates_after(len(monitor.rates) + RATES_BETWEEN_JOINS),
                          timeout_s=JOIN_TIMEOUT_S), f"the loop stalled after joiner {i}"
    plant, ctrl = realtime_graph.stop()

    # The late cycles, counted from the processes' timing files.
    figures = loop_figures(plant, ctrl)
    tick, on_time = cycle_on_time(plant, ctrl)
    assert figures["joint_states"] > 1000 and tick.size > 1000
    assert math.isfinite(figures["late_cycle_ratio"]) and 0.0 <= figures["late_cycle_ratio"] <= 1.0
    after = int(WINDOW_AFTER_S * 1e9)
    windows = [(tick >= a) & (tick < b + after) for a, b in joins]
    assert all(w.any() for w in windows), "a join fell outside the plant's cycles"
    in_joins = [int((~on_time[w]).sum()) for w in windows]
    period_ms = np.diff(tick) / 1e6
    record_property("cycles", int(tick.size))
    record_property("late_cycles", int((~on_time).sum()))
    record_property("late_cycles_per_join", in_joins)
    record_property("longest_plant_period_ms", round(float(period_ms.max()), 1))
    summary = (f"{tick.size} cycles, {int((~on_time).sum())} late "
               f"({100 * figures['late_cycle_ratio']:.3f} %), within each join: {in_joins}; "
               f"longest plant period {period_ms.max():.1f} ms")
    print(summary)

    # No reflex: none published on the status topic, none in the plant's own record (which
    # also holds one raised too late for its status to reach the monitor).
    reflexes = plant["tick"][np.isin(plant["tick"][:, 0], plant["reflex"][:, 0]), 1]
    why = "\n".join([realtime_graph.errors(), *(_when(t, joins, tick, on_time)
                                                for t in reflexes), summary])
    assert monitor.status and set(monitor.status) == {"ok"}, why
    assert len(plant["reflex"]) == 0, why


def _when(t: int, joins, tick, on_time) -> str:
    """Where the reflex raised at monotonic time ``t`` [ns] fell among the joins, and the late
    cycles before it."""
    late = int((~on_time[tick < t]).sum())
    for i, (a, b) in enumerate(joins):
        if a <= t < b:
            return f"reflex during join {i} ({late} late cycles before it)"
        if t < a:
            return (f"reflex {(a - t) / 1e6:.0f} ms before join {i} ({late} late cycles "
                    "before it)")
    return f"reflex {(t - joins[-1][1]) / 1e6:.0f} ms after the last leave ({late} late before it)"
