"""SIGINT and SIGTERM stop every executable cleanly mid-run, in lockstep and in realtime: exit
code 0, the controller's last act is to stop commanding, and no error, FATAL, traceback or
exception line in any log (rclpy's own handlers shut the context down while timers still
published: "Failed to publish: publisher's context is invalid").

Each round runs one graph of separate processes (panda_sim, impedance_controller, ekf_observer,
recorder) on the test's domain and one bringup (every node in one process, with a recorder) on a
second domain, lets them run, then sends the round's signal to all five at once. Rounds
alternate SIGINT and SIGTERM; ``$SENSORLESS_IMPEDANCE_STOP_ROUNDS`` rounds per mode, 20 by
default (each executable stopped ten times by each signal in each mode; fewer for a quick
check). A round costs the start-up of five processes side by side and a few seconds of run.

Before the signal, a log may hold the run's own fault reports (in realtime on a loaded machine
late cycles can trip a reflex, docs/performance.md): there only crash signs count (FATAL,
traceback, exception, segmentation fault). From the process's own "SIGINT: stopping" (or
SIGTERM) line on, which every log must have, any error line is a failure.

The fault reports that a stopping neighbour would provoke (panda_sim's communication reflex
when the controller's commands stop first, the controller's "no valid joint state" when the
plant stops first) are legitimate errors of the graph, not of the stop: the graph runs with
``max_missed_cycles`` and ``stale_joint_state_samples`` beyond the test's duration, so that any
error line left is the stop's.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy
from rosgraph_utils import Probe, spin_until

from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.nodes.domains import held_domain_id
from sensorless_impedance.nodes.runtime import make_executor

BIN = Path(sys.executable).parent
ROUNDS = int(os.environ.get("SENSORLESS_IMPEDANCE_STOP_ROUNDS", "20"))
#: Samples every stream has carried before the signal (mid-run) [samples].
RUNNING = 300
#: What a process never logs: a crash or an exception in a callback.
CRASH = re.compile(r"\[FATAL\]|Traceback|Exception|Segmentation|context is invalid|core dumped",
                   re.IGNORECASE)
#: What a clean stop never logs, from the line that says it is stopping on.
BAD = re.compile(r"\[(ERROR|FATAL)\]|error|" + CRASH.pattern, re.IGNORECASE)
#: Far beyond a round: the neighbours' stop raises no fault report (see the module docstring).
QUIET = ("-p", "max_missed_cycles:=1000000")
QUIET_CONTROLLER = ("-p", "stale_joint_state_samples:=100000")


def _start(name: str, log: Path, env: dict, *ros_args: str) -> subprocess.Popen:
    exe = BIN / name
    if not exe.is_file():
        pytest.skip(f"{exe} is not installed (bash scripts/setup_venv.sh installs it)")
    cmd = [str(exe)] + ([] if name != "bringup" else ["--record", str(log.with_suffix(""))]) + [
        "--ros-args", "--params-file", str(config_dir() / "panda.yaml"), *ros_args]
    return subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env)


@pytest.fixture
def second_domain(ros_domain):
    """A second ROS_DOMAIN_ID (for bringup), and a probe context on it."""
    with held_domain_id(d for d in range(30, 100) if d != ros_domain) as domain:
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain)
        executor = make_executor(context)
        probe = Probe(context, "realtime")
        executor.add_node(probe)
        yield domain, executor, probe
        executor.remove_node(probe)
        probe.destroy_node()
        executor.shutdown()
        context.try_shutdown()


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_sigint_and_sigterm_stop_every_executable_cleanly(mode, ros_context, executor, nodes,
                                                         second_domain, tmp_path):
    domain_b, executor_b, probe_b = second_domain
    probe = nodes.add(Probe(ros_context, mode))
    m = ("-p", f"mode:={mode}")
    env_a = os.environ.copy()
    env_b = {**env_a, "ROS_DOMAIN_ID": str(domain_b)}
    failures = []
    for r in range(ROUNDS):
        sig = signal.SIGINT if r % 2 == 0 else signal.SIGTERM
        d = tmp_path / f"round{r}"
        d.mkdir()
        for p in (probe, probe_b):
            p.js.clear()
            p.commands.clear()
            p.est_wrench.clear()
        procs = {
            "panda_sim": _start("panda_sim", d / "panda_sim.log", env_a, *m, *QUIET),
            "impedance_controller": _start("impedance_controller", d / "controller.log",
                                           env_a, *m, *QUIET_CONTROLLER),
            "ekf_observer": _start("ekf_observer", d / "ekf.log", env_a, *m),
            "recorder": _start("recorder", d / "recorder.log", env_a, *m,
                               "-p", f"output:={d / 'bag'}"),
            "bringup": _start("bringup", d / "bringup.log", env_b,
                              "-p", f"panda_sim:mode:={mode}",
                              "-p", "panda_sim:max_missed_cycles:=1000000",
                              *[a for n in ("impedance_controller", "ekf_observer",
                                            "momentum_observer", "recorder")
                                for a in ("-p", f"{n}:mode:={mode}")],
                              "-p", "impedance_controller:stale_joint_state_samples:=100000"),
        }
        try:
            running = spin_until(executor, lambda: len(probe.commands) >= RUNNING
                                 and len(probe.est_wrench["ekf_observer"]) >= RUNNING
                                 and any(i.node_name == "recorder" for i in
                                         probe.get_subscriptions_info_by_topic("/joint_states")),
                                 timeout_s=120.0)
            running_b = spin_until(executor_b, lambda: len(probe_b.commands) >= RUNNING,
                                   timeout_s=120.0)
            assert running and running_b, f"round {r}: the graphs did not run: " + "".join(
                f"\n--- {n}\n{_log(d, n)[-1500:]}" for n in procs)
            for p in procs.values():
                p.send_signal(sig)
            for name, p in procs.items():
                try:
                    code = p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    code = "timeout"
                text = _log(d, name)
                lines = text.splitlines()
                at = next((i for i, line in enumerate(lines)
                           if f"{sig.name}: stopping" in line), None)
                bad = [line for line in lines[:at] if CRASH.search(line)] + (
                    ["(no stop line)"] if at is None else
                    [line for line in lines[at:] if BAD.search(line)])
                if code != 0 or bad:
                    failures.append(f"round {r} {sig.name} {name}: exit {code}, "
                                    f"{bad[:3]}\n{text[-1500:]}")
            controller = _log(d, "impedance_controller")
            assert "deactivated: not commanding" in controller, controller[-1500:]
            both = _log(d, "bringup")
            stop = both.find("deactivated: not commanding")
            assert stop >= 0 and "closed" in both[stop:], both[-2000:]  # then the recorder
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait(timeout=10)
    assert not failures, "\n\n".join(failures[:5])


def _log(d: Path, name: str) -> str:
    file = {"impedance_controller": "controller", "ekf_observer": "ekf"}.get(name, name)
    return (d / f"{file}.log").read_text(errors="replace")


#: Wall time from the spawn to the signal [s]: the process is importing or building its nodes
#: (the launcher installs the stop handlers within the first tenth of a second).
EARLY_SIGNAL_S = 0.6


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
@pytest.mark.parametrize("name", ["panda_sim", "impedance_controller", "ekf_observer"])
def test_a_signal_during_start_up_stops_at_once_with_exit_code_0(name, sig, ros_domain,
                                                                  tmp_path):
    """A signal while the executable still imports or builds its nodes ends it with exit code 0
    and no traceback (without the launcher's early handlers SIGTERM killed it with -15 and
    SIGINT printed a KeyboardInterrupt traceback)."""
    log = tmp_path / f"{name}.log"
    proc = _start(name, log, os.environ.copy(), "-p", "mode:=realtime")
    try:
        proc.wait(timeout=EARLY_SIGNAL_S)
    except subprocess.TimeoutExpired:
        pass
    assert proc.poll() is None, f"{name} ended before the signal:\n{log.read_text()}"
    proc.send_signal(sig)
    try:
        code = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
        code = "timeout"
    text = log.read_text(errors="replace")
    assert code == 0, f"{name} after {sig.name}: exit {code}\n{text[-1500:]}"
    assert not CRASH.search(text), text[-1500:]
