"""The nodes' side of a robot driver's interface: the QoS of its topics, its joint states read by
name, commands written in its order, and one commander at a time.

- :func:`driver_qos`: the profile of the joint states and commands ('driver_qos' parameter).
- :func:`read_driver_params`: a node's driver parameters (core/joint_map.py ``DRIVER_SPECS``).
- :class:`MappedJointStateDecoder`: a JointState in the driver's names and order, decoded and
  taken by name into the model's joints (URDF order), for :class:`.core.safety.JointStateGate`.
- :class:`CommandEncoder`: the model's torque written in the command's joint order;
  :class:`UnheardCommands`: a command topic that nobody subscribes, said once.
- :class:`CommanderGuard`: messages on a topic taken from one publisher at a time.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from sensorless_impedance.core.conventions import JOINT_NAMES
from sensorless_impedance.core.joint_map import (
    CommandOrder,
    DriverRefusal,
    JointMap,
    driver_specs,
)
from sensorless_impedance.formats import cdr

from . import qos
from .parameters import ParameterSet

#: Depth of the 'reliable' driver profile [messages]: ros2_control's publishers and
#: subscriptions use the system default QoS (reliable, volatile, keep-last 10).
RELIABLE_DEPTH = 10

RELIABLE_DRIVER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RELIABLE_DEPTH,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
BEST_EFFORT_DRIVER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=DurabilityPolicy.VOLATILE)


def driver_qos(choice: str, mode: str) -> QoSProfile:
    """The profile of the driver's joint states and commands: 'stream' (the mode's
    :func:`.qos.stream_qos`), 'reliable' or 'best_effort'."""
    if choice == "stream":
        return qos.stream_qos(mode)
    if choice == "reliable":
        return RELIABLE_DRIVER
    if choice == "best_effort":
        return BEST_EFFORT_DRIVER
    raise ValueError(f"driver_qos: {choice!r} is not one of 'stream', 'reliable', 'best_effort'")


def read_driver_params(node: Node, section: str) -> Mapping[str, Any]:
    """Declare and read the driver parameters of a node's section (all read-only but those the
    specs say)."""
    return ParameterSet(node, driver_specs(section)).active.node


class MappedJointStateDecoder:
    """Decodes a JointState of a driver and takes the model's joints from it by name.

    ``decode`` gives a :class:`.cdr.JointStateMsg` whose names are :data:`JOINT_NAMES` and whose
    arrays are (7,) in URDF order, the driver's extra joints dropped; the first message of a new
    name list is read by the library and sets the fast layout for the next ones.

    Args:
        topic: the joint-state topic (named in refusals).
        driver_joint_names: the driver's name of each model joint, URDF order.
        need_effort: the node's input is the effort; ``effort_key`` names the parameter to change
            when the driver sends none.

    Raises (from ``decode``):
        ValueError: malformed, a model joint missing (named), or no effort when needed.
    """

    def __init__(self, topic: str, driver_joint_names=JOINT_NAMES, need_effort: bool = False,
                 effort_key: str = "applied_torque_input"):
        self.topic = topic
        self.need_effort = need_effort
        self.effort_key = effort_key
        self.map = JointMap(f"joint states on {topic}", driver_joint_names)
        # It takes each new layout onto its fast path (its names then one tuple per layout).
        self._fast = cdr.JointStateDecoder(tuple(driver_joint_names))
        self._names = self._fast.names  # the name list mapped last
        self._identity = self._names == JOINT_NAMES

    def decode(self, data: bytes) -> cdr.JointStateMsg:
        m = self._fast.decode(data)
        if m.names is not self._names:  # a new layout
            self.map.indices(m.names)  # refuses a missing joint (again at each message)
            self._names = m.names
            self._identity = m.names == JOINT_NAMES
        if self.need_effort and len(m.effort) == 0:
            raise DriverRefusal("no_effort", f"joint states on {self.topic} carry no effort "
                                "values, and this observer takes the effort as its applied "
                                f"torque: set {self.effort_key}: command (the controller's "
                                "command), or use a driver that publishes the effort")
        if self._identity:
            return m
        n = len(m.names)
        for a, what in ((m.position, "positions"), (m.velocity, "velocities")):
            if len(a) != n:
                raise ValueError(f"{len(a)} {what} for {n} joint names on {self.topic}")
        if len(m.effort) not in (0, n):
            raise ValueError(f"{len(m.effort)} efforts for {n} joint names on {self.topic}")
        i = self.map.indices(m.names)
        effort = m.effort[i] if len(m.effort) else m.effort
        return cdr.JointStateMsg(m.stamp_ns, m.frame_id, JOINT_NAMES, m.position[i],
                                 m.velocity[i], effort)


class CommandEncoder:
    """The model's torque (7,) [Nm] (URDF order) as a Float64MultiArray (CDR bytes) in the order
    of ``command_joints`` (the driver's names; 0 Nm for its joints the model does not have).

    Attributes:
        order: the :class:`.core.joint_map.CommandOrder`.
    """

    def __init__(self, command_joints, model_joints=JOINT_NAMES):
        self.order = CommandOrder(command_joints, model_joints)
        self._encoder = cdr.Float64MultiArrayEncoder(self.order.size)

    def encode(self, tau: np.ndarray) -> bytes:
        return self._encoder.encode(self.order.to_command(tau))


class UnheardCommands:
    """Whether commands go nowhere: ``self(published)`` is True once a command has been
    published (``published`` > 0) while the topic has no subscriber. A node's reporter watches
    it, so that it is said once (and its end), not per command.

    Args:
        publisher: the command publisher (its subscription count is read).
        topic: its topic, for what is said.
    """

    def __init__(self, publisher, topic: str):
        self._pub, self.topic = publisher, topic

    def __call__(self, published: int) -> bool:
        return published > 0 and self._pub.get_subscription_count() == 0

    def say(self, old: bool, new: bool) -> tuple[str, str]:
        """What the node's reporter says when the state changes."""
        if new:
            return ("warning", f"publishing commands on {self.topic}, which no node subscribes "
                    "(is the effort controller loaded and active?): the commands go nowhere; "
                    "still running")
        return ("info", f"{self.topic} has a subscriber again")


class CommanderGuard:
    """Takes the messages of one publisher on a topic at a time, as the FCI accepts one
    controlling client.

    rclpy (Jazzy) names no publisher with a message. A message taken from the reader queue
    comes with its message info, whose ``publication_sequence_number`` each publisher counts 1, 2,
    ... on its own; the graph names the publishers. The commander is the publisher whose message
    comes first (or, with ``named``, that node, once it is the only publisher or its numbering is
    followed); while another publisher is on the topic, a message is taken only if its number
    follows the commander's last within :data:`WINDOW` (samples lost on a best-effort link
    included). A message without info (the executor's callbacks: the EventsExecutor passes
    none) cannot be told apart: while another publisher is on the topic, every such message is
    refused (the node then holds, as without commands). Refusals are counted and said with the
    publishers' names. The commander leaves when its publisher is no longer on the topic, or at
    :meth:`release` (a plant's reflex and recovery end the commander's turn); the next
    publisher to send then commands.

    Args:
        node: the receiving node (the graph is read every ``poll_s`` of the wall clock).
        topic: the topic.
        named: '' for the first publisher to send, '*' for every publisher (no guard), else the
            fully qualified node name of the only publisher taken.
        what: what the messages are, for the reports (e.g. 'commands').

    Attributes:
        commander: the commander's fully qualified node name ('' while none, or not known).
        refused: messages refused.
        last_refusal: what the last refusal said ('' before one).
    """

    WINDOW = 1000  # [messages]

    def __init__(self, node: Node, topic: str, named: str = "", what: str = "commands",
                 poll_s: float = 0.1):
        self._node, self.topic, self.named, self.what = node, topic, named, what
        self.commander = ""
        self.refused = 0
        self.last_refusal = ""
        self._bound = False  # a commander's numbering is followed
        self._last_seq = 0
        self._gid: bytes | None = None
        self._publishers: dict[bytes, str] = {}
        if named != "*":
            node.create_timer(poll_s, self.poll, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _names(self) -> dict[bytes, str]:
        out = {}
        for info in self._node.get_publishers_info_by_topic(self.topic):
            ns = info.node_namespace.rstrip("/")
            out[bytes(info.endpoint_gid)] = f"{ns}/{info.node_name}"
        return out

    def poll(self) -> None:
        """Read the topic's publishers: the commander leaves when its publisher has gone."""
        pubs = self._publishers = self._names()
        if self._gid is not None and self._gid not in pubs:
            self.release()
        elif self._bound and self._gid is None and len(pubs) == 1:
            # bound before the graph named it (or among others who have left): the one left
            ((self._gid, self.commander),) = pubs.items()

    def release(self) -> None:
        """The commander leaves: the next publisher to send commands."""
        self._bound, self._gid, self.commander = False, None, ""

    def _others(self, pubs: Mapping[bytes, str]) -> list[str]:
        """The publishers other than the named node."""
        return sorted(n for n in pubs.values() if n != self.named)

    def accept(self, info: Mapping[str, Any] | None = None) -> bool:
        """Whether a message (with its rclpy message info, None without) is the commander's."""
        if self.named == "*":
            return True
        pubs = self._publishers
        if not pubs:  # none seen yet: the graph now, not at the next poll
            pubs = self._publishers = self._names()
        if info is None:
            if len(pubs) <= 1 and not (self.named and self._others(pubs)):
                return True
            return self._refuse(f"{self.what} on {self.topic} refused: more than one publisher "
                                f"({sorted(pubs.values())}), whose messages this node cannot "
                                f"tell apart; only {self.named or 'one node'} may publish")
        seq = int(info.get("publication_sequence_number") or 0)
        if not self._bound:
            pubs = self._publishers = self._names()  # once per commander, not per message
            mine = [g for g, n in pubs.items() if not self.named or n == self.named]
            if self.named and not mine:
                return self._refuse(f"{self.what} on {self.topic} refused: only {self.named} "
                                    f"commands, and it is not publishing (publishers: "
                                    f"{sorted(pubs.values())})")
            if len(pubs) > 1 and self.named:
                return self._refuse(f"{self.what} on {self.topic} refused: {self.named} is "
                                    f"not the only publisher ({sorted(pubs.values())}) and "
                                    "none of its messages has been taken yet")
            self._gid = mine[0] if len(pubs) == 1 else None
            self.commander = pubs[mine[0]] if len(pubs) == 1 else ""
            self._bound, self._last_seq = True, seq
            return True
        if seq and self._last_seq < seq <= self._last_seq + self.WINDOW:
            self._last_seq = seq
            return True
        if len(pubs) <= 1:  # a break in the numbering: is another publisher there now?
            pubs = self._publishers = self._names()
            if len(pubs) <= 1:  # no: the commander's own (a publisher made anew)
                self._last_seq = seq
                return True
        who = self.commander or "the first publisher that sent"
        return self._refuse(f"{self.what} on {self.topic} from another publisher refused "
                            f"(publishers: {sorted(pubs.values())}): {who} commands, one at a "
                            "time, until it leaves")

    def _refuse(self, reason: str) -> bool:
        self.refused += 1
        self.last_refusal = reason
        return False

    def say(self, old: int, new: int) -> tuple[str, str]:
        """What the node's reporter says when :attr:`refused` grows."""
        return ("warning", f"{self.last_refusal} ({new} refused so far)")
