"""``visualizer``: the 3-D view of the robot and the forces for RViz2 and Foxglove, off the 1 kHz
loop (its own node; in ``bringup --visualize`` on the same executor, at ``rate``).

Publishes /robot_description (std_msgs/String, reliable, transient local: the URDF the model is
built from, :func:`~sensorless_impedance.core.markers.robot_description`) once, and at ``rate``
[Hz] of the node's clock, from the newest measured /joint_states (any joint order, so a real
driver's too):

- /visualizer/markers (visualization_msgs/MarkerArray, frame ``panda_link0``, stamped with the
  joint state's stamp): the links as meshes at their forward-kinematics poses, the arrows of the
  true wrench (/panda_sim/external_wrench_in_base_frame, when a simulation publishes it) and of
  each observer's estimate (``observers``), the impedance equilibrium and the TCP
  (:class:`~sensorless_impedance.core.markers.SceneMarkers`);
- /visualizer/tcp_displacement and /visualizer/force_over_stiffness (geometry_msgs/
  Vector3Stamped [m]): the TCP's displacement from the equilibrium and the true force over
  ``stiffness``, F/K, which agree at rest under a constant push.

The equilibrium is the last pose received on /impedance_controller/equilibrium_pose, or, before
any, the TCP at the first joint state (where the controller's equilibrium starts). The
callbacks of the 1 kHz streams only keep the newest bytes; decoding, kinematics and encoding
happen in the timer. A message that does not decode, or a joint state without the Panda's
joints, is counted, reported at most once a second, and the previous view stays.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, PoseStamped, Vector3Stamped, WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from visualization_msgs.msg import Marker as MarkerMsg
from visualization_msgs.msg import MarkerArray

from sensorless_impedance.core.config_file import node_specs
from sensorless_impedance.core.conventions import BASE_FRAME, JOINT_NAMES, Topics
from sensorless_impedance.core.markers import (
    ARROW,
    MESH,
    TRUTH_NS,
    SceneMarkers,
    compliance,
    joint_positions,
    robot_description,
)
from sensorless_impedance.formats import cdr

from . import qos
from .parameters import ParameterSet
from .qos_events import WithoutQosEventHandlers
from .runtime import Throttle, parse_args, run, set_stamp
from .streams import raw_subscription

NODE = "visualizer"
_KINDS = {MESH: MarkerMsg.MESH_RESOURCE, ARROW: MarkerMsg.ARROW, "sphere": MarkerMsg.SPHERE}


def marker_message(marker, stamp_ns: int) -> MarkerMsg:
    """visualization_msgs/Marker (ADD, frame ``panda_link0``) of a core ``Marker``."""
    m = MarkerMsg()
    m.header.frame_id = BASE_FRAME
    set_stamp(m.header.stamp, stamp_ns)
    m.ns, m.id, m.type, m.action = marker.ns, marker.id, _KINDS[marker.kind], MarkerMsg.ADD
    p, o = m.pose.position, m.pose.orientation
    p.x, p.y, p.z = (float(v) for v in marker.position)
    o.x, o.y, o.z, o.w = (float(v) for v in marker.quaternion)
    m.scale.x, m.scale.y, m.scale.z = (float(v) for v in marker.scale)
    m.color.r, m.color.g, m.color.b, m.color.a = (float(v) for v in marker.color)
    m.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in marker.points]
    if marker.kind == MESH:
        m.mesh_resource = marker.mesh_uri
        m.mesh_use_embedded_materials = True
    return m


class Visualizer(WithoutQosEventHandlers, Node):
    """The 3-D view node (see the module docstring).

    Attributes:
        published: messages published per topic.
        refused: messages refused per topic (did not decode, or no Panda joints).
        equilibrium: (3,) [m] the equilibrium drawn, or None before the first joint state.
    """

    def __init__(self, node_name: str = NODE, **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = ParameterSet(self, node_specs(NODE))
        opts = self.params.active.node
        stream = qos.stream_qos(opts["mode"])
        self.scene = SceneMarkers(opts["mesh_uris"])
        self.equilibrium: np.ndarray | None = None
        self._latest: dict[str, bytes | None] = {Topics.JOINT_STATES: None}
        self._wrench_topics = {TRUTH_NS: Topics.TRUTH_WRENCH,
                               **{p: Topics.estimate_wrench(p) for p in opts["observers"]}}
        self._wrenches: dict[str, np.ndarray | None] = dict.fromkeys(self._wrench_topics)
        self._js_decoder = cdr.JointStateDecoder(JOINT_NAMES)
        self._wrench_decoder = cdr.WrenchStampedDecoder(BASE_FRAME)
        self._last_stamp: int | None = None
        self.published = {t: 0 for t in (Topics.ROBOT_DESCRIPTION, Topics.MARKERS,
                                         Topics.TCP_DISPLACEMENT, Topics.FORCE_OVER_STIFFNESS)}
        self.refused: dict[str, int] = {}
        self._say_refused = Throttle()

        self._subs = [raw_subscription(self, JointState, Topics.JOINT_STATES,
                                       lambda d: self._keep(Topics.JOINT_STATES, d), stream)]
        for topic in self._wrench_topics.values():
            self._latest[topic] = None
            self._subs.append(raw_subscription(self, WrenchStamped, topic,
                                               lambda d, t=topic: self._keep(t, d), stream))
        self.create_subscription(PoseStamped, Topics.EQUILIBRIUM_POSE, self._on_equilibrium,
                                 qos.LOW_RATE)
        self._pub_markers = self.create_publisher(MarkerArray, Topics.MARKERS, qos.VISUALIZATION)
        self._pub_disp = self.create_publisher(Vector3Stamped, Topics.TCP_DISPLACEMENT,
                                               qos.VISUALIZATION)
        self._pub_fk = self.create_publisher(Vector3Stamped, Topics.FORCE_OVER_STIFFNESS,
                                             qos.VISUALIZATION)
        self._pub_urdf = self.create_publisher(String, Topics.ROBOT_DESCRIPTION,
                                               qos.ROBOT_DESCRIPTION)
        self._pub_urdf.publish(String(data=robot_description(opts["mesh_uris"])))
        self.published[Topics.ROBOT_DESCRIPTION] += 1
        self._timer = self.create_timer(1.0 / opts["rate"], self.publish_view)
        self.get_logger().info(f"markers on {Topics.MARKERS} at {opts['rate']:g} Hz, "
                               f"{len(self.scene.links)} links, wrenches of "
                               f"{', '.join(self._wrench_topics.values())}")

    # -- 1 kHz callbacks: keep the newest bytes only -----------------------------------------
    def _keep(self, topic: str, data: bytes) -> None:
        self._latest[topic] = data

    def _refuse(self, topic: str, reason: str) -> None:
        self.refused[topic] = self.refused.get(topic, 0) + 1
        if self._say_refused():
            self.get_logger().warning(f"{topic} refused ({reason}); the previous view stays "
                                      f"(refused so far: {self.refused})")

    def _on_equilibrium(self, msg: PoseStamped) -> None:
        p = msg.pose.position
        position = np.array([p.x, p.y, p.z])
        if msg.header.frame_id not in ("", BASE_FRAME) or not np.all(np.isfinite(position)):
            self._refuse(Topics.EQUILIBRIUM_POSE, f"frame {msg.header.frame_id!r}, position "
                         f"{position.tolist()}: expected finite, in {BASE_FRAME}")
            return
        self.equilibrium = position

    # -- the view, at `rate` -----------------------------------------------------------------
    def publish_view(self) -> None:
        """Markers and the compliance check of the newest joint state (if a new one came)."""
        for ns, topic in self._wrench_topics.items():
            data, self._latest[topic] = self._latest[topic], None
            if data is not None:
                try:
                    msg = self._wrench_decoder.decode(data)
                    if msg.frame_id != BASE_FRAME:
                        raise ValueError(f"frame {msg.frame_id!r} is not {BASE_FRAME!r}")
                    self._wrenches[ns] = np.concatenate([msg.force, msg.torque])
                except ValueError as e:
                    self._refuse(topic, str(e))
        data = self._latest[Topics.JOINT_STATES]
        if data is None:
            return
        try:
            js = self._js_decoder.decode(data)
            q = joint_positions(js.names, js.position)
        except ValueError as e:
            self._latest[Topics.JOINT_STATES] = None
            self._refuse(Topics.JOINT_STATES, str(e))
            return
        if js.stamp_ns == self._last_stamp:
            return
        self._last_stamp = stamp = js.stamp_ns
        p_tcp = self.scene.tcp_position(q)
        if self.equilibrium is None:
            self.equilibrium = p_tcp
        markers = self.scene.markers(q, self._wrenches, self.equilibrium)
        self._pub_markers.publish(MarkerArray(markers=[marker_message(m, stamp)
                                                       for m in markers]))
        self.published[Topics.MARKERS] += 1
        truth = self._wrenches[TRUTH_NS]
        if truth is not None:
            displacement, f_over_k = compliance(p_tcp, self.equilibrium, truth[:3],
                                                self.params.active.node["stiffness"])
            for pub, topic, v in ((self._pub_disp, Topics.TCP_DISPLACEMENT, displacement),
                                  (self._pub_fk, Topics.FORCE_OVER_STIFFNESS, f_over_k)):
                msg = Vector3Stamped()
                msg.header.frame_id = BASE_FRAME
                set_stamp(msg.header.stamp, stamp)
                msg.vector.x, msg.vector.y, msg.vector.z = (float(x) for x in v)
                pub.publish(msg)
                self.published[topic] += 1
        self.params.take_pending()  # a stiffness change applies from the next view


def main(argv=None) -> int:
    parse_args(NODE, __doc__.split("\n\n")[0], argv, help_nodes=(NODE,))
    return run(lambda: [Visualizer()], argv)


if __name__ == "__main__":
    raise SystemExit(main())
