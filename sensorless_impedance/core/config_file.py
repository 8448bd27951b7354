"""The deployment file ``config/panda.yaml``: every node's parameters in ROS 2 params format.

    impedance_controller:
      ros__parameters:
        stiffness: [...]

The same file is loaded by ``ros2 run ... --ros-args --params-file`` and by the ROS-free
runner. Sections map to the core's parameter groups (:data:`NODE_GROUPS`); keys that only a
node uses (topic names, modes) are listed in :data:`NODE_ONLY_PARAMS` (validated here, not
returned to the runner). The recorder has node-only parameters and no core group. The nodes that
follow the plant's /clock get ``use_sim_time: true`` (:data:`SIM_TIME_NODES`): rclpy's own default
is false, and this file describes the simulated deployment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .conventions import OBSERVER_PREFIX, Topics
from .params import SPECS, ParamSpec, validate

#: Node name -> core parameter group.
NODE_GROUPS: dict[str, str] = {
    "impedance_controller": "controller",
    "ekf_observer": "ekf",
    "ekf_commanded_torque_observer": "ekf_commanded",
    "momentum_observer": "momentum",
    "panda_sim": "plant",
}

@dataclass(frozen=True)
class StringListSpec(ParamSpec):
    """A parameter holding a non-empty list of strings (a ROS ``string[]``); ``default`` a tuple."""

    def validate(self, value: Any) -> tuple[str, ...]:
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
            raise ValueError(f"{self.name}: expected a list of strings, got {value!r}")
        out = tuple(value)
        if not out:
            raise ValueError(f"{self.name}: expected at least one string")
        for i, v in enumerate(out):
            if not isinstance(v, str):
                raise ValueError(f"{self.name}[{i}]: expected a string, got {v!r}")
        return out


_MODE_HELP = (
    "delivery of the 1 kHz streams: 'lockstep' (reliable, deep, transient-local queues; the plant "
    "steps only once the command and the observers' estimates of the sample are in, so a run is "
    "deterministic) or 'realtime' (best-effort keep-last; the plant steps at 1 kHz wall clock). "
    "Set the same mode on every node")


_OBSERVER_HELP = ("which observer this node runs: " + ", ".join(
    f"'{k}' (publishes under /{v}/)" for k, v in OBSERVER_PREFIX.items()))


def _mode() -> ParamSpec:
    return ParamSpec("mode", "lockstep", _MODE_HELP, read_only=True,
                     choices=("lockstep", "realtime"))


def _stats_file(what: str) -> ParamSpec:
    return ParamSpec("stats_file", "",
                     f"numpy .npz file written at shutdown with {what} (monotonic-clock ns, for "
                     "`sensorless-impedance benchmark --graph`); '' for none", read_only=True)


#: The controller's default translational stiffness [N/m] (the visualizer's F/K).
_TRANSLATIONAL_STIFFNESS = tuple(
    next(spec.default for spec in SPECS["controller"] if spec.name == "stiffness")[:3])

#: Every topic of the table a recorder records by default.
RECORDED_TOPICS: tuple[str, ...] = (
    Topics.CLOCK, Topics.JOINT_STATES, Topics.EFFORT_COMMAND, Topics.REFERENCE,
    Topics.CURRENT_POSE, Topics.EQUILIBRIUM_POSE, Topics.TRUTH_TORQUES, Topics.TRUTH_WRENCH,
    Topics.APPLY_WRENCH,
    *(t for prefix in OBSERVER_PREFIX.values()
      for t in (Topics.estimate_torques(prefix), Topics.estimate_wrench(prefix))),
    *(Topics.diagnostics(prefix) for kind, prefix in OBSERVER_PREFIX.items()
      if kind != "momentum"),
    Topics.ROBOT_DESCRIPTION, Topics.MARKERS, Topics.TCP_DISPLACEMENT,
    Topics.FORCE_OVER_STIFFNESS,
)

def _max_gap() -> ParamSpec:
    return ParamSpec("max_joint_state_gap", 5,
                     "a joint state stamped more than this many samples (1 ms each) after the "
                     "last valid one is refused as a gap (a filter restarts at the next one; a "
                     "single lost best-effort sample is not a gap) [samples]", 1, 100000,
                     read_only=True)


def _nis_specs() -> tuple[ParamSpec, ...]:
    """The EKF health monitor's (core.safety.EkfHealth) and the filter's diagnostics topic."""
    return (
        ParamSpec("diagnostics_period", 10,
                  "publish ~/diagnostics (innovation norms and NIS of that step) every this "
                  "many filter steps; 1: every step. The health monitor checks every step "
                  "whatever this is. Default 10 (100 Hz), which keeps a 1 kHz publication off "
                  "the observer's cycle [steps]",
                  1, 100000, read_only=True),
        ParamSpec("nis_window", 100, "samples of the windowed NIS divergence test [samples]",
                  10, 100000, read_only=True),
        ParamSpec("nis_false_alarm", 1e-6, "false-alarm probability per window of the "
                  "chi-square bound on the windowed NIS of a consistent filter [-]", 1e-15, 0.5,
                  read_only=True),
        ParamSpec("nis_scale", 3.0, "allowance for model mismatch: divergence is declared above "
                  "this times the chi-square bound [-]", 1.0, 1e6, read_only=True),
    )


#: Parameters that exist only on a node (declared there), not in the core groups.
NODE_ONLY_PARAMS: dict[str, tuple[ParamSpec, ...]] = {
    "impedance_controller": (
        _mode(),
        ParamSpec("wrench_topic", Topics.estimate_wrench(OBSERVER_PREFIX["ekf"]),
                  "WrenchStamped topic of the external wrench estimate that closes the impedance "
                  "loop (base frame, at the TCP); '' for none (stiff position control)",
                  read_only=True),
        _stats_file("the controller's per-cycle times (joint state received, command "
                    "published, wrench estimate received)"),
        ParamSpec("autostart", True,
                  "configure and activate the (lifecycle-managed) controller at start-up, as in "
                  "simulation; false: it waits unconfigured for `ros2 lifecycle set "
                  "/impedance_controller configure` and `activate` (a robot's operator)",
                  read_only=True),
        ParamSpec("stale_wrench_samples", 5,
                  "a wrench estimate older than this many samples (1 ms each, of the joint "
                  "states' time) is stale: the controller uses zero wrench (stiff position hold) "
                  "[samples]", 1, 100000, read_only=True),
        ParamSpec("wrench_ramp_time", 0.1,
                  "time over which a wrench estimate that is valid again is ramped in [s]",
                  0.0, 10.0, read_only=True),
        _max_gap(),
        ParamSpec("stale_joint_state_samples", 20,
                  "no valid joint state for this many samples (1 ms each, of the node's clock, "
                  "/clock with use_sim_time): the controller reports it is not commanding "
                  "[samples]", 1, 100000, read_only=True),
        ParamSpec("max_wrench_force", 150.0,
                  "estimated force above which the controller yields no further (the wrench "
                  "is scaled down to it) and reports (ISO/TS 15066 transient contact) [N]",
                  1.0, 1e4),
        ParamSpec("max_wrench_force_rate", 5000.0,
                  "fastest change of the estimated force the controller follows (a faster step "
                  "is followed as a ramp at this rate); 0: no bound. Default: 50x the fastest "
                  "scripted push (~100 N/s) and 2x the fastest sample-to-sample change of any "
                  "observer's estimate in the scenarios (~2200 N/s, noise included) [N/s]",
                  0.0, 1e7, read_only=True),
        ParamSpec("max_wrench_torque_rate", 1000.0,
                  "fastest change of the estimated torque about the TCP the controller follows; "
                  "0: no bound. Default: ~3x the fastest change of any observer's estimate in "
                  "the scenarios (~350 Nm/s, noise included) [Nm/s]", 0.0, 1e6, read_only=True),
        ParamSpec("max_equilibrium_step", 0.1,
                  "largest move of the equilibrium position taken at once [m]", 0.0, 10.0,
                  read_only=True),
        ParamSpec("max_equilibrium_rotation", 0.5,
                  "largest rotation of the equilibrium taken at once [rad]", 0.0, 3.1416,
                  read_only=True),
        ParamSpec("equilibrium_policy", "refuse",
                  "an equilibrium pose beyond max_equilibrium_step/rotation: 'refuse' it, or "
                  "'approach' it at equilibrium_speed/angular_speed", read_only=True,
                  choices=("refuse", "approach")),
        ParamSpec("equilibrium_speed", 0.05,
                  "speed of the equilibrium approaching a far target [m/s]", 1e-4, 2.0,
                  read_only=True),
        ParamSpec("equilibrium_angular_speed", 0.25,
                  "angular speed of the equilibrium approaching a far target [rad/s]", 1e-4, 5.0,
                  read_only=True),
    ),
    "ekf_observer": (
        ParamSpec("observer", "ekf", _OBSERVER_HELP, read_only=True,
                  choices=tuple(OBSERVER_PREFIX)),
        _mode(),
        ParamSpec("controller_node", "/impedance_controller",
                  "node whose kp, kd, ki the EKF's model follows (read at start, then from "
                  "/parameter_events); '' to use the default gains of core/params.py",
                  read_only=True),
        ParamSpec("process_on_reference", "auto",
                  "realtime mode: process joint state k when the controller's reference of k "
                  "arrives (published right after the command for k, so in one process after "
                  "the plant's receipt of it) instead of at once: 'always', 'never', or 'auto': "
                  "when the controller_node shares this node's executor (one process, e.g. "
                  "bringup), else not. In one executor this keeps the filter's step from "
                  "running between the controller's command and the plant's receipt of it; in "
                  "separate processes it would only delay the estimate. The estimates are the "
                  "same either way. Ignored in lockstep", read_only=True,
                  choices=("auto", "always", "never")),
        _max_gap(),
        *_nis_specs(),
    ),
    "ekf_commanded_torque_observer": (
        ParamSpec("observer", "ekf_commanded_torque", _OBSERVER_HELP, read_only=True,
                  choices=tuple(OBSERVER_PREFIX)),
        _mode(),
        _max_gap(),
        *_nis_specs(),
    ),
    "momentum_observer": (
        ParamSpec("observer", "momentum", _OBSERVER_HELP, read_only=True,
                  choices=tuple(OBSERVER_PREFIX)),
        _mode(),
        _max_gap(),
    ),
    "panda_sim": (
        _mode(),
        ParamSpec("scenario", "paper",
                  "the scripted operator: a scenario name (config/scenarios), a YAML file, or "
                  "'none' (no operator; push with /panda_sim/apply_wrench)", read_only=True),
        ParamSpec("duration", 0.0,
                  "simulated time to run [s]; 0: the scenario's duration (without a scenario: "
                  "until stopped)", 0.0, 1e6, read_only=True),
        ParamSpec("publish_clock", True,
                  "publish /clock (the simulated time t_k, before joint state k) for the nodes "
                  "on use_sim_time. Realtime: false when every node runs on the wall clock, as "
                  "with a robot, which publishes no /clock: one 1 kHz publication less on the "
                  "plant's cycle. Lockstep needs it "
                  "(its nodes follow /clock): false is refused there", read_only=True),
        ParamSpec("publish_ground_truth", True,
                  "publish /panda_sim/external_joint_torques and "
                  "/panda_sim/external_wrench_in_base_frame"),
        ParamSpec("apply_wrench_duration", 0.0,
                  "how long a wrench received on /panda_sim/apply_wrench is applied [s]; 0: until "
                  "the next message", 0.0, 1e4),
        ParamSpec("max_missed_cycles", 20,
                  "realtime: consecutive cycles without a fresh command after which the plant "
                  "raises communication_constraints_violation (brakes, ignores commands until "
                  "~/error_recovery) [cycles]", 1, 1000000, read_only=True),
        ParamSpec("joint_limit_margin", 0.0,
                  "distance inside libfranka's joint position limits at which the plant raises "
                  "joint_position_limits_violation (brakes, ignores commands until "
                  "~/error_recovery; joint_velocity_violation above the velocity limits); 0: at "
                  "the limits, as a Panda [rad]", 0.0, 0.5, read_only=True),
        _stats_file("the per-cycle times of the plant (joint state published, command "
                    "received, tick)"),
        StringListSpec("lockstep_observers", (OBSERVER_PREFIX["ekf"],),
                       "observers (topic prefixes) whose estimate of sample k the plant waits for "
                       "in lockstep before stepping; empty entries are ignored, [''] waits for "
                       "none", read_only=True),
        ParamSpec("autostart", True,
                  "start stepping once the controller (and the lockstep observers) are "
                  "connected; false: wait for the ~/start service (std_srvs/Trigger)",
                  read_only=True),
        ParamSpec("autostart_subscribers", 1,
                  "with autostart: the /joint_states subscribers to wait for (e.g. 3: the "
                  "controller, the EKF and a recorder), so that no endpoint joins the running "
                  "loop: a subscriber that matches during a realtime run can stall the plant's "
                  "publication for up to ~330 ms (docs/late_joiners.md) [subscribers]", 1, 100,
                  read_only=True),
        ParamSpec("autostart_delay", 0.0,
                  "with autostart: wall time to wait once connected before the first sample, "
                  "for the discovery of the matched endpoints to settle [s]", 0.0, 60.0,
                  read_only=True),
        ParamSpec("exit_when_done", False,
                  "end the process when the run's duration is reached", read_only=True),
    ),
    "recorder": (
        ParamSpec("output", "",
                  "bag directory to create (refused if not empty); '' for "
                  "rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory", read_only=True),
        StringListSpec("topics", RECORDED_TOPICS,
                       "topics to record (each subscribed once a publisher appears, with that "
                       "publisher's reliability and durability)", read_only=True),
        ParamSpec("compression", "zstd", "MCAP chunk compression", read_only=True,
                  choices=("zstd", "lz4", "none")),
        ParamSpec("chunk_size", 768 * 1024,
                  "uncompressed size at which an MCAP chunk is closed and written (after a "
                  "SIGKILL the file is readable up to the last chunk written; smaller loses less) "
                  "[bytes]", 1024, 1 << 30, read_only=True),
        ParamSpec("queue_capacity", 100_000,
                  "messages received and not yet written that the recorder holds (the default: "
                  "10 s of the graph's ~10 kHz, ~45 MB); when it is full new messages are dropped, "
                  "counted per topic and reported [messages]", 1, 100_000_000, read_only=True),
    ),
    "visualizer": (
        _mode(),
        ParamSpec("rate", 30.0,
                  "publication rate of the markers and the compliance check, on the node's "
                  "clock (the plant's /clock with use_sim_time) [Hz]", 1.0, 100.0,
                  read_only=True),
        ParamSpec("mesh_uris", "file",
                  "mesh URIs of the link markers and /robot_description: 'file' (absolute "
                  "file:// URIs of example-robot-data's meshes on this machine) or 'package' "
                  "(package://example-robot-data/..., resolved by the viewer's ROS package path)",
                  read_only=True, choices=("file", "package")),
        StringListSpec("observers", tuple(OBSERVER_PREFIX.values()),
                       "topic prefixes of the observers whose estimated wrench is drawn",
                       read_only=True),
        ParamSpec("stiffness", _TRANSLATIONAL_STIFFNESS,
                  "translational stiffness of the impedance law, for F/K (set it to the "
                  "controller's) [N/m]", 1.0, 1.0e6, length=3),
    ),
}

#: Nodes that take their time from the plant's /clock in this deployment.
SIM_TIME_NODES: tuple[str, ...] = ("impedance_controller", "ekf_observer",
                                   "ekf_commanded_torque_observer", "momentum_observer",
                                   "recorder", "visualizer")


def node_specs(node: str) -> tuple[ParamSpec, ...]:
    """Every parameter spec of a node's section: its core group's, then its node-only ones."""
    group = NODE_GROUPS.get(node)
    return (SPECS[group] if group is not None else ()) + NODE_ONLY_PARAMS[node]


def section_specs(node: str) -> tuple[ParamSpec, ...]:
    """Every parameter a params file's section may set: :func:`node_specs` and the node's
    driver parameters (:data:`.joint_map.DRIVER_SPECS`), or the stand-in driver's
    (``franka_standin``)."""
    from .joint_map import STANDIN_SPECS, driver_specs  # joint_map imports this module

    if node == "franka_standin":
        return STANDIN_SPECS
    return node_specs(node) + driver_specs(node)


def _format_value(v: Any) -> str:
    if isinstance(v, tuple):
        return "[" + ", ".join(_format_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        r = repr(v)
        if "e" in r and "." not in r.split("e")[0]:
            # YAML 1.1 (PyYAML, ROS) reads 6e-05 as a string; 6.0e-05 is a float.
            m, e = r.split("e")
            r = f"{m}.0e{e}"
        return r
    if isinstance(v, str):
        return f'"{v}"'
    return str(v)


def params_file_text() -> str:
    """The text of config/panda.yaml generated from the specs' defaults (with descriptions)."""
    lines = [
        "# Parameters of every node of sensorless_impedance, in ROS 2 params-file format:",
        "#   ros2 run sensorless_impedance NODE --ros-args --params-file config/panda.yaml",
        "# The values equal the code's defaults (sensorless_impedance/core/params.py; "
        "a test checks",
        "# it). Regenerate with: sensorless-impedance params-file > config/panda.yaml",
        "",
    ]
    for node in NODE_ONLY_PARAMS:
        lines.append(f"{node}:")
        lines.append("  ros__parameters:")
        if node in SIM_TIME_NODES:
            lines.append("    # take the time from the plant's /clock (rclpy's default: false)")
            lines.append("    use_sim_time: true")
        for spec in section_specs(node):
            ro = " (read-only)" if spec.read_only else ""
            lines.append(f"    # {spec.description}{ro}")
            lines.append(f"    {spec.name}: {_format_value(spec.default)}")
        lines.append("")
    return "\n".join(lines)


