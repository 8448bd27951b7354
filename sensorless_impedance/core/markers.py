"""What a 3-D viewer (RViz2, Foxglove) shows of the robot and the forces, without ROS.

:class:`SceneMarkers` turns one measured joint state and the wrenches of that moment into a list
of :class:`Marker` (plain data; ``nodes/visualizer.py`` encodes them as
visualization_msgs/MarkerArray). Every pose is in the base frame ``panda_link0``
(:data:`.conventions.BASE_FRAME`): the view needs no /tf.

- ``links``: one mesh marker per link with a visual in the URDF the model is built from
  (:func:`.robot_model.panda_urdf_text`; link0..link7, hand, two fingers), at the pose of its
  visual from Pinocchio's forward kinematics of the measured ``q``;
- ``true_wrench`` / ``<prefix>`` (one namespace per observer): two arrows from the TCP, the force
  (id 0, :data:`FORCE_SCALE` [N per m] of arrow) and the torque (id 1, :data:`TORQUE_SCALE`
  [Nm per m]) of the wrench the environment applies at the TCP (base frame,
  :mod:`.conventions` sign);
- ``equilibrium`` and ``tcp``: spheres at the impedance equilibrium and the actual TCP.

Colours (rgba, also the legend of docs/visualization.md) are in :data:`COLORS`.
:func:`compliance` gives the TCP's displacement from the equilibrium and the force over the
stiffness, ``F/K``, which a spring of stiffness K yields under F.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .conventions import BASE_FRAME, JOINT_NAMES, N_JOINTS, TCP_FRAME
from .robot_model import panda_description_dir, panda_urdf_text

#: Arrow length per force [N per m]: a 20 N push is a 0.2 m arrow.
FORCE_SCALE = 100.0
#: Arrow length per torque [Nm per m]: a 2 Nm twist is a 0.2 m arrow.
TORQUE_SCALE = 10.0
#: Shaft diameter, head diameter, head length of a force arrow [m] (torque arrows: half).
ARROW_SIZE = (0.012, 0.025, 0.03)
#: Diameter of the equilibrium and TCP spheres [m].
SPHERE_DIAMETER = 0.03
#: rgba of each namespace (observers not listed get ``observer``).
COLORS: dict[str, tuple[float, float, float, float]] = {
    "links": (0.85, 0.85, 0.88, 1.0),
    "true_wrench": (0.9, 0.1, 0.1, 1.0),  # red: the simulation's ground truth
    "ekf_observer": (0.1, 0.45, 1.0, 1.0),  # blue: the paper's EKF
    "momentum_observer": (0.1, 0.75, 0.2, 1.0),  # green
    "ekf_commanded_torque_observer": (1.0, 0.6, 0.0, 1.0),  # orange
    "observer": (0.7, 0.2, 0.9, 1.0),  # purple: any other observer
    "equilibrium": (1.0, 0.9, 0.0, 0.9),  # yellow: x^d of the impedance law
    "tcp": (0.0, 0.9, 0.9, 0.9),  # cyan: the actual TCP
}
#: Namespace of the ground-truth wrench's arrows.
TRUTH_NS = "true_wrench"
MESH, ARROW, SPHERE = "mesh", "arrow", "sphere"
_PACKAGE_ROOT = "example-robot-data"


@dataclass(frozen=True)
class Marker:
    """One marker, in the base frame.

    Attributes:
        ns, id: namespace and id (a viewer replaces the marker of the same pair).
        kind: :data:`MESH`, :data:`ARROW` or :data:`SPHERE`.
        position: (3,) [m] (arrows: unused, see ``points``).
        quaternion: (4,) x, y, z, w.
        scale: (3,) mesh: 1; arrow: shaft diameter, head diameter, head length [m]; sphere:
            diameters [m].
        color: rgba in [0, 1].
        points: arrows: (start, end) [m]; else empty.
        mesh_uri: meshes: ``file://`` or ``package://`` URI of the mesh; else ''.
    """

    ns: str
    id: int
    kind: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    scale: tuple[float, float, float]
    color: tuple[float, float, float, float]
    points: tuple = ()
    mesh_uri: str = ""


def _share_dir() -> Path:
    """The ``share`` folder holding ``example-robot-data/`` (the URDF's package:// root)."""
    return panda_description_dir().parents[2]


def mesh_uri(path: str | Path, style: str = "file") -> str:
    """URI of a mesh file of example-robot-data: ``file:///abs/path`` or
    ``package://example-robot-data/robots/...`` (what the URDF says; a viewer resolves it with
    the ROS package path)."""
    path = Path(path)
    if style == "file":
        return path.resolve().as_uri()
    if style == "package":
        return f"package://{_PACKAGE_ROOT}/" + path.relative_to(_share_dir() / _PACKAGE_ROOT
                                                                ).as_posix()
    raise ValueError(f"mesh URI style: {style!r} is not one of ['file', 'package']")


def robot_description(style: str = "file") -> str:
    """The URDF the model is built from (:func:`.robot_model.panda_urdf_text`), its mesh URIs
    as ``style`` says (``file``: absolute file:// URIs, readable without a ROS package path;
    ``package``: unchanged)."""
    text = panda_urdf_text()
    if style == "package":
        return text
    if style != "file":
        raise ValueError(f"mesh URI style: {style!r} is not one of ['file', 'package']")
    root = (_share_dir() / _PACKAGE_ROOT).resolve().as_uri()
    return text.replace(f"package://{_PACKAGE_ROOT}", root)


def joint_positions(names, position) -> np.ndarray:
    """(7,) [rad] in URDF order from a joint state's names and positions (any order, other
    joints ignored). ValueError names a missing joint or a non-finite value."""
    names, position = list(names), np.asarray(position, dtype=float)
    if len(names) != len(position):
        raise ValueError(f"joint state: {len(names)} names but {len(position)} positions")
    try:
        q = position[[names.index(n) for n in JOINT_NAMES]]
    except ValueError:
        missing = [n for n in JOINT_NAMES if n not in names]
        raise ValueError(f"joint state: no position of {', '.join(missing)}") from None
    if not np.all(np.isfinite(q)):
        raise ValueError(f"joint state: non-finite position {q.tolist()}")
    return q


def compliance(p_tcp, p_eq, force, stiffness) -> tuple[np.ndarray, np.ndarray]:
    """(displacement p_tcp - p_eq (3,) [m], F/K (3,) [m]) for the environment's force (3,) [N]
    and the translational stiffness (3,) [N/m] of a diagonal impedance in the base frame: at
    rest the first equals the second."""
    return (np.asarray(p_tcp, float) - np.asarray(p_eq, float),
            np.asarray(force, float) / np.asarray(stiffness, float))


class SceneMarkers:
    """The markers of one moment (see the module docstring).

    Args:
        mesh_uris: ``file`` or ``package`` (:func:`mesh_uri`).

    Attributes:
        links: names of the links drawn, in marker-id order.
    """

    def __init__(self, mesh_uris: str = "file"):
        urdf = panda_urdf_text()
        self.model = pin.buildModelFromXML(urdf)
        if self.model.nq != N_JOINTS:
            raise ValueError(f"expected {N_JOINTS} joints, the URDF gives {self.model.nq}")
        self.visuals = pin.buildGeomFromUrdfString(self.model, urdf, pin.GeometryType.VISUAL,
                                                   package_dirs=[str(_share_dir())])
        self.data = self.model.createData()
        self.geom_data = pin.GeometryData(self.visuals)
        objects = self.visuals.geometryObjects
        self.links = tuple(self.model.frames[o.parentFrame].name for o in objects)
        self._uris = tuple(mesh_uri(o.meshPath, mesh_uris) for o in objects)
        self._tcp = self.model.getFrameId(TCP_FRAME)

    def tcp_position(self, q) -> np.ndarray:
        """TCP position (3,) [m] in the base frame at q (7,) [rad]."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[self._tcp].translation.copy()

    def link_markers(self, q) -> list[Marker]:
        """One mesh marker per link at its visual's pose for q (7,) [rad]."""
        q = np.asarray(q, dtype=float)
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.visuals, self.geom_data)
        out = []
        for i, (placement, uri) in enumerate(zip(self.geom_data.oMg, self._uris, strict=True)):
            xyzw = pin.Quaternion(placement.rotation).coeffs()
            out.append(Marker("links", i, MESH, tuple(placement.translation), tuple(xyzw),
                              (1.0, 1.0, 1.0), COLORS["links"], mesh_uri=uri))
        return out

    def markers(self, q, wrenches: dict[str, np.ndarray | None],
                equilibrium: np.ndarray | None) -> list[Marker]:
        """Every marker of a moment.

        Args:
            q: (7,) measured joint positions [rad], URDF order.
            wrenches: namespace (:data:`TRUTH_NS` or an observer's prefix) -> (6,) wrench
                ``[f; mu]`` [N, Nm] the environment applies at the TCP (base frame), or None
                when none has come yet (its arrows are then drawn with zero length).
            equilibrium: (3,) [m] the impedance equilibrium, or None (no sphere).
        """
        out = self.link_markers(q)
        p_tcp = self.tcp_position(q)
        for ns, wrench in wrenches.items():
            out.extend(wrench_arrows(ns, p_tcp, wrench))
        out.append(_sphere("tcp", p_tcp))
        if equilibrium is not None:
            out.append(_sphere("equilibrium", equilibrium))
        return out


