"""Rigid-body model of the Panda (Pinocchio) built from example-robot-data's panda.urdf.

One source of truth: :func:`panda_urdf_text` returns the URDF with the fingers fixed; the
controller's model (this module) and the MuJoCo plant (:mod:`.plant`) are both built from it.

Quantities (all in the base frame ``panda_link0``, joint order ``panda_joint1..7``):

- ``B(q)`` (7, 7) joint-space inertia [kg m^2] (+ rotor armature on the diagonal if given);
- ``C(q, qd)`` (7, 7) Coriolis matrix with ``B_dot - 2C`` skew, ``C(q, qd) qd + g(q)`` [Nm];
- ``g(q)`` (7,) gravity torques [Nm];
- ``J(q)`` (6, 7) TCP Jacobian, rows [linear; angular], LOCAL_WORLD_ALIGNED (base-frame axes at
  the TCP point), so ``tau = J^T h`` for a wrench ``h = [f; mu]`` at the TCP in the base frame;
- forward kinematics of the TCP ``panda_hand_tcp``: position [m] and rotation matrix;
- the Gaz et al. (2019) friction model ``tau_f(qd)`` [Nm], the torque the motors must add to
  overcome friction (the plant's friction torque is ``-tau_f``).
"""

from __future__ import annotations

import os
import re
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin

from . import kernels
from .conventions import (
    FRICTION_P1,
    FRICTION_P2,
    FRICTION_P3,
    JOINT_NAMES,
    N_JOINTS,
    TCP_FRAME,
)

_ERD_SUBDIR = Path("example-robot-data") / "robots" / "panda_description"


def panda_description_dir() -> Path:
    """Folder of example-robot-data's ``panda_description`` (urdf/, meshes/).

    Looked up in ``$EXAMPLE_ROBOT_DATA_DIR`` (the folder holding ``robots/``), then in every
    ``share/`` of the Python path (the PyPI wheel installs under ``cmeel.prefix/share``), then in
    ``$AMENT_PREFIX_PATH`` (a ROS install).
    """
    candidates: list[Path] = []
    env = os.environ.get("EXAMPLE_ROBOT_DATA_DIR")
    if env:
        candidates.append(Path(env) / "robots" / "panda_description")
    for entry in sys.path:
        p = Path(entry)
        candidates.append(p / "cmeel.prefix" / "share" / _ERD_SUBDIR)
        for parent in p.parents:
            if parent.name == "cmeel.prefix":
                candidates.append(parent / "share" / _ERD_SUBDIR)
                break
    candidates.append(Path(sys.prefix) / "share" / _ERD_SUBDIR)
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / "share" / _ERD_SUBDIR)
    for c in candidates:
        if (c / "urdf" / "panda.urdf").is_file():
            return c
    raise FileNotFoundError(
        "example-robot-data's panda_description/urdf/panda.urdf was not found; install the "
        "'example-robot-data' package (pip) or set EXAMPLE_ROBOT_DATA_DIR"
    )


def _fix_joint(match: re.Match) -> str:
    text = match.group(0).replace('type="prismatic"', 'type="fixed"')
    return re.sub(r"\s*<(limit|dynamics|mimic|axis)\b[^>]*/>", "", text)


@lru_cache(maxsize=1)
def panda_urdf_text() -> str:
    """The Panda URDF with both finger joints made fixed (7 actuated arm joints)."""
    path = panda_description_dir() / "urdf" / "panda.urdf"
    text = path.read_text()
    fixed, n = re.subn(
        r'<joint name="panda_finger_joint\d" type="prismatic">.*?</joint>',
        _fix_joint,
        text,
        flags=re.S,
    )
    if n != 2:
        raise ValueError(f"{path}: expected 2 prismatic finger joints, found {n}")
    return fixed


#: p1 / (1 + exp(-p2 p3)): makes the Gaz friction zero at rest [Nm].
FRICTION_OFFSET = FRICTION_P1 / (1.0 + np.exp(-FRICTION_P2 * FRICTION_P3))
_LOWER = np.tril_indices(N_JOINTS, -1)


def friction_torque(qd: np.ndarray, scale: float | np.ndarray = 1.0) -> np.ndarray:
    """Gaz et al. friction ``tau_f(qd)`` [Nm] for joint velocities ``qd`` (7,) [rad/s].

    ``tau_f = p1 / (1 + exp(-p2 (qd + p3))) - p1 / (1 + exp(-p2 p3))``: zero at rest, the torque
    to ADD to the command to overcome friction.
    """
    return scale * (FRICTION_P1 / (1.0 + np.exp(-FRICTION_P2 * (qd + FRICTION_P3)))
                    - FRICTION_OFFSET)


def _symmetrize_upper(A: np.ndarray) -> np.ndarray:
    """Copy of A with its strict lower triangle taken from the upper one (Pinocchio fills the
    upper triangle of B and B^-1 only)."""
    out = A.copy()
    out[_LOWER] = A.T[_LOWER]
    return out


