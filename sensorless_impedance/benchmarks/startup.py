"""Start-up time of each node: from the process's spawn to its first output message.

``sensorless-impedance benchmark --startup [--json]``. For each executable measured, a fresh
copy of the package (a new install tree, as after ``colcon build``: no byte code; the kernel
cache is looked up by content, :mod:`..core.kernel_cache`) is started twice, in realtime mode,
against the rest of the graph already running from the installed package:

- ``cold_start_s``: its first start from the fresh tree;
- ``warm_start_s``: the next start of the same tree (byte code written, files in the page cache).

``cold_cpu_s`` / ``warm_cpu_s`` are the CPU seconds (user + system) the process used until
then: on a machine shared with other work the wall time grows with the load, the CPU time much
less. The first output is what the node is for: panda_sim's first /joint_states, the controller's
first /effort_command, the EKF's first wrench estimate, bringup's first /effort_command. A
probe node in this process receives it; the time is this process's monotonic clock at its
callback minus the one read just before the spawn. The result also says whether every kernel
was in the cache before the runs (``kernels_cached``; if not, a cold start includes compiling
them, and the nodes' logs say so).

A start includes the discovery of the running graph: the measured node receives the others'
first messages, and they receive its, once the participants have found each other, and a
participant joining a running graph waits up to one announcement period of the participants
already there (Fast DDS's default: 3 s). Every process of the benchmark (the probe, the rest of
the graph, the measured node) runs with the profile the executables choose
(:func:`..nodes.launcher.default_dds_profile`: the package's ``config/fastdds_discovery.xml``,
0.5 s, unless the environment names one), or with ``--dds-profile FILE``, or with Fast DDS's own
configuration (``--dds-profile none``); the result's ``dds_profile`` says which.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sensorless_impedance.core import kernel_cache
from sensorless_impedance.core.conventions import OBSERVER_PREFIX, Topics
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.nodes import launcher
from sensorless_impedance.nodes.domains import held_domain_id
from sensorless_impedance.nodes.launcher import DDS_PROFILE_ENV

#: Executable (an entry point of :mod:`..nodes.launcher`) -> the topic of its first output.
MEASURED = {
    "panda_sim": Topics.JOINT_STATES,
    "impedance_controller": Topics.EFFORT_COMMAND,
    "ekf_observer": Topics.estimate_wrench(OBSERVER_PREFIX["ekf"]),
    "bringup": Topics.EFFORT_COMMAND,
}
#: The rest of the graph each measured executable starts against (installed package).
SUPPORT = {
    "panda_sim": ("impedance_controller", "ekf_observer"),
    "impedance_controller": ("panda_sim", "ekf_observer"),
    "ekf_observer": ("panda_sim", "impedance_controller"),
    "bringup": (),
}
_TIMEOUT_S = 180.0  # longest wait for a first output (a start that compiles every kernel) [s]
_SETTLE_S = 3.0  # wall time the support graph runs before a measured start [s]
_QUIET_S = 1.0  # silence on the measured topic before a start [s]


def _fresh_tree(root: Path) -> Path:
    """A copy of the installed package under ``root`` (sources only, no byte code)."""
    import sensorless_impedance

    src = Path(sensorless_impedance.__file__).parent
    dst = root / "site" / "sensorless_impedance"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copytree(config_dir(), dst.parent / "config")  # where the package looks first
    return dst.parent


def _ros_args(mode: str = "realtime") -> list[str]:
    return ["--ros-args", "--params-file", str(config_dir() / "panda.yaml"),
            "-p", f"mode:={mode}", "-p", "use_sim_time:=false", "-p", "publish_clock:=false"]


def _bringup_args() -> list[str]:
    args = ["--ros-args", "--params-file", str(config_dir() / "panda.yaml"),
            "-p", "panda_sim:mode:=realtime", "-p", "panda_sim:publish_clock:=false"]
    for node in ("impedance_controller", "ekf_observer", "momentum_observer"):
        args += ["-p", f"{node}:mode:=realtime", "-p", f"{node}:use_sim_time:=false"]
    return args


class _FirstMessage:
    """A probe node: the monotonic time at which the first message of each topic arrived."""

    def __init__(self, context):
        from geometry_msgs.msg import WrenchStamped
        from rclpy.node import Node
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from sensorless_impedance.nodes import qos

        types = {Topics.JOINT_STATES: JointState, Topics.EFFORT_COMMAND: Float64MultiArray,
                 Topics.estimate_wrench(OBSERVER_PREFIX["ekf"]): WrenchStamped}
        self.node = Node("startup_probe", context=context)
        self.first: dict[str, float] = {}
        for topic, cls in types.items():
            self.node.create_subscription(
                cls, topic, lambda _m, t=topic: self.first.setdefault(t, time.monotonic()),
                qos.stream_qos("realtime"), raw=True)


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _quiet(topic: str, probe: _FirstMessage, executor) -> None:
    """Wait until ``topic`` has carried nothing for _QUIET_S (what an earlier process sent is
    delivered and forgotten), then forget its first message."""
    deadline = time.monotonic() + _TIMEOUT_S
    while time.monotonic() < deadline:
        probe.first.pop(topic, None)
        until = time.monotonic() + _QUIET_S
        while time.monotonic() < until and topic not in probe.first:
            executor.spin_once(timeout_sec=0.01)
        if topic not in probe.first:
            return
    raise RuntimeError(f"{topic} never went quiet: another publisher is on the domain")


def _cpu_s(pid: int) -> float | None:
    """User + system CPU time [s] a running process has used (Linux /proc), or None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _time_start(name: str, tree: Path, env: dict, probe: _FirstMessage, executor,
                logs: Path, tag: str) -> tuple[float | None, float | None]:
    """Seconds from the spawn of ``name`` (from ``tree``) to its first output, and the CPU
    seconds it used until then; (None, None) if none came within the timeout."""
    topic = MEASURED[name]
    args = _bringup_args() if name == "bringup" else _ros_args()
    run_env = {**env, "PYTHONPATH": os.pathsep.join(filter(None, (str(tree),
                                                                   env.get("PYTHONPATH"))))}
    run_env.pop("PYTHONDONTWRITEBYTECODE", None)  # a user's start writes its byte code
    _quiet(topic, probe, executor)
    t0 = time.monotonic()
    # what the console script (``ros2 run``) runs, from the fresh tree
    entry = f"import sys; from sensorless_impedance.nodes.launcher import {name} as main; " \
            "sys.exit(main())"
    proc = subprocess.Popen([sys.executable, "-c", entry, *args], env=run_env,
                            stdout=(logs / f"{name}_{tag}.log").open("w"),
                            stderr=subprocess.STDOUT)
    try:
        deadline = t0 + _TIMEOUT_S
        while topic not in probe.first and time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.005)
        if topic not in probe.first:
            return None, None
        return probe.first[topic] - t0, _cpu_s(proc.pid)
    finally:
        _stop([proc])


