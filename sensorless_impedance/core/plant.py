"""MuJoCo Panda plant at 1 kHz with a franka-like joint torque interface.

Built from the same URDF text as the controller's Pinocchio model
(:func:`.robot_model.panda_urdf_text`): package:// mesh URIs are resolved to the collision STL
files, visuals are dropped, static bodies are kept (the TCP body ``panda_hand_tcp`` exists).
The URDF's joint damping is removed and the joint limits are not simulated as constraints (the
only constraint forces are contacts, so ``qfrc_constraint`` is the contact torque a joint torque
sensor would see).

Each :meth:`PandaPlant.step` applies, for one period:

- the command, limited like Franka's (1000 Nm/s rate, then 87/12 Nm magnitude);
- franka-like gravity compensation when configured (MuJoCo's ``gravcomp``);
- friction ``-friction_scale * tau_f(qd)`` (Gaz et al.);
- the external wrench ``h`` (base frame, at the TCP point) of the scripted operator.

Ground truth for that period, as a joint torque sensor would give it:
``truth_tau_ext = J^T h + qfrc_constraint`` [Nm] and ``truth_wrench`` = h plus the contact
wrench about the TCP (base frame) [N, Nm].
Measurements (:meth:`measure`): q, qd with seeded Gaussian noise and ``effort``, the torque the
motors applied over the last period (command after limits, plus gravity compensation).
"""

from __future__ import annotations

import math
import re

import mujoco
import numpy as np

from . import kernels
from .conventions import (
    DT,
    FRICTION_P1,
    FRICTION_P2,
    FRICTION_P3,
    JOINT_NAMES,
    N_JOINTS,
    TAU_MAX,
    TAU_RATE_MAX,
    TCP_FRAME,
)
from .params import PlantConfig
from .robot_model import FRICTION_OFFSET, panda_description_dir, panda_urdf_text

ARM_BODIES = tuple(f"panda_link{i}" for i in range(1, 8)) + ("panda_hand", "panda_leftfinger",
                                                              "panda_rightfinger")
SURFACE_NAME = "surface"


def mujoco_urdf_text() -> str:
    """The shared URDF made loadable by MuJoCo (absolute mesh paths, no visuals)."""
    mesh_dir = panda_description_dir() / "meshes" / "collision"
    text = re.sub(r"<visual>.*?</visual>", "", panda_urdf_text(), flags=re.S)
    text = re.sub(r'filename="package://[^"]*/meshes/collision/([^"]+)"',
                  lambda m: f'filename="{m.group(1)}"', text)
    block = (f'<mujoco><compiler meshdir="{mesh_dir}" discardvisual="true" '
             f'fusestatic="false" balanceinertia="false"/></mujoco>')
    return re.sub(r"(<robot[^>]*>)", lambda m: m.group(1) + block, text, count=1)


def body_mass_scale(config: PlantConfig, body: str) -> float:
    """Scale of a body's mass and inertia in the plant: ``link_mass_scale`` times the entry of
    ``link_mass_scales`` of the joint that moves it (the hand and fingers move with joint 7);
    1 for bodies that are not part of the arm."""
    if body not in ARM_BODIES:
        return 1.0
    index = int(body[len("panda_link"):]) - 1 if body.startswith("panda_link") else N_JOINTS - 1
    return float(config.link_mass_scale) * float(config.link_mass_scales[index])