def friction_derivative(qd: np.ndarray, scale: float | np.ndarray = 1.0) -> np.ndarray:
    """d tau_f / d qd (7,) [Nm s/rad] (diagonal of the friction Jacobian)."""
    e = np.exp(-FRICTION_P2 * (qd + FRICTION_P3))
    return scale * FRICTION_P1 * FRICTION_P2 * e / (1.0 + e) ** 2


#: Pinocchio joint types of a revolute joint about its frame's x, y or z axis, by axis index.
_REVOLUTE_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


def tool_parameters(model: pin.Model, frame_id: int) -> np.ndarray | None:
    """The origin of frame ``frame_id`` in its joint's frame (3,) [m], as
    :func:`.kernels.chain_jacobians` takes it, when that joint is the last of the chain; else
    None."""
    frame = model.frames[frame_id]
    if frame.parentJoint != model.njoints - 1:
        return None
    return np.array(frame.placement.translation, dtype=float)


def chain_parameters(model: pin.Model) -> np.ndarray | None:
    """The rows of :func:`.kernels.chain_dynamics` (nv, ``kernels.CHAIN_WIDTH``) for a Pinocchio
    model whose joints form a serial chain (joint i's parent is i - 1, the first's the base) of
    revolute joints about an axis of their frame (RX, RY, RZ), one coordinate each: each
    joint's axis, placement in its parent's frame, link inertia (mass, centre of mass and
    rotational inertia about it, in the joint frame) and armature. None for any other model."""
    n = model.njoints - 1
    if n < 1 or model.nq != n or model.nv != n:
        return None
    rows = np.zeros((n, kernels.CHAIN_WIDTH))
    armature = np.asarray(model.armature, dtype=float)
    for i in range(1, n + 1):
        axis = _REVOLUTE_AXES.get(model.joints[i].shortname())
        if axis is None or model.parents[i] != i - 1 or model.idx_vs[i] != i - 1:
            return None
        placement, inertia = model.jointPlacements[i], model.inertias[i]
        row = rows[i - 1]
        row[kernels.CHAIN_AXIS] = axis
        row[kernels.CHAIN_ROTATION:kernels.CHAIN_ROTATION + 9] = placement.rotation.ravel()
        row[kernels.CHAIN_TRANSLATION:kernels.CHAIN_TRANSLATION + 3] = placement.translation
        row[kernels.CHAIN_MASS] = inertia.mass
        row[kernels.CHAIN_COM:kernels.CHAIN_COM + 3] = inertia.lever
        row[kernels.CHAIN_INERTIA:kernels.CHAIN_INERTIA + 9] = inertia.inertia.ravel()
        row[kernels.CHAIN_ARMATURE] = armature[i - 1]
    return rows