def run_startup_benchmark(nodes: tuple[str, ...] = tuple(MEASURED),
                          keep: str | None = None, dds_profile: str | None = None) -> dict:
    """Cold and warm start [s] of each of ``nodes`` (see the module docstring); ``dds_profile``:
    a Fast DDS XML profile for every process (default: the environment's)."""
    if dds_profile == "none":  # Fast DDS's own configuration in every process
        os.environ.pop(DDS_PROFILE_ENV, None)
        os.environ[launcher.DEFAULT_PROFILE_ENV] = "none"
    elif dds_profile is not None:
        if not Path(dds_profile).is_file():
            raise FileNotFoundError(f"--dds-profile: no such file {dds_profile}")
        # read by Fast DDS at this process's first participant (the probe's, below)
        os.environ[DDS_PROFILE_ENV] = str(Path(dds_profile).resolve())
    else:  # what the executables do: the package's profile unless the user has one
        launcher.default_dds_profile()
    import rclpy

    from sensorless_impedance.nodes.runtime import make_executor


    cached = not kernel_cache.uncached()
    result = {"cold_start_s": {}, "warm_start_s": {}, "cold_cpu_s": {}, "warm_cpu_s": {},
              "first_output": {}, "load_average": os.getloadavg()[0], "cpus": os.cpu_count(),
              "kernels_cached": cached, "kernel_cache": str(kernel_cache.cache_root()),
              "dds_profile": os.environ.get(DDS_PROFILE_ENV) or None}
    bin_dir = Path(sys.executable).parent
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="startup_"))
    work.mkdir(parents=True, exist_ok=True)
    with held_domain_id(range(30, 100)) as domain:
        env = {**os.environ, "ROS_DOMAIN_ID": str(domain),
               "ROS_AUTOMATIC_DISCOVERY_RANGE": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE",
                                                               "LOCALHOST")}
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain)
        executor = make_executor(context)
        probe = _FirstMessage(context)
        executor.add_node(probe.node)
        try:
            for name in nodes:
                support = [subprocess.Popen([str(bin_dir / s), *_ros_args()], env=env,
                                            stdout=(work / f"support_{name}_{s}.log").open("w"),
                                            stderr=subprocess.STDOUT) for s in SUPPORT[name]]
                try:
                    settle = time.monotonic() + _SETTLE_S
                    while time.monotonic() < settle:
                        executor.spin_once(timeout_sec=0.01)
                    tree = _fresh_tree(work / name)
                    result["first_output"][name] = MEASURED[name]
                    for tag in ("cold", "warm"):
                        wall, cpu = _time_start(name, tree, env, probe, executor, work, tag)
                        result[f"{tag}_start_s"][name] = wall
                        result[f"{tag}_cpu_s"][name] = cpu
                finally:
                    _stop(support)
        finally:
            executor.remove_node(probe.node)
            probe.node.destroy_node()
            executor.shutdown()
            context.try_shutdown()
            if not keep:
                shutil.rmtree(work, ignore_errors=True)
    return result


def format_startup_benchmark(result: dict) -> str:
    """The result as a table."""
    def fmt(v):
        return "  none" if v is None else f"{v:6.2f}"

    lines = [f"{'node':22s} {'cold [s]':>9s} {'warm [s]':>9s} {'cold CPU':>9s} {'warm CPU':>9s}"
             "  first output", "-" * 96]
    for name, topic in result["first_output"].items():
        lines.append(f"{name:22s} " + " ".join(
            f"{fmt(result[k][name]):>9s}" for k in ("cold_start_s", "warm_start_s",
                                                     "cold_cpu_s", "warm_cpu_s")) + f"  {topic}")
    lines.append(f"load average at the start {result['load_average']:.1f} on {result['cpus']} "
                 "CPUs (wall times grow with it; CPU times much less)")
    lines.append(f"kernels in the cache before the runs: {result['kernels_cached']} "
                 f"({result['kernel_cache']})")
    lines.append(f"Fast DDS profile of every process: {result['dds_profile'] or 'none'}")
    return "\n".join(lines)
