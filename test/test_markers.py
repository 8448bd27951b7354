"""The 3-D view: markers at the forward-kinematics poses, arrows that follow the wrench, and a
lockstep run's bag that replays it (/robot_description and the MarkerArray messages).

Oracles: Pinocchio's frame placements of a model built from the URDF text recorded in the bag,
mcap_ros2's reader (it decodes from the schemas stored in the bag, not from this package).
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pinocchio as pin
import pytest
from rosgraph_utils import spin_until

from sensorless_impedance.core import markers
from sensorless_impedance.core.conventions import JOINT_NAMES, Q_READY, Topics
from sensorless_impedance.core.robot_model import panda_urdf_text

MESH_RESOURCE = 10  # visualization_msgs/Marker's type of a mesh
LINKS = ("panda_link0", "panda_link1", "panda_link2", "panda_link3", "panda_link4",
         "panda_link5", "panda_link6", "panda_link7", "panda_hand", "panda_leftfinger",
         "panda_rightfinger")


@pytest.fixture(scope="module")
def scene():
    return markers.SceneMarkers()


def _frame_poses(urdf: str, q) -> dict[str, pin.SE3]:
    """Each frame's pose at q, a link's composed with its visual's <origin> in the URDF."""
    import xml.etree.ElementTree as ET

    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
    poses = {model.frames[i].name: data.oMf[i] for i in range(model.nframes)}
    for link in ET.fromstring(urdf).iter("link"):
        origin = link.find("visual/origin")
        if origin is not None:
            xyz = [float(v) for v in origin.get("xyz", "0 0 0").split()]
            rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
            poses[link.get("name")] = poses[link.get("name")] * pin.SE3(
                pin.rpy.rpyToMatrix(*rpy), np.array(xyz))
    return poses


def _check_links_at(links, poses, tol=1e-9):
    """links: [(name, position (3,), quaternion xyzw (4,), uri)] against frame poses."""
    assert [name for name, *_ in links] == list(LINKS)
    for name, position, xyzw, uri in links:
        np.testing.assert_allclose(position, poses[name].translation, atol=tol, err_msg=name)
        R = pin.Quaternion(np.asarray(xyzw, dtype=float)).toRotationMatrix()
        np.testing.assert_allclose(R, poses[name].rotation, atol=1e-6, err_msg=name)
        assert Path(urlparse(uri).path).is_file(), uri


def test_one_mesh_marker_per_link_at_its_forward_kinematics_pose(scene, rng):
    q = Q_READY + rng.uniform(-0.5, 0.5, 7)
    links = [(scene.links[m.id], m.position, m.quaternion, m.mesh_uri)
             for m in scene.link_markers(q) if m.kind == markers.MESH]
    _check_links_at(links, _frame_poses(panda_urdf_text(), q))
    # Negative control: the markers of another configuration are not at these poses.
    with pytest.raises(AssertionError):
        _check_links_at(links, _frame_poses(panda_urdf_text(), q + 0.1))


def test_arrows_start_at_the_tcp_and_their_length_follows_the_wrench(scene):
    wrench = np.array([0.0, 12.0, -16.0, 0.0, 0.0, 2.0])  # |f| = 20 N, |mu| = 2 Nm
    out = scene.markers(Q_READY, {markers.TRUTH_NS: wrench, "ekf_observer": None}, None)
    arrows = {(m.ns, m.id): np.array(m.points) for m in out if m.kind == markers.ARROW}
    tcp = scene.tcp_position(Q_READY)
    force, torque = arrows[(markers.TRUTH_NS, 0)], arrows[(markers.TRUTH_NS, 1)]
    np.testing.assert_allclose(force[0], tcp)
    np.testing.assert_allclose((force[1] - force[0]) * markers.FORCE_SCALE, wrench[:3])
    np.testing.assert_allclose((torque[1] - torque[0]) * markers.TORQUE_SCALE, wrench[3:])
    assert np.linalg.norm(force[1] - force[0]) == pytest.approx(20.0 / markers.FORCE_SCALE)
    # An observer without an estimate yet: arrows of zero length, in its own colour.
    estimate = arrows[("ekf_observer", 0)]
    np.testing.assert_array_equal(estimate[0], estimate[1])
    colors = {m.ns: m.color for m in out}
    assert colors["ekf_observer"] != colors[markers.TRUTH_NS]
    assert "equilibrium" not in colors and "tcp" in colors


def test_joint_states_are_mapped_by_name_and_a_missing_joint_is_named():
    order = [6, 2, 0, 5, 1, 4, 3]
    names = [JOINT_NAMES[i] for i in order] + ["panda_finger_joint1"]
    position = [float(i) for i in order] + [0.04]
    np.testing.assert_array_equal(markers.joint_positions(names, position), np.arange(7.0))
    with pytest.raises(ValueError, match="no position of panda_joint6$"):
        markers.joint_positions(names[:3] + names[4:], position[:3] + position[4:])
    with pytest.raises(ValueError, match="non-finite"):
        markers.joint_positions(JOINT_NAMES, [np.nan] * 7)


