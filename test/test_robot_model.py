"""Tests of core.robot_model (Pinocchio) against the MuJoCo plant built from the same URDF.

Oracles: MuJoCo's own dynamics (mj_fullM, qfrc_bias, mj_jac) for B(q), C(q, qd) qd + g(q) and the
TCP Jacobian; central finite differences for B_dot, the Jacobian and the friction derivative; the
URDF text parsed here with ElementTree; and one MuJoCo step predicted from the Pinocchio model
(B qdd + C qd + g = tau - tau_f + J^T h), which also pins the sign of tau_ext = J^T h.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from sensorless_impedance.core.conventions import (
    DT,
    FRICTION_P1,
    FRICTION_P2,
    FRICTION_P3,
    JOINT_NAMES,
    N_JOINTS,
    Q_MAX,
    Q_MIN,
    QD_MAX,
    TAU_MAX,
    TAU_RATE_MAX,
    TCP_FRAME,
)
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.plant import PandaPlant, build_mujoco_model
from sensorless_impedance.core.robot_model import (
    RobotModel,
    friction_derivative,
    friction_torque,
    panda_urdf_text,
)
from sensorless_impedance.core.rotations import log_so3

N_CONFIGS = 20
H = 1e-6  # finite-difference step [rad] or [rad/s]


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return build_mujoco_model(make_config("plant"))


@pytest.fixture(scope="module")
def states():
    """20 random (q, qd) within the joint position and velocity limits, seeded."""
    rng = np.random.default_rng(2024)
    q = rng.uniform(Q_MIN, Q_MAX, (N_CONFIGS, N_JOINTS))
    qd = rng.uniform(-QD_MAX, QD_MAX, (N_CONFIGS, N_JOINTS))
    return list(zip(q, qd, strict=True))


def _mujoco_state(m: mujoco.MjModel, q, qd=None) -> mujoco.MjData:
    d = mujoco.MjData(m)
    d.qpos[:] = q
    d.qvel[:] = 0.0 if qd is None else qd
    mujoco.mj_forward(m, d)
    return d


def _mujoco_mass(m, d) -> np.ndarray:
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    return M


def _mujoco_tcp_jacobian(m, d) -> np.ndarray:
    """(6, 7) [linear; angular] Jacobian of the TCP point, world axes."""
    body = m.body(TCP_FRAME).id
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jacp, jacr, d.xpos[body], body)
    return np.vstack([jacp, jacr])


def _rel(a, b) -> float:
    """Largest deviation relative to the largest entry."""
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


# --------------------------------------------------------------------------------------------------
# The URDF: one source of truth
# --------------------------------------------------------------------------------------------------
def test_urdf_has_seven_actuated_joints_and_fixed_fingers():
    robot = ET.fromstring(panda_urdf_text())
    joints = {j.get("name"): j.get("type") for j in robot.findall("joint")}
    actuated = [n for n, t in joints.items() if t != "fixed"]
    assert actuated == list(JOINT_NAMES)
    assert all(joints[n] == "revolute" for n in JOINT_NAMES)
    fingers = [n for n in joints if "finger" in n]
    assert sorted(fingers) == ["panda_finger_joint1", "panda_finger_joint2"]
    assert all(joints[n] == "fixed" for n in fingers)
    assert TCP_FRAME in {link.get("name") for link in robot.findall("link")}


def test_both_models_have_the_urdf_joints_and_limits(model, mj_model):
    assert model.model.nq == model.model.nv == N_JOINTS
    assert tuple(model.model.names[1:]) == JOINT_NAMES
    assert mj_model.nv == N_JOINTS
    assert tuple(mj_model.joint(i).name for i in range(mj_model.njnt)) == JOINT_NAMES
    # The URDF's limits are Franka's (conventions).
    np.testing.assert_allclose(model.q_min, Q_MIN, atol=1e-12)
    np.testing.assert_allclose(model.q_max, Q_MAX, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# Pinocchio vs MuJoCo
# --------------------------------------------------------------------------------------------------
def test_mass_matrix_matches_mujoco(model, mj_model, states):
    for q, _ in states:
        d = _mujoco_state(mj_model, q)
        B = model.mass_matrix(q)
        np.testing.assert_allclose(B, B.T, atol=0)
        assert np.linalg.eigvalsh(B).min() > 0.0
        assert _rel(B, _mujoco_mass(mj_model, d)) < 1e-9


def test_bias_forces_match_mujoco(model, mj_model, states):
    """C(q, qd) qd + g(q) is MuJoCo's qfrc_bias; g(q) alone is it at qd = 0."""
    for q, qd in states:
        d = _mujoco_state(mj_model, q, qd)
        assert _rel(model.nonlinear_effects(q, qd), d.qfrc_bias) < 1e-9
        d0 = _mujoco_state(mj_model, q)
        assert _rel(model.gravity(q), d0.qfrc_bias) < 1e-9


