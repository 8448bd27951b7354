"""Outer 6-DoF Cartesian impedance law, eq. (1)-(2) of Roveda et al.

Translation (base frame):  M_t pdd_c + D_t pd_c + K_t (p_c - p_d) = f
Rotation (Euler angles phi of R_d^T R_c, XYZ, see :mod:`.rotations`):

    M_r phidd + D_r phid + K_r phi = S_omega(phi)^T R_d^T mu,

so the rotational spring acts on the relative rotation from the equilibrium frame R_d to the
compliant frame R_c, and the torque ``mu`` (base frame) is brought into the equilibrium frame
and onto the Euler coordinates by the transpose of S_omega. ``h = [f; mu]`` is the wrench the
ENVIRONMENT applies at the TCP (base frame), so the compliant frame yields along ``h``.

The state is ``xi = [p_c - p_d; phi]`` (6,) and its rate ``xid`` (6,); integration is
semi-implicit Euler at the control period. Outputs: the compliant pose (p_c [m], R_c) and its
twist ``twist = [pd_c; omega_c]`` (base frame, [m/s; rad/s]).
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .rotations import matrix_to_euler, s_omega


class ImpedanceLaw:
    """State of the compliant frame; ``step(h, dt)`` advances it one sample.

    Args:
        mass, stiffness, damping: (6,) diagonal M, K, D
            [kg | kg m^2, N/m | Nm/rad, N s/m | Nm s/rad].
        p_d, R_d: equilibrium pose (3,) [m], (3, 3).
    """

    def __init__(self, mass, stiffness, damping, p_d, R_d):
        self.set_gains(mass, stiffness, damping)
        self.p_d = np.array(p_d, dtype=float)
        self.R_d = np.array(R_d, dtype=float)
        self.xi = np.zeros(6)
        self.xid = np.zeros(6)
        self.p_c = self.p_d.copy()
        self.R_c = self.R_d.copy()
        self.twist = np.zeros(6)  # xd_imp [pd_c; omega_c]

    def set_gains(self, mass, stiffness, damping) -> None:
        self.mass = np.array(mass, dtype=float)
        self.stiffness = np.array(stiffness, dtype=float)
        self.damping = np.array(damping, dtype=float)

    @property
    def phi(self) -> np.ndarray:
        """Euler angles of R_d^T R_c (3,) [rad]."""
        return self.xi[3:]

    def set_equilibrium(self, p_d, R_d) -> None:
        """Move x^d; the compliant pose and twist are kept (the spring now pulls to the new x^d)."""
        omega = self.twist[3:].copy()
        self.p_d = np.array(p_d, dtype=float)
        self.R_d = np.array(R_d, dtype=float)
        self.xi[:3] = self.p_c - self.p_d  # p_c, R_c are kept (updated in place by step)
        self.xi[3:] = matrix_to_euler(self.R_d.T @ self.R_c)
        self.xid[3:] = np.linalg.solve(s_omega(self.xi[3:]), self.R_d.T @ omega)

    def step(self, h: np.ndarray, dt: float) -> None:
        """Advance the compliant frame by dt [s] under the external wrench h (6,)."""
        kernels.impedance_step(self.xi, self.xid, self.mass, self.damping, self.stiffness,
                               self.p_d, self.R_d, np.asarray(h, dtype=float), float(dt),
                               self.p_c, self.R_c, self.twist)