def test_compliance_gives_displacement_and_force_over_stiffness():
    d, fk = markers.compliance([0.3, 0.0, 0.49], [0.3, 0.0, 0.5], [0.0, 0.0, -20.0],
                               [2000.0, 2000.0, 2000.0])
    np.testing.assert_allclose(d, [0.0, 0.0, -0.01], atol=1e-12)
    np.testing.assert_allclose(fk, [0.0, 0.0, -0.01])


def test_robot_description_is_the_models_urdf_with_meshes_that_exist():
    text = markers.robot_description("file")
    assert "package://" not in text
    uris = [u for u in text.split('filename="')[1:]]
    assert uris and all(Path(urlparse(u.split('"')[0]).path).is_file() for u in uris)
    assert markers.robot_description("package") == panda_urdf_text()
    with pytest.raises(ValueError, match="mesh URI style"):
        markers.robot_description("http")


# --------------------------------------------------------------------------------------------
# A lockstep run's bag
# --------------------------------------------------------------------------------------------
DURATION_S = 2.0  # push_hold: the push starts at 1.0 s and is 20 N from 1.3 s


def _read(bag_dir: Path) -> dict[str, list]:
    from mcap_ros2.reader import read_ros2_messages

    out: dict[str, list] = {}
    for path in sorted(bag_dir.glob("*.mcap")):
        for m in read_ros2_messages(str(path)):
            out.setdefault(m.channel.topic, []).append(m.ros_msg)
    return out


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_a_lockstep_runs_bag_holds_the_robot_description_and_the_markers(
        ros_context, executor, nodes, tmp_path):
    from sensorless_impedance.nodes.bringup import make_graph

    graph = make_graph(context=ros_context, momentum=False, visualize=True,
                       record=str(tmp_path / "bag"),
                       overrides={"panda_sim": {"scenario": "push_hold",
                                                "duration": DURATION_S}})
    sim, *_, viz, recorder = graph
    nodes.add(*graph)
    assert spin_until(executor, lambda: sim.loop.done, timeout_s=120.0), sim.loop.k
    assert spin_until(executor, lambda: all(recorder.counts.get(t) == n
                                            for t, n in viz.published.items()), timeout_s=10.0), \
        (recorder.counts, viz.published)
    recorder.close()
    bag = _read(tmp_path / "bag")

    (description,) = bag[Topics.ROBOT_DESCRIPTION]
    assert '<robot name="panda"' in description.data
    arrays = bag[Topics.MARKERS]
    assert len(arrays) >= 20 * DURATION_S  # ~30 Hz of simulated time
    joint_states = {_ns(m.header.stamp): m for m in bag[Topics.JOINT_STATES]}
    truth = {_ns(m.header.stamp): m.wrench.force for m in bag[Topics.TRUTH_WRENCH]}
    lengths = []
    for array in arrays:
        stamp = _ns(array.markers[0].header.stamp)
        js = joint_states[stamp]
        q = [js.position[list(js.name).index(n)] for n in JOINT_NAMES]
        poses = _frame_poses(description.data, q)  # FK of the recorded URDF and joint state
        links = [(LINKS[m.id], [m.pose.position.x, m.pose.position.y, m.pose.position.z],
                  [m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                   m.pose.orientation.w], m.mesh_resource)
                 for m in array.markers if m.ns == "links"]
        _check_links_at(links, poses)
        assert all(m.type == MESH_RESOURCE and m.header.frame_id == "panda_link0"
                   for m in array.markers if m.ns == "links")
        (arrow,) = [m for m in array.markers if m.ns == markers.TRUTH_NS and m.id == 0]
        assert arrow.type == 0  # ARROW
        start, end = (np.array([p.x, p.y, p.z]) for p in arrow.points)
        np.testing.assert_allclose(start, poses["panda_hand_tcp"].translation, atol=1e-9)
        # The arrow is FORCE_SCALE N per m of a true force published at most 10 ms before.
        recent = [np.array([f.x, f.y, f.z]) for s, f in truth.items()
                  if stamp - 10_000_000 <= s <= stamp]
        assert any(np.allclose((end - start) * markers.FORCE_SCALE, f, atol=1e-9)
                   for f in recent), (stamp, end - start)
        lengths.append((stamp * 1e-9, np.linalg.norm(end - start)))
    t, length = np.array(lengths).T
    assert np.all(length[t < 0.95] < 1e-6)  # no push yet: no arrow
    assert np.all(np.abs(length[t > 1.35] - 20.0 / markers.FORCE_SCALE) < 0.01)  # 20 N: 0.2 m
    displacement = bag[Topics.TCP_DISPLACEMENT][-1].vector
    f_over_k = bag[Topics.FORCE_OVER_STIFFNESS][-1].vector
    assert f_over_k.z == pytest.approx(-20.0 / 2000.0)
    assert displacement.z < 0.0  # the TCP yields downwards (settling: not yet F/K)


