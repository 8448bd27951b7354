"""Tests of the impedance behaviour: the outer law alone, then the ACTUAL TCP of the closed loop.

ImpedanceLaw alone (eq. 1-2): under a constant wrench the compliant frame settles at F/K and, for
a small twist, at the rotation mu/K; with critical damping it does not overshoot, with damping
ratio zeta it overshoots by exp(-pi zeta / sqrt(1 - zeta^2)).

Closed loop (core.runner.ClosedLoop, the plant's true joint positions through forward kinematics):
under a constant push the TCP yields F/K (and mu/K under a twist) within 5% (issue 2, section 5)
whether the impedance loop closes on the ground-truth wrench, the EKF's or the momentum
observer's; under stiff position control ('none') it barely moves. The TCP moves ALONG the
applied force: an estimate with the wrong sign would make it move INTO the push.
"""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.conventions import DT, Q_READY
from sensorless_impedance.core.impedance import ImpedanceLaw
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.rotations import exp_so3, log_so3, s_omega
from sensorless_impedance.core.runner import ClosedLoop, RunSettings

MASS = np.array([5.0, 5.0, 5.0, 1.0, 1.0, 1.0])  # [kg, kg m^2]
STIFFNESS = np.array([2000.0, 2000.0, 2000.0, 100.0, 100.0, 100.0])  # [N/m, Nm/rad]


def _damping(zeta) -> np.ndarray:
    return 2.0 * np.asarray(zeta) * np.sqrt(MASS * STIFFNESS)


def _simulate(law: ImpedanceLaw, h: np.ndarray, seconds: float):
    """Step the law under the constant wrench h; (p_c (n, 3), R_c (n, 3, 3), twist (n, 6))."""
    n = int(round(seconds / DT))
    p, R, tw = np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros((n, 6))
    for k in range(n):
        law.step(h, DT)
        p[k], R[k], tw[k] = law.p_c, law.R_c, law.twist
    return p, R, tw


P_D = np.array([0.3, -0.1, 0.5])
R_D = exp_so3(np.array([0.4, -0.7, 1.1]))  # an equilibrium orientation far from the identity


# --------------------------------------------------------------------------------------------------
# The law alone
# --------------------------------------------------------------------------------------------------
def test_translation_settles_at_f_over_k_without_overshoot():
    force = np.array([10.0, -20.0, 5.0])  # [N]
    law = ImpedanceLaw(MASS, STIFFNESS, _damping(1.0), P_D, R_D)
    p, R, _ = _simulate(law, np.concatenate([force, np.zeros(3)]), 1.0)  # 20 sqrt(M/K)
    expected = force / STIFFNESS[:3]
    np.testing.assert_allclose(p[-1] - P_D, expected, rtol=1e-5)
    along = (p - P_D) / expected  # per axis, 0 -> 1
    assert along.max() < 1.0 + 1e-3  # critically damped: no overshoot
    assert np.all(np.diff(along, axis=0) > -1e-9)  # monotonic approach
    np.testing.assert_allclose(R[-1], R_D, atol=1e-12)  # a force does not rotate the frame


@pytest.mark.parametrize("zeta", [0.3, 0.6])
def test_overshoot_follows_the_damping_ratio(zeta):
    force = np.array([0.0, 0.0, -20.0])
    law = ImpedanceLaw(MASS, STIFFNESS, _damping(zeta), P_D, R_D)
    p, _, _ = _simulate(law, np.concatenate([force, np.zeros(3)]), 1.0)
    along = (p[:, 2] - P_D[2]) / (force[2] / STIFFNESS[2])
    overshoot = along.max() - 1.0
    expected = np.exp(-np.pi * zeta / np.sqrt(1.0 - zeta**2))
    assert overshoot == pytest.approx(expected, abs=0.02)
    # Peak time pi / (omega_n sqrt(1 - zeta^2)).
    omega_n = np.sqrt(STIFFNESS[2] / MASS[2])
    t_peak = (np.argmax(along) + 1) * DT
    assert t_peak == pytest.approx(np.pi / (omega_n * np.sqrt(1.0 - zeta**2)), rel=0.03)


def test_rotation_settles_at_mu_over_k_for_a_small_twist():
    mu = np.array([0.3, -0.5, 0.8])  # [Nm] base frame: ~0.01 rad against 100 Nm/rad
    law = ImpedanceLaw(MASS, STIFFNESS, _damping(1.0), P_D, R_D)
    p, R, tw = _simulate(law, np.concatenate([np.zeros(3), mu]), 2.0)  # 20 sqrt(M/K)
    rotation = log_so3(R[-1] @ R_D.T)  # base frame, rotation vector [rad]
    expected = mu / STIFFNESS[3:]
    np.testing.assert_allclose(rotation, expected, atol=0.03 * np.linalg.norm(expected))
    # The exact equilibrium of eq. (2): K phi = S_omega(phi)^T R_d^T mu.
    phi = law.phi
    np.testing.assert_allclose(STIFFNESS[3:] * phi, s_omega(phi).T @ R_D.T @ mu, rtol=1e-6)
    np.testing.assert_allclose(p[-1], P_D, atol=1e-15)  # a torque does not move the point
    np.testing.assert_allclose(tw[-1], 0.0, atol=1e-8)
    # Critically damped: the angle about mu's direction never exceeds the final one.
    axis = mu / np.linalg.norm(mu)
    angles = np.array([log_so3(Rk @ R_D.T) @ axis for Rk in R])
    assert angles.max() < (rotation @ axis) * (1.0 + 1e-3)


