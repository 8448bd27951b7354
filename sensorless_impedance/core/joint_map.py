"""A robot driver's interface, ROS-free: its joint lists mapped onto the model's joints, the
torque an observer takes as applied, and the parameters that describe the driver.

A ros2_control driver (franka_ros2, mujoco_ros2_control, most arms) publishes its joint states
with the names in the hardware's interface order, often with extra joints (a gripper's fingers),
and takes efforts from a forward command controller (``effort_controllers/
JointGroupEffortController``) as one value per joint of that controller's ``joints`` list, in that
list's order. The model's joints and every 7-vector of this package are in URDF order
(:data:`.conventions.JOINT_NAMES`).

- :class:`JointMap`: where each model joint sits in a driver's joint list (by name; extra joints
  ignored; a missing model joint is refused naming it and the list's source).
- :class:`CommandOrder`: a torque (7,) in URDF order written in a command's joint order, and back.
- :class:`CommandedTorque`: the torque a robot applies for a command as published: the command,
  plus g(q) where the robot adds gravity itself (a Franka: its command excludes gravity).
- :data:`DRIVER_SPECS`: each node's parameters that describe the driver (topics, QoS, command
  order, the observers' applied-torque input, the one commander); the profiles in config/
  (franka_ros2.yaml, ros2_control_effort.yaml) set them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .config_file import StringListSpec
from .conventions import JOINT_NAMES, N_JOINTS, Topics
from .params import PLANT_SPECS, ParamSpec

#: Applied-torque inputs of an observer that takes the applied torque ('applied_torque_input').
APPLIED_TORQUE_INPUTS = ("effort", "command")
#: QoS choices of the driver's topics ('driver_qos'), see nodes/driver_interface.py.
DRIVER_QOS = ("stream", "reliable", "best_effort")


class DriverRefusal(ValueError):
    """Why a driver's message cannot be taken, with the kind of the refusal (``kind``, e.g.
    'names': a model joint missing; :meth:`.safety.JointStateGate.check_message` counts it so)."""

    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind = kind


class JointMap:
    """Where each model joint sits in a driver's joint list, by name.

    Args:
        source: what the lists come from, named in refusals (e.g. 'joint states on
            /joint_states').
        model_joints: the model's joint names in the order of its vectors (URDF order).

    The index array of the last list seen is kept: a driver sends the same list every sample.
    """

    def __init__(self, source: str, model_joints: Sequence[str] = JOINT_NAMES):
        self.source = source
        self.model_joints = tuple(model_joints)
        self._names: tuple[str, ...] | None = None
        self._index: np.ndarray | None = None

    def indices(self, names: Sequence[str]) -> np.ndarray:
        """(n_model,) positions in ``names`` of the model's joints, in the model's order.

        Raises:
            DriverRefusal: ('names') a model joint is not in ``names`` (named, with the list and
                the source), or is there twice.
        """
        if names is self._names or (self._names is not None and tuple(names) == self._names):
            return self._index
        names = tuple(names)
        missing = [j for j in self.model_joints if j not in names]
        if missing:
            raise DriverRefusal("names", f"{self.source}: no {', '.join(missing)} among the joints "
                             f"{list(names)} (the model's joints are {list(self.model_joints)})")
        twice = [j for j in self.model_joints if names.count(j) > 1]
        if twice:
            raise DriverRefusal("names", f"{self.source}: {', '.join(twice)} more than once in "
                                f"{list(names)}")
        self._index = np.array([names.index(j) for j in self.model_joints])
        self._names = names
        return self._index


class CommandOrder:
    """A torque command in a driver's joint order (``command_joints``), from and to URDF order.

    Args:
        command_joints: the joints of the command, in its order (a JointGroupEffortController's
            ``joints`` list); each model joint once, extra joints (commanded 0 Nm) allowed.
        model_joints: the model's joints (URDF order).

    Raises:
        ValueError: a model joint missing from ``command_joints`` or given twice.
    """

    def __init__(self, command_joints: Sequence[str], model_joints: Sequence[str] = JOINT_NAMES):
        self.command_joints = tuple(command_joints)
        index = JointMap("command_joints", model_joints).indices(self.command_joints)
        dup = sorted({j for j in self.command_joints if self.command_joints.count(j) > 1})
        if dup:
            raise ValueError(f"command_joints: {', '.join(dup)} more than once in "
                             f"{list(self.command_joints)}")
        self.size = len(self.command_joints)
        #: Position in the command of model joint i.
        self.index = index
        #: Whether the command's order is the model's (no permutation needed).
        self.identity = self.command_joints == tuple(model_joints)
        self._out = np.zeros(self.size)

    def to_command(self, tau: np.ndarray) -> np.ndarray:
        """The command (size,) [Nm] of a model torque tau (7,) [Nm] (URDF order); 0 for the
        command's joints the model does not have. The array is this object's buffer."""
        if self.identity:
            return tau
        self._out[self.index] = tau
        return self._out

    def from_command(self, command: np.ndarray) -> np.ndarray:
        """The model torque (7,) [Nm], URDF order, of a command (size,) [Nm] (a new array).

        Raises:
            ValueError: the command does not have ``size`` values.
        """
        if command.shape != (self.size,):
            raise ValueError(f"{command.size} values (expected {self.size}, one per "
                             f"command_joints entry)")
        return command[self.index].astype(float)


class CommandedTorque:
    """The torque the robot applies for the newest command as published: the command, plus
    g(q) where the robot adds gravity itself (``robot_adds_gravity``; a Franka's torque
    interface does), with g from the observer's model. The input of an observer that takes the
    applied torque when the joint state's effort is not that torque (or is absent).

    Args:
        model: the observer's robot model (its ``gravity(q)``).
        robot_adds_gravity: whether the robot adds g(q) to each command.

    Attributes:
        received: whether a command has come.
    """

    def __init__(self, model, robot_adds_gravity: bool):
        self.model = model
        self.robot_adds_gravity = robot_adds_gravity
        self.received = False
        self._tau = np.zeros(N_JOINTS)

    def command(self, tau: np.ndarray) -> None:
        """The newest command (7,) [Nm] in URDF order (as :meth:`CommandOrder.from_command`)."""
        self._tau[:] = tau
        self.received = True

    def applied(self, q: np.ndarray) -> np.ndarray:
        """The applied torque (7,) [Nm] at the measured q (7,) [rad]: the last command, plus
        g(q) where the robot adds it (a new array)."""
        if self.robot_adds_gravity:
            return self._tau + self.model.gravity(q)
        return self._tau.copy()


# --- the driver's parameters ----------------------------------------------------------------
def _joint_states_topic() -> ParamSpec:
    return ParamSpec("joint_states_topic", Topics.JOINT_STATES,
                     "sensor_msgs/JointState topic of the driver (ros2_control's "
                     "joint_state_broadcaster: /joint_states); the joints are taken by name, in "
                     "any order, extra joints ignored", read_only=True)


def _driver_qos() -> ParamSpec:
    return ParamSpec("driver_qos", "stream",
                     "QoS of the joint states and the commands: 'stream' (the mode's 1 kHz "
                     "profile: lockstep reliable transient-local, realtime best-effort keep-last "
                     "1), 'reliable' (RELIABLE, VOLATILE, keep-last 10: what ros2_control's "
                     "joint_state_broadcaster publishes and a JointGroupEffortController "
                     "subscribes) or 'best_effort' (BEST_EFFORT, VOLATILE, keep-last 1)",
                     read_only=True, choices=DRIVER_QOS)


def _command_topic(default: str = Topics.EFFORT_COMMAND) -> ParamSpec:
    return ParamSpec("command_topic", default,
                     "std_msgs/Float64MultiArray topic of the effort commands [Nm], one value per "
                     "command_joints entry (a JointGroupEffortController's /<name>/commands)",
                     read_only=True)


def _command_joints() -> StringListSpec:
    return StringListSpec("command_joints", JOINT_NAMES,
                          "joints of the effort command, in its order (the effort controller's "
                          "'joints' list): each model joint once; extra joints get 0 Nm",
                          read_only=True)


def _commander(what: str) -> ParamSpec:
    return ParamSpec("commander", "",
                     f"fully qualified name of the one node whose {what} are taken (e.g. "
                     "'/impedance_controller'); '' for the first publisher that matched. Another "
                     "publisher's are refused, naming it, until the commander leaves",
                     read_only=True)


def _driver_joint_names() -> StringListSpec:
    return StringListSpec("driver_joint_names", JOINT_NAMES,
                          "the driver's name of each model joint, in URDF order (panda_joint1 .. "
                          "panda_joint7; an FR3's driver says fr3_joint1 .. fr3_joint7); "
                          "joint states and command_joints use these names", read_only=True)


#: The interface order of the stand-in driver's joint states (nodes/franka_standin.py): the finger
#: joints first, then the arm's joints, an order other than the URDF's.
STANDIN_JOINT_STATE_NAMES: tuple[str, ...] = (
    "panda_finger_joint1", "panda_finger_joint2", *JOINT_NAMES)

DRIVER_SPECS: dict[str, tuple[ParamSpec, ...]] = {
    "impedance_controller": (
        _joint_states_topic(), _driver_qos(), _driver_joint_names(), _command_topic(),
        _command_joints(),
        ParamSpec("wrench_publisher", "",
                  "fully qualified name of the node whose estimates on wrench_topic are taken; "
                  "'' for the node named by the topic's first segment (e.g. /ekf_observer for "
                  "/ekf_observer/external_wrench_in_base_frame). Another publisher's are "
                  "refused, naming it", read_only=True),
    ),
    "observer": (
        _joint_states_topic(), _driver_qos(), _driver_joint_names(),
        ParamSpec("applied_torque_input", "effort",
                  "observers that take the applied torque (momentum, ekf_commanded_torque): "
                  "'effort', the joint state's effort (a Franka's measured link-side torque), "
                  "or 'command', the controller's command on command_topic as published (plus "
                  "g(q) with robot_adds_gravity), for a driver whose effort is absent or not the "
                  "applied torque. Ignored by the paper's EKF", read_only=True,
                  choices=APPLIED_TORQUE_INPUTS),
        _command_topic(), _command_joints(),
        ParamSpec("robot_adds_gravity", False,
                  "with applied_torque_input 'command': the robot adds g(q) to each command "
                  "(a Franka does; the controller then has compensate_gravity false)",
                  read_only=True),
    ),
    "panda_sim": (_commander("commands on /effort_command"),),
    "franka_standin": (
        _command_topic("/effort_controller/commands"), _command_joints(),
        _commander("commands on command_topic"),
        StringListSpec("joint_state_names", STANDIN_JOINT_STATE_NAMES,
                       "names of the published joint states, in their order: every model joint "
                       "and any others (fingers, published at 0 rad, 0 rad/s, 0 Nm)",
                       read_only=True),
        ParamSpec("scenario", "none",
                  "the scripted operator (a scenario name of config/scenarios, a YAML file) or "
                  "'none'; pushes also come from ~/apply_wrench", read_only=True),
        ParamSpec("publish_ground_truth", True,
                  "publish ~/external_joint_torques and ~/external_wrench_in_base_frame (the "
                  "simulated truth, which a robot does not have)"),
        ParamSpec("apply_wrench_duration", 0.0,
                  "how long a wrench received on ~/apply_wrench is applied [s]; 0: until the "
                  "next message", 0.0, 1e4),
        ParamSpec("max_missed_cycles", 20,
                  "consecutive 1 kHz cycles without a fresh command after which the stand-in "
                  "raises communication_constraints_violation (brakes until ~/error_recovery), "
                  "as a Panda does [cycles]", 1, 1000000, read_only=True),
    ),
}


#: Every parameter of the stand-in driver: the plant's (gravity always added inside, as a Franka
#: does: not a parameter) and its driver's.
STANDIN_SPECS: tuple[ParamSpec, ...] = tuple(
    s for s in PLANT_SPECS if s.name != "gravity_compensation") + DRIVER_SPECS["franka_standin"]


def driver_specs(node: str) -> tuple[ParamSpec, ...]:
    """The driver parameters of a node section ('impedance_controller', an observer's section,
    'panda_sim', 'franka_standin'); () for a node without any."""
    if node.endswith("_observer"):
        return DRIVER_SPECS["observer"]
    return DRIVER_SPECS.get(node, ())