# --------------------------------------------------------------------------------------------
# The viewers' layouts
# --------------------------------------------------------------------------------------------
VIZ = Path(__file__).resolve().parents[1] / "config" / "viz"


def _all_namespaces(scene) -> set[str]:
    from sensorless_impedance.core.conventions import OBSERVER_PREFIX

    wrenches = {markers.TRUTH_NS: None, **dict.fromkeys(OBSERVER_PREFIX.values())}
    return {m.ns for m in scene.markers(Q_READY, wrenches, np.zeros(3))}


def test_the_rviz_config_shows_every_namespace_of_the_markers_topic(scene):
    import yaml

    from sensorless_impedance.core.conventions import BASE_FRAME

    config = yaml.safe_load((VIZ / "panda.rviz").read_text())["Visualization Manager"]
    assert config["Global Options"]["Fixed Frame"] == BASE_FRAME
    (display,) = [d for d in config["Displays"]
                  if d["Class"] == "rviz_default_plugins/MarkerArray"]
    assert display["Topic"]["Value"] == Topics.MARKERS
    # The subscription matches the visualizer's publisher (reliable, transient local).
    assert display["Topic"]["Reliability Policy"] == "Reliable"
    assert display["Topic"]["Durability Policy"] == "Transient Local"
    assert set(display["Namespaces"]) == _all_namespaces(scene)
    assert all(display["Namespaces"].values())


def test_the_foxglove_layout_plots_recorded_fields_of_every_joint_and_the_compliance():
    import json

    from sensorless_impedance.core.config_file import RECORDED_TOPICS

    layout = json.loads((VIZ / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    (view,) = [p for k, p in panels.items() if k.startswith("3D!")]
    assert view["topics"][Topics.MARKERS]["visible"]
    paths = [p["value"] for k, cfg in panels.items() if k.startswith("Plot!")
             for p in cfg["paths"]]
    topics = {p.split(".")[0] for p in paths}
    assert topics <= set(RECORDED_TOPICS), topics - set(RECORDED_TOPICS)
    for j in range(7):
        assert f"{Topics.TRUTH_TORQUES}.effort[{j}]" in paths
        assert f"/ekf_observer/external_joint_torques.effort[{j}]" in paths
    assert {Topics.TCP_DISPLACEMENT, Topics.FORCE_OVER_STIFFNESS} <= topics

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(
            node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel is placed


def test_a_joint_state_without_the_panda_joints_is_refused_and_the_last_view_stays(
        ros_context, executor, nodes):
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import MarkerArray

    from sensorless_impedance.nodes import qos
    from sensorless_impedance.nodes.visualizer import Visualizer

    viz = nodes.add(Visualizer(context=ros_context))
    talker = nodes.add(rclpy_node(ros_context, "talker"))
    pub = talker.create_publisher(JointState, Topics.JOINT_STATES, qos.stream_qos("lockstep"))
    views = []
    talker.create_subscription(MarkerArray, Topics.MARKERS, views.append, qos.VISUALIZATION)

    def send(names, position, sec):
        msg = JointState(name=list(names), position=[float(v) for v in position])
        msg.header.stamp.sec = sec
        before = viz.refused.get(Topics.JOINT_STATES, 0), viz.published[Topics.MARKERS]
        pub.publish(msg)
        # Its view (the node's timer, at 30 Hz) or its refusal.
        assert spin_until(executor, lambda: (viz.refused.get(Topics.JOINT_STATES, 0),
                                             viz.published[Topics.MARKERS]) != before,
                          timeout_s=10.0)

    send(JOINT_NAMES, Q_READY, 1)
    assert spin_until(executor, lambda: len(views) >= 1, timeout_s=10.0)
    shown = views[-1]
    send(JOINT_NAMES[:6], Q_READY[:6], 2)  # panda_joint7 missing
    for _ in range(10):  # a few more timer periods: nothing new is shown
        executor.spin_once(timeout_sec=0.05)
    assert viz.refused == {Topics.JOINT_STATES: 1}
    assert views[-1] is shown and viz.published[Topics.MARKERS] == 1
    send(JOINT_NAMES, Q_READY + 0.1, 3)  # the next valid one is shown
    assert spin_until(executor, lambda: viz.published[Topics.MARKERS] == 2, timeout_s=10.0)


def rclpy_node(context, name):
    from rclpy.node import Node

    return Node(name, context=context)