#: PyYAML's safe loader, LibYAML's (C) where PyYAML has it: several times faster on a params
#: file, which every replay and every trial of a study reads.
YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def parse_yaml(text: str):
    """(the document's data, its node tree) of a YAML text, from one parse; raises
    ``yaml.YAMLError`` with the problem's mark."""
    loader = YAML_LOADER(text)
    try:
        root = loader.get_single_node()
        return (loader.construct_document(root) if root is not None else None), root
    finally:
        loader.dispose()


def _key_lines(root) -> dict[tuple[str, str], int]:
    """(node, parameter) -> 1-based line of the parameter's key in a params file's node tree."""
    out: dict[tuple[str, str], int] = {}
    if not isinstance(root, yaml.MappingNode):
        return out
    for node_key, section in root.value:
        if not isinstance(section, yaml.MappingNode):
            continue
        for ros_key, params in section.value:
            if ros_key.value == "ros__parameters" and isinstance(params, yaml.MappingNode):
                for k, _ in params.value:
                    out[(node_key.value, k.value)] = k.start_mark.line + 1
    return out


def load_params_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """Validated values per core group ({'controller': {...}, ...}) from a params file.

    Missing sections or keys keep the defaults. Raises FileNotFoundError naming a missing
    file and ValueError naming the file, line, node and parameter of any problem.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"parameter file {path} does not exist")
    text = path.read_text()
    try:
        data, root = parse_yaml(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise ValueError(f"{where}: not valid YAML: {getattr(e, 'problem', e)}") from None
    lines = _key_lines(root)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of node names, got {type(data).__name__}")
    out: dict[str, dict[str, Any]] = {}
    for node, section in data.items():
        known = [*NODE_ONLY_PARAMS, "franka_standin"]
        if node not in known:
            raise ValueError(f"{path}: unknown node {node!r} (known: {sorted(known)})")
        if not isinstance(section, dict) or not isinstance(section.get("ros__parameters"), dict):
            raise ValueError(f"{path}: {node}: expected a 'ros__parameters' mapping")
        values = dict(section["ros__parameters"])
        values.pop("use_sim_time", None)
        group = NODE_GROUPS.get(node)
        extras = {spec.name: spec for spec in section_specs(node)
                  if group is None or spec not in SPECS[group]}
        for key, value in values.items():  # one by one, to name the line of a bad value
            line = lines.get((node, key))
            where = f"{path}:{line}: {node}" if line else f"{path}: {node}"
            if key in extras:
                validate((extras[key],), {key: value}, where=where)
            elif group is None:
                raise ValueError(f"{where}: unknown parameter {key!r} "
                                 f"(known: {sorted(extras)})")
            else:
                validate(SPECS[group], {key: value}, where=where)
        if group is None:
            continue
        values = {k: v for k, v in values.items() if k not in extras}
        out[group] = values
    return out