def build_mujoco_model(config: PlantConfig, dt: float = DT,
                       surface_center_xy=(0.35, 0.0)) -> mujoco.MjModel:
    """Compile the plant's MjModel with the mismatch knobs of ``config`` applied."""
    spec = mujoco.MjSpec.from_string(mujoco_urdf_text())
    spec.option.timestep = dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    armature = np.broadcast_to(np.asarray(config.armature, float), (N_JOINTS,))
    for j in spec.joints:
        j.damping = np.zeros(3)
        j.frictionloss = 0.0
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        j.armature = float(armature[JOINT_NAMES.index(j.name)])
    for b in spec.bodies:
        scale = body_mass_scale(config, b.name)
        if scale != 1.0:
            b.mass = b.mass * scale
            b.fullinertia = np.asarray(b.fullinertia) * scale
        if config.gravity_compensation:
            b.gravcomp = 1.0
    if config.payload_mass > 0.0:
        tcp = spec.body(TCP_FRAME)
        tcp.mass = config.payload_mass
        tcp.fullinertia = np.array([1e-4, 1e-4, 1e-4, 0.0, 0.0, 0.0]) * config.payload_mass
        tcp.explicitinertial = True
        tcp.ipos = np.zeros(3)
        if config.gravity_compensation:
            tcp.gravcomp = 1.0
    # Robot geoms collide with the surface only (no self-collision).
    for g in spec.geoms:
        g.contype = 1
        g.conaffinity = 0
    if config.surface:
        half = np.array([0.12, 0.2, 0.05])
        spec.worldbody.add_geom(
            name=SURFACE_NAME, type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
            pos=[surface_center_xy[0], surface_center_xy[1], config.surface_height - half[2]],
            contype=0, conaffinity=1, solref=[0.002, 1.0], friction=[0.5, 0.005, 0.0001])
    return spec.compile()


