"""The EKFs' compiled sample (core.kernels: chain_covariance_predict, joseph_update,
paper_ekf_step, commanded_ekf_step, gaz_applied_torque) against NumPy expressions of the same
formulas: the dense ``F P F^T + G diag(torque_var) G^T + Q``, the Joseph form with
``H = [I 0]`` and ``K = P H^T S^-1`` by ``numpy.linalg.solve``.

The kernels sum in another order than the dense products, so their results agree to rounding,
not bit for bit. Over a closed-loop run the filters' estimates agree with a NumPy filter built
from those formulas to TAU_TOL: each step adds rounding of about 1e-16 relative, the filter
(stable, its gain contracting) does not accumulate it, and the paper bag's 51 000 samples
differ from the dense products by ~1e-10 Nm.
"""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core import kernels
from sensorless_impedance.core.conventions import DT, N_JOINTS, Q_READY
from sensorless_impedance.core.ekf import PaperEKF
from sensorless_impedance.core.ekf_commanded import CommandedTorqueEKF
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel, friction_derivative
from sensorless_impedance.core.runner import ClosedLoop, RunSettings

N = N_JOINTS
NZ = 2 * N
#: |tau_ext of a kernel filter - tau_ext of the NumPy filter| allowed [Nm] (module docstring).
TAU_TOL = 1e-9
WRENCH = np.array([6.0, -4.0, -10.0, 0.3, -0.2, 0.5])  # [N, Nm] at the TCP, base frame


def _dense_predict(F, P, q_diag, torque_var):
    G = F[:, -N:]
    return F @ P @ F.T + (G * torque_var) @ G.T + np.diag(q_diag)


def _dense_joseph(x, P, z, r_diag):
    """(x+, P+, K, S, y, nis) of the textbook update with an explicit H."""
    nx = len(x)
    H = np.zeros((NZ, nx))
    H[:, :NZ] = np.eye(NZ)
    R = np.diag(r_diag)
    y = z - H @ x
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    IKH = np.eye(nx) - K @ H
    return x + K @ y, IKH @ P @ IKH.T + K @ R @ K.T, K, S, y, float(y @ np.linalg.solve(S, y))


def _scaled(A, P):
    """A / sqrt(P_ii P_jj): the entries of a covariance in units of its own scale (the blocks
    of the EKFs' P differ by ten decades)."""
    d = np.sqrt(np.diag(P))
    return A / np.outer(d, d)


def _random_covariance(rng, nx):
    scales = 10.0 ** rng.uniform(-8.0, 2.0, nx)
    A = rng.standard_normal((nx, nx))
    C = A @ A.T / nx + 0.1 * np.eye(nx)
    return C * np.outer(scales, scales)


def _paper_ekf(model=None):
    c = make_config("controller")
    return PaperEKF(model or RobotModel(), make_config("ekf"), (c.kp, c.kd, c.ki), DT)


def _paper_state(rng):
    x = np.concatenate([rng.uniform(-1, 1, N), Q_READY + rng.uniform(-0.3, 0.3, N),
                        rng.uniform(-0.5, 0.5, N), rng.uniform(-5, 5, N)])
    u = np.concatenate([x[:N] + 0.05, x[N:2 * N] + 0.01, x[2 * N:3 * N] + 0.01])
    return x, u


def _commanded_state(rng):
    x = np.concatenate([rng.uniform(-1, 1, N), Q_READY + rng.uniform(-0.3, 0.3, N),
                        rng.uniform(-5, 5, N)])
    return x, rng.uniform(-10, 10, N)


@pytest.mark.parametrize("which", ["paper", "commanded"])
def test_the_block_covariance_prediction_is_the_dense_one(which):
    rng = np.random.default_rng(16)
    if which == "paper":
        ekf, (x, u) = _paper_ekf(), _paper_state(rng)
    else:
        ekf, (x, u) = CommandedTorqueEKF(RobotModel(), make_config("ekf_commanded"), DT), \
            _commanded_state(rng)
    nx = ekf.NX
    _, F = ekf.transition(x, u)
    P = _random_covariance(rng, nx)
    out = np.empty((nx, nx))
    kernels.chain_covariance_predict(F, P, ekf._q_diag, ekf.torque_var, DT, out)
    dense = _dense_predict(F, P, ekf._q_diag, ekf.torque_var)
    assert np.array_equal(out, out.T)
    assert np.abs(_scaled(out - dense, dense)).max() < 1e-12
    # Negative control: integrators of another period are another F, and the test sees it.
    kernels.chain_covariance_predict(F, P, ekf._q_diag, ekf.torque_var, 1.01 * DT, out)
    assert np.abs(_scaled(out - dense, dense)).max() > 1e-6


