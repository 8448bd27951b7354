"""The graph through separate processes (the installed console scripts, talking over DDS):
lockstep gives the runner's numbers (the EKF and, from the same executable renamed, the momentum
observer), and two recorders (stopped by SIGINT and by SIGTERM) close bags that hold every
message published and analyse like the runner's bag."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosgraph_utils import Probe, runner_log, spin_until

from sensorless_impedance.analysis.report import analyze_bag
from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.core.conventions import Topics
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.formats.bag import read_bag
from sensorless_impedance.formats.recording import config_yaml_text, write_run_bag

BIN = Path(sys.executable).parent
SCENARIO = "push_hold"
DURATION = 3.5  # [s] simulated: into the push's hold (1.3 s to 4.3 s), long enough to detect it
TOPICS = (Topics.CLOCK, Topics.JOINT_STATES, Topics.EFFORT_COMMAND, Topics.REFERENCE,
          Topics.CURRENT_POSE, Topics.TRUTH_TORQUES, Topics.TRUTH_WRENCH,
          Topics.estimate_torques("ekf_observer"), Topics.estimate_wrench("ekf_observer"),
          Topics.diagnostics("ekf_observer"), Topics.estimate_torques("momentum_observer"),
          Topics.estimate_wrench("momentum_observer"))
OBSERVERS = ("ekf_observer", "momentum_observer")
#: Messages of n samples on the topics not published every sample: the EKF's diagnostics, of its
#: first step and then of every diagnostics_period-th.
_DIAG_PERIOD = next(s.default for s in node_specs("ekf_observer")
                    if s.name == "diagnostics_period")
EVERY = {Topics.diagnostics("ekf_observer"): lambda n: -(-n // _DIAG_PERIOD)}


@pytest.fixture
def processes():
    started: list[subprocess.Popen] = []

    def start(name: str, *ros_args: str, log: Path) -> subprocess.Popen:
        exe = BIN / name
        if not exe.is_file():
            pytest.skip(f"{exe} is not installed (bash scripts/setup_venv.sh installs it)")
        params = str(config_dir() / "panda.yaml")
        p = subprocess.Popen([str(exe), "--ros-args", "--params-file", params, *ros_args],
                             stdout=log.open("w"), stderr=subprocess.STDOUT, env=os.environ.copy())
        started.append(p)
        return p

    yield start
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


def test_separate_processes_reproduce_the_runner(ros_context, executor, nodes, processes,
                                                 tmp_path):
    n = int(round(DURATION * 1000))
    probe = nodes.add(Probe(ros_context))
    rec_int = processes("recorder", "-p", f"output:={tmp_path / 'bag_int'}",
                        log=tmp_path / "recorder_int.log")
    rec_term = processes("recorder", "-r", "__node:=recorder2", "-p",
                         f"output:={tmp_path / 'bag_term'}", "-p", "use_sim_time:=true",
                         log=tmp_path / "recorder_term.log")
    ctrl = processes("impedance_controller", log=tmp_path / "controller.log")
    ekf = processes("ekf_observer", log=tmp_path / "ekf.log")
    # The same executable, renamed: it reads the momentum_observer section and publishes there.
    mo = processes("ekf_observer", "-r", "__node:=momentum_observer", log=tmp_path / "mo.log")
    # The plant waits for its command and the EKF's estimate, not for the recorders: start it
    # (paused) once they see every publisher of the table, then release it.
    sim = processes("panda_sim", "-p", f"scenario:={SCENARIO}", "-p", f"duration:={DURATION}",
                    "-p", "exit_when_done:=true",
                    "-p", "autostart:=false", log=tmp_path / "sim.log")
    from std_srvs.srv import Trigger

    start = probe.create_client(Trigger, "/panda_sim/start")
    assert spin_until(executor, start.service_is_ready, timeout_s=60.0), \
        (tmp_path / "sim.log").read_text()
    assert spin_until(executor, lambda: all(
        len(probe.get_subscriptions_info_by_topic(t)) >= 3 for t in TOPICS), timeout_s=60.0)
    future = start.call_async(Trigger.Request())
    assert spin_until(executor, future.done, timeout_s=10.0)
    assert future.result().success
    assert spin_until(executor, lambda: sim.poll() is not None
                      and probe.complete(n, observers=OBSERVERS), timeout_s=120.0), \
        (tmp_path / "sim.log").read_text()[-2000:]
    assert sim.returncode == 0
    # Grace for the last messages to reach the recorders (they are checked to the count).
    spin_until(executor, lambda: False, timeout_s=1.0)
    rec_int.send_signal(signal.SIGINT)
    rec_term.send_signal(signal.SIGTERM)
    for p in (ctrl, ekf, mo):
        p.send_signal(signal.SIGINT)
    for p, log_name in ((rec_int, "recorder_int"), (rec_term, "recorder_term"),
                        (ctrl, "controller"), (ekf, "ekf"), (mo, "mo")):
        assert p.wait(timeout=20) == 0, (tmp_path / f"{log_name}.log").read_text()[-3000:]

    log, settings = runner_log(SCENARIO, n)
    write_run_bag(log, tmp_path / "runner_bag", config_yaml_text(settings))
    theirs = analyze_bag(tmp_path / "runner_bag")
    for name in ("bag_int", "bag_term"):
        bag = read_bag(tmp_path / name, strict=True)
        for topic in TOPICS:
            assert bag.counts[topic] == EVERY.get(topic, lambda n: n)(n), (name, topic)
        js = bag.topics[Topics.JOINT_STATES]
        np.testing.assert_array_equal(js.position, log.q)
        np.testing.assert_array_equal(js.velocity, log.qd)
        for prefix in OBSERVERS:
            est = bag.topics[Topics.estimate_torques(prefix)]
            np.testing.assert_array_equal(est.effort, log.estimates[prefix][0])
        np.testing.assert_array_equal(bag.topics[Topics.TRUTH_TORQUES].effort, log.truth_tau)
        ours = analyze_bag(bag)
        for prefix in OBSERVERS:
            assert ours["observers"][prefix] == theirs["observers"][prefix]
        assert [h["actual"] for h in ours["holds"]] == [h["actual"] for h in theirs["holds"]]
        assert len(ours["holds"]) == 1