def wrench_arrows(ns: str, p_tcp, wrench) -> list[Marker]:
    """Force (id 0) and torque (id 1) arrows from ``p_tcp`` (3,) [m] of ``wrench`` (6,)
    [N, Nm] (None: zero length), :data:`FORCE_SCALE` and :data:`TORQUE_SCALE`."""
    w = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=float)
    color = COLORS.get(ns, COLORS["observer"])
    start = np.asarray(p_tcp, dtype=float)
    shaft, head, length = ARROW_SIZE
    out = []
    for i, (vector, scale, size) in enumerate(((w[:3], FORCE_SCALE, 1.0),
                                               (w[3:], TORQUE_SCALE, 0.5))):
        end = start + vector / scale
        out.append(Marker(ns, i, ARROW, tuple(start), (0.0, 0.0, 0.0, 1.0),
                          (shaft * size, head * size, length * size), color,
                          points=(tuple(start), tuple(end))))
    return out


def _sphere(ns: str, position) -> Marker:
    d = SPHERE_DIAMETER
    return Marker(ns, 0, SPHERE, tuple(np.asarray(position, dtype=float)), (0.0, 0.0, 0.0, 1.0),
                  (d, d, d), COLORS[ns])


__all__ = ["ARROW", "BASE_FRAME", "COLORS", "FORCE_SCALE", "MESH", "Marker", "SPHERE",
           "SceneMarkers", "TORQUE_SCALE", "TRUTH_NS", "compliance", "joint_positions",
           "mesh_uri", "robot_description", "wrench_arrows"]
