"""Rotations: XYZ Euler angles, their kinematic map S_omega, and the SO(3) log/exp.

Euler convention (intrinsic x-y-z, non-singular at the identity, which is where the impedance
law lives): ``R(phi) = Rx(phi[0]) Ry(phi[1]) Rz(phi[2])``. Its angular velocity, expressed in
the frame the rotation is relative to, is ``omega = S_omega(phi) phi_dot`` with

    S_omega(phi) = [e_x, Rx(phi0) e_y, Rx(phi0) Ry(phi1) e_z],

singular only at ``phi[1] = +-pi/2``.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_matrix(phi: np.ndarray) -> np.ndarray:
    """R = Rx(phi0) Ry(phi1) Rz(phi2) for XYZ Euler angles phi (3,) [rad]."""
    a, b, c = float(phi[0]), float(phi[1]), float(phi[2])
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    cc, sc = math.cos(c), math.sin(c)
    return np.array(
        [
            [cb * cc, -cb * sc, sb],
            [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
            [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb],
        ]
    )


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """XYZ Euler angles (3,) [rad] of a rotation matrix, phi1 in [-pi/2, pi/2]."""
    sb = np.clip(R[0, 2], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-R[1, 2], R[2, 2])
    c = np.arctan2(-R[0, 1], R[0, 0])
    return np.array([a, b, c])


def s_omega(phi: np.ndarray) -> np.ndarray:
    """S_omega(phi) (3, 3): omega = S_omega(phi) phi_dot (omega in the reference frame)."""
    a, b = float(phi[0]), float(phi[1])
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    return np.array([[1.0, 0.0, sb], [0.0, ca, -sa * cb], [0.0, sa, ca * cb]])


def s_omega_dot(phi: np.ndarray, phi_dot: np.ndarray) -> np.ndarray:
    """Time derivative of S_omega(phi) (3, 3) along phi_dot."""
    a, b = phi[0], phi[1]
    da, db = phi_dot[0], phi_dot[1]
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    return np.array(
        [
            [0.0, 0.0, cb * db],
            [0.0, -sa * da, -ca * cb * da + sa * sb * db],
            [0.0, ca * da, -sa * cb * da - ca * sb * db],
        ]
    )


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of R (axis * angle, angle in [0, pi]); Pinocchio's log3."""
    return pin.log3(np.asarray(R, dtype=float))


def exp_so3(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector v (3,) [rad]; Pinocchio's exp3."""
    return pin.exp3(np.asarray(v, dtype=float))


def quaternion_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [x, y, z, w] of a rotation matrix (w >= 0)."""
    tr = np.trace(R)
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s,
                      0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    return q if q[3] >= 0.0 else -q


def matrix_from_quaternion_xyzw(q: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """Rotation matrix of quaternion [x, y, z, w]; ValueError if |q| is not within tol of 1."""
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(n - 1.0) > tol:
        raise ValueError(f"quaternion {q.tolist()} is not a unit quaternion (norm {n:.3g})")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