class PandaPlant:
    """The simulated robot. ``reset(q0)`` then alternate ``measure()`` and ``step(tau, h)``."""

    def __init__(self, config: PlantConfig, dt: float = DT):
        self.config = config
        self.dt = float(dt)
        self.model = build_mujoco_model(config, dt)
        self.data = mujoco.MjData(self.model)
        if self.model.nv != N_JOINTS:
            raise ValueError(f"plant has {self.model.nv} dofs, expected {N_JOINTS}")
        self.tcp_body = self.model.body(TCP_FRAME).id
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, SURFACE_NAME)
        self.surface_geom = sid if sid >= 0 else None
        self.rng = np.random.default_rng(config.seed)
        self._noise = np.empty((0, 2 * N_JOINTS))
        self._noise_i = 0
        self.tau_applied = np.zeros(N_JOINTS)  # command after limits over the last period
        self.effort = np.zeros(N_JOINTS)
        self.truth_tau_ext = np.zeros(N_JOINTS)
        self.truth_wrench = np.zeros(6)
        self.qfrc_ext = np.zeros(N_JOINTS)
        self.n_rate_limited = 0
        self.n_torque_limited = 0
        self._cf = np.zeros(6)
        self.step_count = 0
        #: MuJoCo's warning counts (data.warning[i].number) already reported by simulation_fault.
        self._warnings_seen = np.zeros(len(self.data.warning), dtype=int)

    @property
    def time(self) -> float:
        """Simulated time of the current state [s]."""
        return self.step_count * self.dt

    @property
    def q(self) -> np.ndarray:
        """True joint positions (7,) [rad]."""
        return self.data.qpos

    @property
    def qd(self) -> np.ndarray:
        return self.data.qvel

    def reset(self, q0: np.ndarray) -> None:
        """At rest at q0; the 'previous command' is the torque holding the robot there."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q0
        mujoco.mj_forward(self.model, self.data)
        hold = self.data.qfrc_bias - self.data.qfrc_gravcomp
        self.tau_applied[:] = 0.0 if self.config.gravity_compensation else hold
        self.effort[:] = hold
        self.step_count = 0
        self._warnings_seen[:] = 0  # mj_resetData cleared MuJoCo's counts

    def _next_noise(self) -> np.ndarray:
        if self._noise_i >= len(self._noise):
            self._noise = self.rng.standard_normal((1000, 2 * N_JOINTS))
            self._noise[:, :N_JOINTS] *= self.config.noise_position
            self._noise[:, N_JOINTS:] *= self.config.noise_velocity
            self._noise_i = 0
        row = self._noise[self._noise_i]
        self._noise_i += 1
        return row

    def measure(self):
        """(q, qd, effort) of the current sample: noisy q [rad], qd [rad/s], effort [Nm]."""
        n = self._next_noise()
        return self.data.qpos + n[:N_JOINTS], self.data.qvel + n[N_JOINTS:], self.effort.copy()

    def _friction(self, qd: np.ndarray) -> np.ndarray:
        """The plant's friction torque model tau_f(qd) times friction_scale (7,) [Nm]."""
        return kernels.gaz_friction(qd, FRICTION_P1, FRICTION_P2, FRICTION_P3, FRICTION_OFFSET,
                                    self.config.friction_scale)

    def limit_command(self, tau_cmd: np.ndarray) -> np.ndarray:
        """Franka's limits, rate then magnitude; ValueError for a non-finite or wrong-length
        command."""
        tau = np.asarray(tau_cmd, dtype=float)
        if tau.shape != (N_JOINTS,) or not math.isfinite(float(tau @ tau)):
            raise ValueError(f"torque command must be 7 finite values [Nm], got {tau_cmd!r}")
        if not self.config.torque_limits:
            return tau.copy()
        out, rate_hit, torque_hit = kernels.franka_limits(tau, self.tau_applied, TAU_MAX,
                                                          TAU_RATE_MAX * self.dt)
        self.n_rate_limited += rate_hit
        self.n_torque_limited += torque_hit
        return out

    #: Brake gains per joint, franka_example_controllers' joint impedance: [Nm/rad], [Nm s/rad],
    #: but joint 7's damping 15 -> 5: on the simulated hand's 0.0067 kg m^2 (no rotor inertia)
    #: dt D / b = 2.2 > 2 made the brake chatter (qd sign flipping every sample, ~0.05 rad/s,
    #: bounded only by the torque-rate limit); 5 gives 0.75.
    BRAKE_STIFFNESS = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
    BRAKE_DAMPING = np.array([50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 5.0])

    def brake_torque(self, q_hold: np.ndarray) -> np.ndarray:
        """The torque (7,) [Nm] of a brake: a stiff, strongly damped hold of q_hold (7,) [rad],
        K (q_hold - q) - D qd (+ g(q) where the plant does not compensate gravity itself), with
        K, D = :attr:`BRAKE_STIFFNESS`, :attr:`BRAKE_DAMPING`."""
        d = self.data
        tau = self.BRAKE_STIFFNESS * (q_hold - d.qpos) - self.BRAKE_DAMPING * d.qvel
        if not self.config.gravity_compensation:
            tau += d.qfrc_bias - d.qfrc_gravcomp
        return tau

    def step(self, tau_cmd: np.ndarray, wrench: np.ndarray) -> None:
        """Apply tau_cmd (7,) [Nm] and the external wrench (6,) at the TCP for one period."""
        m, d = self.model, self.data
        tau = self.limit_command(tau_cmd)
        mujoco.mj_step1(m, d)
        self.qfrc_ext[:] = 0.0
        p_tcp = d.xpos[self.tcp_body]
        mujoco.mj_applyFT(m, d, wrench[:3], wrench[3:], p_tcp, self.tcp_body, self.qfrc_ext)
        d.qfrc_applied[:] = tau - self._friction(d.qvel) + self.qfrc_ext
        mujoco.mj_step2(m, d)
        self.tau_applied[:] = tau
        self.effort[:] = tau + d.qfrc_gravcomp
        self.truth_tau_ext[:] = self.qfrc_ext + d.qfrc_constraint
        self.truth_wrench[:] = wrench
        if self.surface_geom is not None and d.ncon:
            self.truth_wrench += self._contact_wrench(p_tcp)
        if d.xfrc_applied.any():  # a perturbation from MuJoCo's viewer (Ctrl + right drag)
            self._add_perturbation(p_tcp)
        self.step_count += 1

    def simulation_fault(self) -> str | None:
        """Why the state after the last :meth:`step` is not a state of the robot, or None: a
        warning MuJoCo raised since the last call (mjWARN_BADQACC: "Nan, Inf or huge value in
        QACC", after which MuJoCo has reset the state to its model's qpos0; BADQPOS, BADQVEL,
        a full contact or constraint buffer) or a non-finite q or qd. The reason starts with
        ``simulation_unstable``."""
        counts = self.data.warning.number
        if not np.array_equal(counts, self._warnings_seen):
            i = int(np.flatnonzero(counts != self._warnings_seen)[0])
            self._warnings_seen[:] = counts
            info = int(self.data.warning[i].lastinfo)
            name = mujoco.mjtWarning(i).name
            text = mujoco.mju_warningText(mujoco.mjtWarning(i), info).rstrip(".")
            if name in ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC") \
                    and 0 <= info < N_JOINTS:
                text += f"; DOF {info} is {JOINT_NAMES[info]}, and MuJoCo reset the state to q = 0"
            return f"simulation_unstable: MuJoCo {name}: {text}"
        d = self.data
        if not kernels.all_finite3(d.qpos, d.qvel, self.tau_applied):
            return f"simulation_unstable: state not finite: q {d.qpos.tolist()}, " \
                   f"qd {d.qvel.tolist()}"
        return None

    def _add_perturbation(self, p_tcp: np.ndarray) -> None:
        """Add the Cartesian forces MuJoCo applied at body centres of mass (``xfrc_applied``,
        set by the interactive viewer) to the ground truth: their joint torques, and their
        wrench about the TCP (base frame)."""
        m, d = self.model, self.data
        qfrc = np.zeros(m.nv)
        for b in np.flatnonzero(np.any(d.xfrc_applied != 0.0, axis=1)):
            f, mu = d.xfrc_applied[b, :3], d.xfrc_applied[b, 3:]
            mujoco.mj_applyFT(m, d, f, mu, d.xipos[b], int(b), qfrc)
            self.truth_wrench[:3] += f
            self.truth_wrench[3:] += mu + np.cross(d.xipos[b] - p_tcp, f)
        self.truth_tau_ext += qfrc

    def _contact_wrench(self, p_tcp: np.ndarray) -> np.ndarray:
        """Wrench of the surface on the robot about the TCP (base frame)."""
        m, d = self.model, self.data
        out = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            if self.surface_geom not in (c.geom1, c.geom2):
                continue
            mujoco.mj_contactForce(m, d, i, self._cf)
            frame = c.frame.reshape(3, 3)
            f = frame.T @ self._cf[:3]  # force of geom1 on geom2, world frame
            if c.geom2 == self.surface_geom:
                f = -f  # the robot is geom1: it receives the opposite force
            out[:3] += f
            out[3:] += np.cross(c.pos - p_tcp, f)
        return out

    def lowest_point_z(self, bodies=("panda_hand", "panda_leftfinger", "panda_rightfinger")
                       ) -> float:
        """Height [m] of the lowest collision point of ``bodies`` (default the hand and its
        fingers) in the current state, base frame: mesh vertices and box corners (for placing a
        table under the fingertips)."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        ids = {m.body(name).id for name in bodies}
        low = np.inf
        for g in range(m.ngeom):
            if m.geom_bodyid[g] not in ids:
                continue
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                mid = m.geom_dataid[g]
                local = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
            elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                local = corners * m.geom_size[g]
            else:
                local = np.zeros((1, 3))  # other primitives: their centre (none in this URDF)
            world = d.geom_xpos[g] + local @ d.geom_xmat[g].reshape(3, 3).T
            low = min(low, float(world[:, 2].min()))
        return low

    def tcp_pose(self):
        """True TCP pose (position (3,), rotation (3, 3)) of the current state."""
        mujoco.mj_kinematics(self.model, self.data)
        return (self.data.xpos[self.tcp_body].copy(),
                self.data.xmat[self.tcp_body].reshape(3, 3).copy())