class RobotModel:
    """Pinocchio model of the 7-DoF Panda arm with the TCP ``panda_hand_tcp``.

    Args:
        armature: rotor inertia added to the diagonal of B [kg m^2] (scalar or (7,)); 0 by
            default (the URDF has none).
        friction_scale: scale of the Gaz friction model used by :meth:`friction`.
        calibration: a :class:`.calibration.Calibration` (or None): its link inertias, payload
            and armature replace the URDF's and ``armature``, and :meth:`friction` becomes its
            per-joint friction plus its constant offset (``friction_scale`` is then unused).
    """

    def __init__(self, armature: float | np.ndarray = 0.0, friction_scale: float = 1.0,
                 calibration=None):
        self.model = pin.buildModelFromXML(panda_urdf_text())
        if self.model.nq != N_JOINTS:
            raise ValueError(f"expected {N_JOINTS} joints, the URDF gives {self.model.nq}")
        names = tuple(self.model.names[i] for i in range(1, self.model.njoints))
        if names != JOINT_NAMES:
            raise ValueError(f"unexpected joint order {names}")
        self.model.armature = np.broadcast_to(np.asarray(armature, float), (N_JOINTS,)).copy()
        self.friction_scale = float(friction_scale)
        self.calibration = calibration
        #: Calibrated friction + offset (None: the nominal Gaz model times friction_scale).
        self.friction_model = None
        if calibration is not None:
            from .calibration import apply_to_pinocchio

            apply_to_pinocchio(calibration, self.model)
            self.friction_model = calibration.friction_model()
        self.tcp_id = self.model.getFrameId(TCP_FRAME)
        self._zero = np.zeros(N_JOINTS)
        # inverse_mass_times' outputs when the compiled chain dynamics compute them.
        self._a = np.zeros(N_JOINTS)
        self._Binv = np.zeros((N_JOINTS, N_JOINTS))
        self._da_dq = np.zeros((N_JOINTS, N_JOINTS))
        self.refresh_dynamics()
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()

    def refresh_dynamics(self) -> None:
        """Take up a change of ``self.model``'s dynamic parameters (link inertias, armature,
        joint placements): rebuild ``data``, the gravity-free copy ``model_nograv`` (and its
        data) and :attr:`chain`. Call it after mutating ``self.model``; until then
        :meth:`inverse_mass_times` computes the old model's dynamics."""
        self.data = self.model.createData()
        # A copy without gravity: ABA there is B^-1 tau, used by the EKF's Jacobian.
        self.model_nograv = self.model.copy()
        self.model_nograv.gravity = pin.Motion.Zero()
        self.data_nograv = self.model_nograv.createData()
        #: The joints' parameters for :func:`.kernels.chain_dynamics` (7, CHAIN_WIDTH), or
        #: None when the model is not a chain of revolute joints about a frame axis (then
        #: :meth:`inverse_mass_times` uses Pinocchio).
        self.chain = chain_parameters(self.model)
        #: The model's gravitational acceleration in the base frame (3,) [m/s^2], as the chain
        #: kernels take it.
        self.gravity_vector = np.array(self.model.gravity.linear, dtype=float)
        #: The TCP in the last joint's frame for :func:`.kernels.chain_jacobians` (3,) [m],
        #: or None (no chain, or a TCP on another link: then :meth:`jacobians` uses Pinocchio).
        self.tool = None if self.chain is None else tool_parameters(self.model, self.tcp_id)

    # --- dynamics -----------------------------------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """B(q) (7, 7) [kg m^2], symmetric."""
        return _symmetrize_upper(pin.crba(self.model, self.data, q))

    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """C(q, qd) (7, 7) with ``B_dot - 2 C`` skew-symmetric."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, qd).copy()

    def nonlinear_effects(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``C(q, qd) qd + g(q)`` (7,) [Nm]."""
        return pin.nonLinearEffects(self.model, self.data, q, qd).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) (7,) [Nm]."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def friction(self, qd: np.ndarray) -> np.ndarray:
        """tau_f(qd) (7,) [Nm] with this model's friction scale (or its calibration's friction
        plus offset)."""
        if self.friction_model is not None:
            return self.friction_model.torque(qd)
        return kernels.gaz_friction(qd, FRICTION_P1, FRICTION_P2, FRICTION_P3, FRICTION_OFFSET,
                                    self.friction_scale)

    def friction_jacobian_diag(self, qd: np.ndarray) -> np.ndarray:
        """d friction(qd) / d qd (7,) [Nm s/rad], the diagonal of the friction Jacobian."""
        if self.friction_model is not None:
            return self.friction_model.derivative(qd)
        return friction_derivative(qd, self.friction_scale)

    def inverse_mass_times(self, q: np.ndarray, y: np.ndarray):
        """``a = B(q)^-1 y`` [rad/s^2], ``B(q)^-1`` and ``d a / d q`` at fixed ``y`` [Nm] (the
        gravity-free ABA and its derivatives at qd = 0), for q (7,) [rad] and y (7,) float64.

        By the compiled :func:`.kernels.chain_dynamics` where :attr:`chain` qualifies (and B
        is positive-definite), else by Pinocchio's ``computeABADerivatives``. Returns
        (a (7,), Binv (7, 7), da_dq (7, 7)): arrays this model overwrites at the next call
        (copy them to keep them).
        """
        if self.chain is not None and kernels.chain_dynamics(q, y, self.chain, self._a,
                                                             self._Binv, self._da_dq):
            return self._a, self._Binv, self._da_dq
        da_dq, _, Minv = pin.computeABADerivatives(self.model_nograv, self.data_nograv, q,
                                                   self._zero, y)
        return self.data_nograv.ddq, Minv, da_dq

    # --- kinematics ---------------------------------------------------------------------
    def forward_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose in the base frame: position (3,) [m] and rotation (3, 3)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        oMtcp = self.data.oMf[self.tcp_id]
        return oMtcp.translation.copy(), oMtcp.rotation.copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian (6, 7) [linear; angular] in base-frame axes at the TCP point."""
        return pin.computeFrameJacobian(
            self.model, self.data, q, self.tcp_id, pin.LOCAL_WORLD_ALIGNED
        ).copy()

    def jacobians(self, q: np.ndarray) -> np.ndarray:
        """:meth:`jacobian` at each row of q (N, 7) [rad]: (N, 6, 7), a new array. By the
        compiled :func:`.kernels.chain_jacobians` in one call where :attr:`chain` and
        :attr:`tool` qualify (the same Jacobian by another evaluation: equal to
        :meth:`jacobian`'s to rounding, a few 1e-16), else by :meth:`jacobian` row by row."""
        out = np.empty((len(q), 6, N_JOINTS))
        if self.tool is not None:
            kernels.chain_jacobians(np.ascontiguousarray(q, dtype=np.float64), self.chain,
                                    self.tool, out)
            return out
        for k, qk in enumerate(q):
            out[k] = self.jacobian(qk)
        return out

    def pose_and_jacobian(self, q: np.ndarray):
        """(p (3,), R (3, 3), J (6, 7)) of the TCP with one kinematics pass."""
        J = pin.computeFrameJacobian(
            self.model, self.data, q, self.tcp_id, pin.LOCAL_WORLD_ALIGNED
        ).copy()
        oMtcp = self.data.oMf[self.tcp_id]
        return oMtcp.translation.copy(), oMtcp.rotation.copy(), J