def test_the_joseph_update_is_the_textbook_one_and_leaves_no_trace_when_s_is_not_pd():
    rng = np.random.default_rng(17)
    nx = 28
    P = _random_covariance(rng, nx)
    x = rng.standard_normal(nx)
    qd, q = rng.standard_normal(N), rng.standard_normal(N)
    r_diag = 10.0 ** rng.uniform(-8.0, -4.0, NZ)
    x_out, P_out = np.empty(nx), np.empty((nx, nx))
    K, S, y = np.empty((nx, NZ)), np.empty((NZ, NZ)), np.empty(NZ)
    nis, ok = kernels.joseph_update(x, P, qd, q, r_diag, x_out, P_out, K, S, y)
    xe, Pe, Ke, Se, ye, nise = _dense_joseph(x, P, np.concatenate([qd, q]), r_diag)
    assert ok
    np.testing.assert_array_equal(y, ye)
    np.testing.assert_array_equal(S, Se)
    # K[i, j] in units of sqrt(P_ii / S_jj), x+ - x in units of sqrt(P_ii) |S^-1/2 y|.
    sp, ss = np.sqrt(np.diag(P)), np.sqrt(np.diag(S))
    assert np.abs((K - Ke) * ss / sp[:, None]).max() < 1e-10
    assert np.abs((x_out - xe) / sp).max() < 1e-10 * np.abs(y / ss).max()
    assert nis == pytest.approx(nise, rel=1e-10)
    assert np.array_equal(P_out, P_out.T)
    assert np.abs(_scaled(P_out - Pe, P)).max() < 1e-12
    # Negative control: the same comparison tells a measurement noise twice as large.
    _, Pe2, *_ = _dense_joseph(x, P, np.concatenate([qd, q]), 2.0 * r_diag)
    assert np.abs(_scaled(P_out - Pe2, P)).max() > 1e-3
    # S not positive-definite: the prior is copied through, K, S, y keep their values.
    bad = P.copy()
    bad[3, 3] = -1.0
    before = K.copy(), S.copy(), y.copy()
    nis, ok = kernels.joseph_update(x, bad, qd, q, r_diag, x_out, P_out, K, S, y)
    assert not ok and np.isnan(nis)
    assert np.array_equal(x_out, x) and np.array_equal(P_out, bad)
    for a, b in zip((K, S, y), before, strict=True):
        assert np.array_equal(a, b)


def test_the_applied_torque_kernel_is_the_models_friction():
    model = RobotModel(friction_scale=1.7)
    ekf = CommandedTorqueEKF(model, make_config("ekf_commanded"), DT)
    x, u = _commanded_state(np.random.default_rng(18))
    tau, dfric = ekf._applied(x, u)
    np.testing.assert_array_equal(tau, u - model.friction(x[:N]) + x[2 * N:])
    np.testing.assert_allclose(dfric, friction_derivative(x[:N], 1.7), rtol=1e-14, atol=0)
    # Negative control: the nominal scale gives another friction.
    assert np.abs(dfric - friction_derivative(x[:N], 1.0)).max() > 1e-3


@pytest.fixture(scope="module")
def run():
    """(q, qd, effort (N, 7), reference (N, 21): row k the controller's reference of sample k)
    of 600 samples of the closed loop, a wrench pushing from 50 ms on."""
    loop = ClosedLoop(RunSettings(wrench_source="none", momentum_sweep=()),
                      lambda t: WRENCH.copy() if t >= 0.05 else np.zeros(6), Q_READY)
    log = loop.run(600)
    return log.q.copy(), log.qd.copy(), log.effort.copy(), log.reference.copy()


class _NumpyEkf:
    """The filter of ``ekf`` (its model, transition and covariances) stepped with the dense
    NumPy formulas."""

    def __init__(self, ekf):
        self.ekf = ekf

    def step(self, qd, q, u):
        e = self.ekf
        if not e.initialized:
            e.reset(qd, q)
            return e.x[-N:].copy()
        x, F = e.transition(e.x, u)
        P = _dense_predict(F, e.P, e._q_diag, e.torque_var)
        e.x, e.P, *_ = _dense_joseph(x, P, np.concatenate([qd, q]), e._r_diag)
        return e.x[-N:].copy()


@pytest.mark.parametrize("which", ["paper", "commanded"])
def test_the_filters_estimates_are_those_of_the_dense_formulas(run, which):
    q, qd, effort, ref = run
    if which == "paper":
        fast, slow = _paper_ekf(), _NumpyEkf(_paper_ekf())
        inputs = [None, *ref[:-1]]
    else:
        cfg = make_config("ekf_commanded")
        fast = CommandedTorqueEKF(RobotModel(), cfg, DT)
        slow = _NumpyEkf(CommandedTorqueEKF(RobotModel(), cfg, DT))
        inputs = effort
    a = np.array([fast.step(qd[k], q[k], inputs[k]).copy() for k in range(len(q))])
    b = np.array([slow.step(qd[k], q[k], inputs[k]) for k in range(len(q))])
    assert np.abs(a).max() > 1.0  # it sees the push
    assert np.abs(a - b).max() < TAU_TOL
    assert fast.update_ok
    # Negative control: one sample of lag is far outside the tolerance.
    assert np.abs(a[1:] - b[:-1]).max() > 1e3 * TAU_TOL