def test_twist_output_is_the_rate_of_the_compliant_pose():
    """twist = [pd_c; omega_c] (base frame): finite differences of p_c and R_c."""
    law = ImpedanceLaw(MASS, STIFFNESS, _damping(0.7), P_D, R_D)
    p, R, tw = _simulate(law, np.array([5.0, -3.0, 8.0, 0.4, 0.6, -0.5]), 0.3)
    v_fd = (p[1:] - p[:-1]) / DT
    np.testing.assert_allclose(tw[1:, :3], v_fd, rtol=1e-9, atol=1e-12)  # semi-implicit Euler
    omega_fd = np.array([log_so3(R[k + 1] @ R[k].T) / DT for k in range(len(R) - 1)])
    scale = np.abs(tw[:, 3:]).max()
    assert scale > 1e-3
    # O(dt) apart: omega of the end point vs the mean rate over the step.
    np.testing.assert_allclose(tw[1:, 3:], omega_fd, atol=0.02 * scale)


def test_moving_the_equilibrium_keeps_the_compliant_pose_and_settles_at_the_new_one():
    force = np.array([0.0, 10.0, 0.0])
    law = ImpedanceLaw(MASS, STIFFNESS, _damping(1.0), P_D, R_D)
    _simulate(law, np.concatenate([force, np.zeros(3)]), 0.1)
    p_before, R_before = law.p_c.copy(), law.R_c.copy()
    p_d2 = P_D + np.array([0.02, 0.0, -0.01])
    R_d2 = exp_so3(np.array([0.0, 0.0, 0.01])) @ R_D
    law.set_equilibrium(p_d2, R_d2)
    np.testing.assert_allclose(law.p_c, p_before, atol=1e-15)
    np.testing.assert_allclose(law.R_c, R_before, atol=1e-12)
    p, R, _ = _simulate(law, np.concatenate([force, np.zeros(3)]), 2.0)
    np.testing.assert_allclose(p[-1], p_d2 + force / STIFFNESS[:3], atol=1e-7)
    np.testing.assert_allclose(R[-1], R_d2, atol=1e-7)


# --------------------------------------------------------------------------------------------------
# The closed loop: the ACTUAL TCP
# --------------------------------------------------------------------------------------------------
PUSH = np.array([0.0, 0.0, -20.0, 0.0, 0.0, 0.0])  # [N] down, base frame
PUSH_X = np.array([15.0, 0.0, 0.0, 0.0, 0.0, 0.0])
TWIST = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 2.0])  # [Nm] about +z, base frame
T_ON, RAMP = 0.1, 0.2  # [s] onset of the raised-cosine ramp and its length
#: Simulated seconds to settle: the translational impedance (M 5 kg, K 2000 N/m) in ~0.3 s,
#: the rotational one (M 10 kg m^2, K 100 Nm/rad: sqrt(M/K) = 0.32 s) in ~3 s.
SECONDS = {"push": 1.2, "push_x": 1.2, "twist": 3.5}
WRENCHES = {"push": PUSH, "push_x": PUSH_X, "twist": TWIST}
K_DEFAULT = np.array(make_config("controller").stiffness)


def _ramped(h: np.ndarray):
    def wrench(t: float) -> np.ndarray:
        s = float(np.clip((t - T_ON) / RAMP, 0.0, 1.0))
        return h * (0.5 - 0.5 * np.cos(np.pi * s))

    return wrench


_RUNS: dict = {}


def _tcp_displacement(source: str, case: str) -> np.ndarray:
    """Settled displacement [dp (3) [m]; rotation vector (3) [rad]] of the plant's true TCP from
    its start pose, averaged over the last 0.2 s; runs cached per (source, case)."""
    key = (source, case)
    if key not in _RUNS:
        model = RobotModel()
        loop = ClosedLoop(RunSettings(wrench_source=source, momentum_sweep=()),
                          _ramped(WRENCHES[case]), Q_READY)
        p0, R0 = loop.plant.tcp_pose()
        log = loop.run(int(round(SECONDS[case] / DT)))
        poses = [model.forward_kinematics(q) for q in log.q_true[-200:]]
        dp = np.mean([p - p0 for p, _ in poses], axis=0)
        rot = np.mean([log_so3(R @ R0.T) for _, R in poses], axis=0)
        # The plant's own pose agrees with the FK of its joint positions.
        p_end, _ = loop.plant.tcp_pose()
        np.testing.assert_allclose(p_end, model.forward_kinematics(np.asarray(loop.plant.q))[0],
                                   atol=1e-12)
        _RUNS[key] = np.concatenate([dp, rot])
    return _RUNS[key]


@pytest.mark.parametrize("source", ["truth", "ekf", "momentum"])
@pytest.mark.parametrize("case", ["push", "push_x", "twist"])
def test_actual_tcp_yields_wrench_over_stiffness(source, case):
    h = WRENCHES[case]
    expected = h / K_DEFAULT  # [m] x3, [rad] x3
    disp = _tcp_displacement(source, case)
    axis = int(np.argmax(np.abs(h)))
    # Sign first (the pitfall of issue 2): the TCP yields ALONG the push, not into it.
    assert disp[axis] * h[axis] > 0.0, f"TCP moved against the applied wrench: {disp}"
    assert disp[axis] == pytest.approx(expected[axis], rel=0.05)
    # The other axes of the same kind (translation or rotation) stay put.
    part = disp[:3] if axis < 3 else disp[3:]
    assert np.abs(np.delete(part, axis % 3)).max() < 0.05 * abs(expected[axis])


@pytest.mark.parametrize("case", ["push", "twist"])
def test_stiff_position_control_barely_moves(case):
    h = WRENCHES[case]
    axis = int(np.argmax(np.abs(h)))
    expected = h[axis] / K_DEFAULT[axis]
    disp = _tcp_displacement("none", case)
    assert abs(disp[axis]) < 0.05 * abs(expected)
