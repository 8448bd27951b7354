"""Tests of core.rotations: XYZ Euler angles, S_omega and its derivative, SO(3) log/exp,
quaternions.

Oracles independent of the module: Rodrigues' formula written here, central finite differences
of the module's own maps (omega from R_dot R^T), and the closed-form quaternion of an axis-angle.
"""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.rotations import (
    euler_to_matrix,
    exp_so3,
    log_so3,
    matrix_from_quaternion_xyzw,
    matrix_to_euler,
    quaternion_xyzw_from_matrix,
    rot_x,
    rot_y,
    rot_z,
    s_omega,
    s_omega_dot,
    skew,
)

N_SAMPLES = 25
H = 1e-6  # finite-difference step [rad]


def _vee(W: np.ndarray) -> np.ndarray:
    """Vector of a (nearly) skew-symmetric matrix (its skew part)."""
    A = 0.5 * (W - W.T)
    return np.array([A[2, 1], A[0, 2], A[1, 0]])


def _rodrigues(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector v (axis * angle) [rad]."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-15:
        return np.eye(3)
    k = v / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def _random_euler(rng, n: int) -> np.ndarray:
    """(n, 3) Euler angles away from the singularity phi1 = +-pi/2."""
    phi = rng.uniform(-np.pi, np.pi, (n, 3))
    phi[:, 1] = rng.uniform(-np.pi / 2 + 0.1, np.pi / 2 - 0.1, n)
    return phi


def _random_rotvec(rng, n: int, max_angle: float = np.pi - 1e-3) -> np.ndarray:
    axes = rng.standard_normal((n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * rng.uniform(0.0, max_angle, (n, 1))


@pytest.fixture
def rng():
    return np.random.default_rng(314)


# --------------------------------------------------------------------------------------------------
# Euler angles
# --------------------------------------------------------------------------------------------------
def test_euler_to_matrix_is_rx_ry_rz_and_a_rotation(rng):
    for phi in _random_euler(rng, N_SAMPLES):
        R = euler_to_matrix(phi)
        np.testing.assert_allclose(R, rot_x(phi[0]) @ rot_y(phi[1]) @ rot_z(phi[2]), atol=1e-14)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-13)


def test_elementary_rotations_follow_the_right_hand_rule():
    a = 0.3
    np.testing.assert_allclose(rot_x(a), _rodrigues(np.array([a, 0.0, 0.0])), atol=1e-15)
    np.testing.assert_allclose(rot_y(a), _rodrigues(np.array([0.0, a, 0.0])), atol=1e-15)
    np.testing.assert_allclose(rot_z(a), _rodrigues(np.array([0.0, 0.0, a])), atol=1e-15)


def test_euler_round_trip_from_angles(rng):
    for phi in _random_euler(rng, N_SAMPLES):
        np.testing.assert_allclose(matrix_to_euler(euler_to_matrix(phi)), phi, atol=1e-12)


def test_euler_round_trip_from_matrices(rng):
    for v in _random_rotvec(rng, N_SAMPLES):
        R = _rodrigues(v)
        phi = matrix_to_euler(R)
        assert -np.pi / 2 <= phi[1] <= np.pi / 2
        np.testing.assert_allclose(euler_to_matrix(phi), R, atol=1e-12)


def test_euler_angles_of_small_rotations_are_the_rotation_vector():
    """Near the identity (where the impedance law lives) phi ~ the rotation vector."""
    v = np.array([2e-4, -3e-4, 1e-4])
    np.testing.assert_allclose(matrix_to_euler(_rodrigues(v)), v, atol=1e-7)


# --------------------------------------------------------------------------------------------------
# S_omega and its derivative
# --------------------------------------------------------------------------------------------------
def test_s_omega_maps_euler_rates_to_angular_velocity(rng):
    """omega = vee(R_dot R^T) (angular velocity in the reference frame) equals S_omega phi_dot."""
    for phi in _random_euler(rng, N_SAMPLES):
        phi_dot = rng.uniform(-2.0, 2.0, 3)
        R = euler_to_matrix(phi)
        R_dot = (euler_to_matrix(phi + H * phi_dot) - euler_to_matrix(phi - H * phi_dot)) / (2 * H)
        omega_fd = _vee(R_dot @ R.T)
        np.testing.assert_allclose(s_omega(phi) @ phi_dot, omega_fd, atol=1e-8)


def test_s_omega_is_singular_only_at_phi1_pm_half_pi(rng):
    """det S_omega = cos(phi1): the XYZ convention's singularity, far from the identity."""
    for phi in _random_euler(rng, N_SAMPLES):
        assert np.linalg.det(s_omega(phi)) == pytest.approx(np.cos(phi[1]), abs=1e-12)
    np.testing.assert_allclose(s_omega(np.zeros(3)), np.eye(3), atol=0)


def test_s_omega_dot_matches_finite_differences(rng):
    for phi in _random_euler(rng, N_SAMPLES):
        phi_dot = rng.uniform(-2.0, 2.0, 3)
        fd = (s_omega(phi + H * phi_dot) - s_omega(phi - H * phi_dot)) / (2 * H)
        np.testing.assert_allclose(s_omega_dot(phi, phi_dot), fd, atol=1e-8)


# --------------------------------------------------------------------------------------------------
# SO(3) log / exp and skew
# --------------------------------------------------------------------------------------------------
def test_exp_is_rodrigues_and_log_inverts_it(rng):
    for v in _random_rotvec(rng, N_SAMPLES):
        R = exp_so3(v)
        np.testing.assert_allclose(R, _rodrigues(v), atol=1e-12)
        np.testing.assert_allclose(log_so3(R), v, atol=1e-9)


def test_skew_is_the_cross_product(rng):
    a, b = rng.standard_normal((2, 3))
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(skew(a), -skew(a).T, atol=0)


# --------------------------------------------------------------------------------------------------
# Quaternions [x, y, z, w]
# --------------------------------------------------------------------------------------------------
def _quaternion_of_rotvec(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    axis = v / angle if angle > 0 else np.array([1.0, 0.0, 0.0])
    return np.concatenate([np.sin(angle / 2) * axis, [np.cos(angle / 2)]])


def test_matrix_from_quaternion_is_the_axis_angle_rotation(rng):
    for v in _random_rotvec(rng, N_SAMPLES):
        np.testing.assert_allclose(matrix_from_quaternion_xyzw(_quaternion_of_rotvec(v)),
                                   _rodrigues(v), atol=1e-12)


# Rotations that exercise each branch of the matrix -> quaternion conversion: positive trace,
# and the three "largest diagonal element" branches (angles close to and equal to pi).
BRANCH_ROTVECS = [
    [0.1, -0.2, 0.3],
    [np.pi, 0.0, 0.0],
    [0.0, np.pi, 0.0],
    [0.0, 0.0, np.pi],
    [3.0, 0.3, -0.2],
    [0.2, -3.0, 0.4],
    [-0.1, 0.3, 3.05],
]


@pytest.mark.parametrize("v", BRANCH_ROTVECS)
def test_quaternion_round_trip_in_every_branch(v):
    v = np.array(v, dtype=float)
    R = _rodrigues(v)
    q = quaternion_xyzw_from_matrix(R)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    assert q[3] >= 0.0
    expected = _quaternion_of_rotvec(v)
    # q and -q are the same rotation; compare up to that sign.
    assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-12
    np.testing.assert_allclose(matrix_from_quaternion_xyzw(q), R, atol=1e-12)


def test_quaternion_round_trip_random(rng):
    for v in _random_rotvec(rng, N_SAMPLES):
        R = _rodrigues(v)
        np.testing.assert_allclose(matrix_from_quaternion_xyzw(quaternion_xyzw_from_matrix(R)), R,
                                   atol=1e-12)


def test_nearly_unit_quaternion_is_normalised():
    q = np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)]) * (1.0 + 5e-4)  # within the 1e-3 tolerance
    R = matrix_from_quaternion_xyzw(q)
    np.testing.assert_allclose(R, _rodrigues(np.array([0.0, 0.0, 0.4])), atol=1e-12)


@pytest.mark.parametrize(
    "q",
    [
        [0.0, 0.0, 0.0, 0.0],  # degenerate: no rotation at all
        [1e-9, 0.0, 0.0, 0.0],
        [1.0, 1.0, 0.0, 0.0],  # norm sqrt(2)
        [0.0, 0.0, 0.0, 0.99],  # norm 0.99: outside the 1e-3 tolerance
        [np.nan, 0.0, 0.0, 1.0],
        [0.0, 0.0, 1.0],  # wrong length
    ],
)
def test_degenerate_quaternion_raises_value_error(q):
    with pytest.raises(ValueError, match="not a unit quaternion"):
        matrix_from_quaternion_xyzw(np.array(q))