def test_tcp_jacobian_and_pose_match_mujoco(model, mj_model, states):
    body = mj_model.body(TCP_FRAME).id
    for q, _ in states:
        d = _mujoco_state(mj_model, q)
        J = model.jacobian(q)
        assert J.shape == (6, N_JOINTS)
        np.testing.assert_allclose(J, _mujoco_tcp_jacobian(mj_model, d), atol=1e-10)
        p, R = model.forward_kinematics(q)
        np.testing.assert_allclose(p, d.xpos[body], atol=1e-12)
        np.testing.assert_allclose(R, d.xmat[body].reshape(3, 3), atol=1e-12)
        p2, R2, J2 = model.pose_and_jacobian(q)
        np.testing.assert_allclose(p2, p, atol=0)
        np.testing.assert_allclose(R2, R, atol=0)
        np.testing.assert_allclose(J2, J, atol=0)


def test_plant_tcp_pose_is_the_forward_kinematics_of_its_q(model):
    plant = PandaPlant(make_config("plant"))
    q = 0.5 * (Q_MIN + Q_MAX) + 0.3
    plant.reset(q)
    p, R = plant.tcp_pose()
    p_fk, R_fk = model.forward_kinematics(np.asarray(plant.q))
    np.testing.assert_allclose(p, p_fk, atol=1e-12)
    np.testing.assert_allclose(R, R_fk, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# Coriolis matrix and Jacobian against finite differences
# --------------------------------------------------------------------------------------------------
def test_coriolis_matrix_gives_the_bias_and_b_dot_minus_2c_is_skew(model, states):
    for q, qd in states:
        C = model.coriolis_matrix(q, qd)
        np.testing.assert_allclose(C @ qd + model.gravity(q), model.nonlinear_effects(q, qd),
                                   atol=1e-9 * (1 + np.abs(model.nonlinear_effects(q, qd)).max()))
        B_dot = (model.mass_matrix(q + H * qd) - model.mass_matrix(q - H * qd)) / (2 * H)
        N = B_dot - 2.0 * C
        scale = np.abs(B_dot).max() + np.abs(C).max()
        assert np.abs(N + N.T).max() < 1e-7 * scale
        # Not trivially satisfied: C itself is not skew, and B_dot is not zero.
        assert np.abs(C + C.T).max() > 1e-3 * scale


def test_jacobian_matches_finite_differences_of_forward_kinematics(model, states):
    for q, _ in states[:10]:
        J = model.jacobian(q)
        _, R0 = model.forward_kinematics(q)
        J_fd = np.zeros((6, N_JOINTS))
        for i in range(N_JOINTS):
            e = np.zeros(N_JOINTS)
            e[i] = H
            p_plus, R_plus = model.forward_kinematics(q + e)
            p_minus, R_minus = model.forward_kinematics(q - e)
            J_fd[:3, i] = (p_plus - p_minus) / (2 * H)
            J_fd[3:, i] = (log_so3(R_plus @ R0.T) - log_so3(R_minus @ R0.T)) / (2 * H)
        np.testing.assert_allclose(J, J_fd, atol=1e-7)


# --------------------------------------------------------------------------------------------------
# Friction (Gaz et al.)
# --------------------------------------------------------------------------------------------------
def test_friction_is_zero_at_rest():
    np.testing.assert_allclose(friction_torque(np.zeros(N_JOINTS)), 0.0, atol=1e-15)
    np.testing.assert_allclose(RobotModel(friction_scale=2.0).friction(np.zeros(N_JOINTS)), 0.0,
                               atol=1e-15)


def test_friction_opposes_motion_and_increases_with_velocity():
    v = np.linspace(-2.0, 2.0, 801)
    tau = np.array([friction_torque(np.full(N_JOINTS, x)) for x in v])  # (801, 7)
    assert np.all(np.diff(tau, axis=0) > 0.0)  # strictly increasing per joint
    moving = v != 0.0
    # tau_f is the torque to ADD to overcome friction: same sign as the velocity.
    assert np.all(tau[moving] * v[moving, None] > 0.0)
    # Saturation levels of the sigmoid: p1 - offset for large +qd, -offset for large -qd.
    offset = FRICTION_P1 / (1.0 + np.exp(-FRICTION_P2 * FRICTION_P3))
    np.testing.assert_allclose(friction_torque(np.full(N_JOINTS, 10.0)), FRICTION_P1 - offset,
                               rtol=1e-9)
    np.testing.assert_allclose(friction_torque(np.full(N_JOINTS, -10.0)), -offset, rtol=1e-9)


def test_friction_scale_is_linear():
    rng = np.random.default_rng(7)
    qd = rng.uniform(-1.0, 1.0, N_JOINTS)
    np.testing.assert_allclose(friction_torque(qd, 2.5), 2.5 * friction_torque(qd), rtol=1e-14)
    np.testing.assert_allclose(RobotModel(friction_scale=0.5).friction(qd),
                               0.5 * friction_torque(qd), rtol=1e-14)


def test_friction_derivative_matches_finite_differences():
    rng = np.random.default_rng(8)
    for qd in rng.uniform(-1.0, 1.0, (20, N_JOINTS)):
        fd = np.zeros(N_JOINTS)
        for i in range(N_JOINTS):
            e = np.zeros(N_JOINTS)
            e[i] = H
            fd[i] = (friction_torque(qd + e) - friction_torque(qd - e))[i] / (2 * H)
        np.testing.assert_allclose(friction_derivative(qd), fd, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(friction_derivative(qd, 3.0), 3.0 * friction_derivative(qd),
                                   rtol=1e-14)


# --------------------------------------------------------------------------------------------------
# Model-mismatch knobs of the plant
# --------------------------------------------------------------------------------------------------
def test_link_mass_scale_scales_b_and_g(mj_model, states):
    """All link masses and inertias times s: B and g times s exactly (the fixed base, the massless
    link8 and the TCP frame do not enter)."""
    scaled = build_mujoco_model(make_config("plant", {"link_mass_scale": 1.7}))
    for q, _ in states[:5]:
        d1, ds = _mujoco_state(mj_model, q), _mujoco_state(scaled, q)
        np.testing.assert_allclose(_mujoco_mass(scaled, ds), 1.7 * _mujoco_mass(mj_model, d1),
                                   rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ds.qfrc_bias, 1.7 * d1.qfrc_bias, rtol=1e-10, atol=1e-10)


def test_armature_adds_to_the_diagonal_of_b(model, mj_model, states):
    armature = 0.01 * np.arange(1, N_JOINTS + 1)  # distinct per joint: checks the joint order
    plant_arm = build_mujoco_model(make_config("plant", {"armature": tuple(armature)}))
    model_arm = RobotModel(armature=armature)
    for q, _ in states[:5]:
        B = _mujoco_mass(mj_model, _mujoco_state(mj_model, q))
        np.testing.assert_allclose(_mujoco_mass(plant_arm, _mujoco_state(plant_arm, q)),
                                   B + np.diag(armature), rtol=0, atol=1e-12)
        np.testing.assert_allclose(model_arm.mass_matrix(q),
                                   model.mass_matrix(q) + np.diag(armature), rtol=0, atol=1e-12)


def test_payload_adds_a_point_mass_at_the_tcp(model, mj_model, states):
    m_load = 1.2  # [kg]
    loaded = build_mujoco_model(make_config("plant", {"payload_mass": m_load}))
    gravity = np.array(mj_model.opt.gravity)
    for q, _ in states[:5]:
        J = model.jacobian(q)
        Jv, Jw = J[:3], J[3:]
        expected_B = model.mass_matrix(q) + m_load * Jv.T @ Jv + 1e-4 * m_load * Jw.T @ Jw
        dl = _mujoco_state(loaded, q)
        np.testing.assert_allclose(_mujoco_mass(loaded, dl), expected_B, rtol=0, atol=1e-10)
        np.testing.assert_allclose(dl.qfrc_bias, model.gravity(q) - Jv.T @ (m_load * gravity),
                                   rtol=0, atol=1e-9)


def test_default_plant_matches_the_model():
    """The defaults have no mismatch: no armature, unit scales, no payload."""
    cfg = make_config("plant")
    assert cfg.link_mass_scale == 1.0 and cfg.friction_scale == 1.0 and cfg.payload_mass == 0.0
    np.testing.assert_array_equal(cfg.armature, np.zeros(N_JOINTS))


# --------------------------------------------------------------------------------------------------
# One plant step predicted from the Pinocchio model (dynamics, friction knob, tau_ext sign)
# --------------------------------------------------------------------------------------------------
def test_plant_step_follows_the_model_dynamics_and_tau_ext_is_j_transpose_h(model):
    friction_scale = 2.0
    cfg = make_config("plant", {"noise_position": 0.0, "noise_velocity": 0.0,
                                "torque_limits": False, "friction_scale": friction_scale})
    plant = PandaPlant(cfg)
    rng = np.random.default_rng(11)
    for _ in range(5):
        q0 = rng.uniform(Q_MIN + 0.2, Q_MAX - 0.2)
        qd0 = rng.uniform(-0.5, 0.5, N_JOINTS)
        tau = model.gravity(q0) + rng.uniform(-3.0, 3.0, N_JOINTS)
        h = np.concatenate([rng.uniform(-20.0, 20.0, 3), rng.uniform(-2.0, 2.0, 3)])
        plant.reset(q0)
        plant.data.qvel[:] = qd0
        plant.step(tau, h)

        J = model.jacobian(q0)
        qdd = np.linalg.solve(model.mass_matrix(q0),
                              tau - friction_scale * friction_torque(qd0) + J.T @ h
                              - model.nonlinear_effects(q0, qd0))
        qd1 = qd0 + DT * qdd  # semi-implicit Euler, as the EKF's discretisation
        q1 = q0 + DT * qd1
        np.testing.assert_allclose(plant.qd, qd1, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(plant.q, q1, rtol=0, atol=1e-12)
        # Ground truth: tau_ext = J^T h (the environment's torque on the joints), h as applied.
        np.testing.assert_allclose(plant.truth_tau_ext, J.T @ h, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(plant.truth_wrench, h, atol=0)
        q_meas, qd_meas, effort = plant.measure()  # no noise configured
        np.testing.assert_allclose(q_meas, q1, atol=1e-15)
        np.testing.assert_allclose(qd_meas, qd1, atol=1e-15)
        np.testing.assert_allclose(effort, tau, atol=1e-12)
        assert plant.time == pytest.approx(DT)


def test_plant_reset_holds_the_robot_at_rest(model):
    cfg = make_config("plant", {"noise_position": 0.0, "noise_velocity": 0.0})
    plant = PandaPlant(cfg)
    q0 = np.array([0.3, -0.5, 0.2, -2.0, 0.1, 1.4, 0.6])
    plant.reset(q0)
    _, _, effort = plant.measure()
    np.testing.assert_allclose(effort, model.gravity(q0), rtol=1e-9)
    for _ in range(10):
        plant.step(model.gravity(q0), np.zeros(6))
    np.testing.assert_allclose(plant.q, q0, atol=1e-12)
    np.testing.assert_allclose(plant.qd, 0.0, atol=1e-10)


def test_plant_limits_torque_rate_and_magnitude(model):
    plant = PandaPlant(make_config("plant"))
    q0 = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.7])
    plant.reset(q0)
    g = model.gravity(q0)
    step = TAU_RATE_MAX * DT  # [Nm] per period
    np.testing.assert_allclose(plant.limit_command(g + 10.0), g + step, rtol=1e-12)
    np.testing.assert_allclose(plant.limit_command(g - 0.5 * step), g - 0.5 * step, rtol=1e-12)
    # Near the magnitude limit, the rate allows more but the magnitude clips at Franka's.
    plant.tau_applied[:] = TAU_MAX - 0.5 * step
    np.testing.assert_allclose(plant.limit_command(TAU_MAX * 3.0), TAU_MAX, rtol=1e-12)
    plant.tau_applied[:] = -TAU_MAX + 0.5 * step
    np.testing.assert_allclose(plant.limit_command(-TAU_MAX * 3.0), -TAU_MAX, rtol=1e-12)
    # Applied by step(): the torque that acted over the period is the limited one.
    plant.reset(q0)
    plant.step(g + 10.0, np.zeros(6))
    np.testing.assert_allclose(plant.tau_applied, g + step, rtol=1e-12)
    with pytest.raises(ValueError, match="7 finite values"):
        plant.limit_command(np.full(N_JOINTS, np.nan))
    with pytest.raises(ValueError, match="7 finite values"):
        plant.limit_command(np.zeros(6))


def test_the_jacobians_in_one_call_are_the_jacobian_of_each_configuration(model):
    """RobotModel.jacobians (the compiled chain kinematics, a replay's wrenches) against
    Pinocchio's frame Jacobian of each configuration, across the joint range."""
    rng = np.random.default_rng(21)
    q = rng.uniform(model.q_min, model.q_max, size=(200, N_JOINTS))
    assert model.tool is not None, "the Panda's TCP is fixed to its last link"
    bulk = model.jacobians(q)
    one = np.stack([model.jacobian(qk) for qk in q])
    assert np.abs(bulk - one).max() < 1e-14 and np.abs(one).max() > 0.5
    # A TCP frame the kernel does not cover (on another link) is left to Pinocchio.
    other = RobotModel()
    other.tool = None
    assert np.array_equal(other.jacobians(q[:5]), one[:5])


def test_a_tcp_on_another_link_has_no_compiled_jacobian():
    import pinocchio as pin

    from sensorless_impedance.core.robot_model import tool_parameters

    model = RobotModel()
    assert tool_parameters(model.model, model.tcp_id) is not None
    on_link4 = model.model.addFrame(pin.Frame("on_link4", 4, 0, pin.SE3.Identity(),
                                              pin.FrameType.OP_FRAME))
    assert tool_parameters(model.model, on_link4) is None
