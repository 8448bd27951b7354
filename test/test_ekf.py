"""Tests of the paper's EKF (core.ekf.PaperEKF): its model, and its estimates on the closed loop.

- The transition Jacobian F against central finite differences of the transition f, and f against
  the documented semi-implicit Euler step built here from B(q) (RobotModel.mass_matrix).
- The filterpy-style diagnostics (y, S, K, nis) against their definitions.
- On core.runner.ClosedLoop with the default noise and a matched model: a constant and a ramped
  external wrench (tau_ext = J^T h from the plant's ground truth); the covariance stays symmetric
  positive-definite; the normalised innovation squared has the measurement dimension (14) as mean;
  a change of the PID gains mid-run does not make the estimate jump.
"""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.conventions import DT, N_JOINTS, Q_MAX, Q_MIN, Q_READY
from sensorless_impedance.core.ekf import PaperEKF
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.runner import ClosedLoop, RunSettings

N = N_JOINTS
NX, NZ = 4 * N, 2 * N
WRENCH = np.array([8.0, -5.0, -15.0, 0.5, -0.3, 0.8])  # [N, Nm] at the TCP, base frame
#: Issue 2, section 5: the EKF's delay on every joint at most 12 ms. A ramp of slope s is then
#: tracked with a mean error of at most s x 12 ms; the bound below allows a little more.
RAMP_LAG_BOUND = 0.015  # [s]
NOISE_MEAN_BOUND = 0.02  # [Nm] the mean of ~700 correlated samples of ~0.06 Nm noise


def _settled_tolerance(truth_mean: np.ndarray) -> np.ndarray:
    """Per joint: 2% of the true torque or 0.05 Nm, whichever is larger [Nm]."""
    return np.maximum(0.05, 0.02 * np.abs(truth_mean))


@pytest.fixture(scope="module")
def gains():
    c = make_config("controller")
    return c.kp, c.kd, c.ki


@pytest.fixture
def ekf(gains):
    return PaperEKF(RobotModel(), make_config("ekf"), gains, DT)


def _random_state(rng):
    q = rng.uniform(Q_MIN + 0.1, Q_MAX - 0.1)
    x = np.concatenate([rng.uniform(-1.0, 1.0, N), q, rng.uniform(-0.5, 0.5, N),
                        rng.uniform(-5.0, 5.0, N)])
    u = np.concatenate([x[:N] + rng.normal(0.0, 0.05, N), q + rng.normal(0.0, 0.01, N),
                        x[2 * N:3 * N] + rng.normal(0.0, 0.01, N)])
    return x, u


# --------------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------------
def test_transition_jacobian_matches_central_differences(ekf):
    rng = np.random.default_rng(5)
    h = 1e-6
    for _ in range(5):
        x, u = _random_state(rng)
        f, F = ekf.transition(x, u)
        F = np.array(F, copy=True)
        assert F.shape == (NX, NX)
        f_only, _ = ekf.transition(x, u, with_jacobian=False)
        np.testing.assert_allclose(f_only, f, rtol=0, atol=1e-14)
        F_fd = np.zeros((NX, NX))
        for j in range(NX):
            e = np.zeros(NX)
            e[j] = h
            F_fd[:, j] = (ekf.transition(x + e, u, with_jacobian=False)[0]
                          - ekf.transition(x - e, u, with_jacobian=False)[0]) / (2 * h)
        np.testing.assert_allclose(F, F_fd, rtol=0, atol=1e-6 * (1.0 + np.abs(F).max()))


def test_transition_is_semi_implicit_euler_of_the_pid_closed_loop(ekf, gains):
    """qd+ = qd + dt B^-1 (tau_PID + tau_ext), q+ = q + dt qd+, int q+ = int q + dt q+, with the
    inertia-shaped tau_PID = B(q) (Kd e_qd + Kp e_q + Ki e_iq)."""
    kp, kd, ki = gains
    model = RobotModel()
    rng = np.random.default_rng(6)
    for _ in range(5):
        x, u = _random_state(rng)
        qd, q, iq, tau = x[:N], x[N:2 * N], x[2 * N:3 * N], x[3 * N:]
        tau_pid = model.mass_matrix(q) @ (kd * (u[:N] - qd) + kp * (u[N:2 * N] - q)
                                          + ki * (u[2 * N:] - iq))
        qd1 = qd + DT * np.linalg.solve(model.mass_matrix(q), tau_pid + tau)
        q1 = q + DT * qd1
        expected = np.concatenate([qd1, q1, iq + DT * q1, tau])
        f, _ = ekf.transition(x, u)
        np.testing.assert_allclose(f, expected, rtol=1e-10, atol=1e-12)


def test_diagnostics_follow_their_definitions(ekf):
    """After one step: y = z - x_prior[:14], S = P_prior[:14, :14] + R, K = P_prior H^T S^-1,
    x = x_prior + K y, nis = y^T S^-1 y, and the state estimate moves toward the measurement."""
    rng = np.random.default_rng(7)
    q0 = Q_READY.copy()
    ekf.reset(np.zeros(N), q0)
    u = np.concatenate([np.zeros(N), q0, DT * q0])
    qd_meas = rng.normal(0.0, 1e-3, N)
    q_meas = q0 + rng.normal(0.0, 1e-4, N)
    ekf.step(qd_meas, q_meas, u)
    z = np.concatenate([qd_meas, q_meas])
    x_prior, P_prior = np.array(ekf.x_prior), np.array(ekf.P_prior)
    np.testing.assert_allclose(ekf.y, z - x_prior[:NZ], atol=1e-15)
    np.testing.assert_allclose(ekf.S, P_prior[:NZ, :NZ] + ekf.R, rtol=1e-12, atol=0)
    np.testing.assert_allclose(ekf.K @ ekf.S, P_prior[:, :NZ], rtol=1e-8, atol=1e-18)
    np.testing.assert_allclose(ekf.x, x_prior + ekf.K @ ekf.y, rtol=1e-12, atol=1e-15)
    assert ekf.nis == pytest.approx(float(ekf.y @ np.linalg.solve(ekf.S, ekf.y)), rel=1e-9)
    np.testing.assert_allclose(ekf.tau_ext, ekf.x[3 * N:], atol=0)
    # Joseph form: P = (I - K H) P_prior (I - K H)^T + K R K^T.
    IKH = np.eye(NX)
    IKH[:, :NZ] -= ekf.K
    np.testing.assert_allclose(ekf.P, IKH @ P_prior @ IKH.T + ekf.K @ ekf.R @ ekf.K.T,
                               rtol=1e-8, atol=1e-20)


def test_set_pid_gains_keeps_the_state_and_changes_the_prediction(ekf, gains):
    kp, kd, ki = gains
    rng = np.random.default_rng(8)
    ekf.reset(np.zeros(N), Q_READY.copy(), tau_ext=rng.uniform(-1.0, 1.0, N))
    x_before, P_before = np.array(ekf.x), np.array(ekf.P)
    x, u = _random_state(rng)
    f_old, _ = ekf.transition(x, u, with_jacobian=False)
    ekf.set_pid_gains(2.0 * kp, kd, ki)
    np.testing.assert_array_equal(ekf.x, x_before)
    np.testing.assert_array_equal(ekf.P, P_before)
    f_new, _ = ekf.transition(x, u, with_jacobian=False)
    # Only the Kp term changed: the velocity step differs by dt Kp (q_d - q) (the PID's torque
    # is B(q) times its acceleration).
    dqd = DT * kp * (u[N:2 * N] - x[N:2 * N])
    np.testing.assert_allclose(f_new[:N] - f_old[:N], dqd, rtol=1e-9, atol=1e-14)


# --------------------------------------------------------------------------------------------------
# On the closed loop
# --------------------------------------------------------------------------------------------------
def _run_in_chunks(loop: ClosedLoop, n_steps: int, chunk: int, on_chunk=None):
    """Run the loop, calling on_chunk(loop) after every chunk; (ekf tau, truth tau, nis) arrays."""
    est, truth, nis = [], [], []
    for _ in range(n_steps // chunk):
        log = loop.run(chunk)
        est.append(log.estimates["ekf_observer"][0])
        truth.append(log.truth_tau)
        nis.append(log.ekf_nis)
        if on_chunk is not None:
            on_chunk(loop)
    return np.vstack(est), np.vstack(truth), np.concatenate(nis)


@pytest.fixture(scope="module")
def constant_run():
    """2 s of a constant wrench from t = 0; the EKF closes the loop (the default)."""
    loop = ClosedLoop(RunSettings(wrench_source="ekf", momentum_sweep=()),
                      lambda t: WRENCH.copy(), Q_READY)
    snapshots = []

    def snapshot(lp):
        e = lp.ekf
        snapshots.append((np.array(e.P), np.array(e.P_prior), np.array(e.S)))

    est, truth, nis = _run_in_chunks(loop, 2000, 100, snapshot)
    return est, truth, nis, snapshots


def test_recovers_a_constant_tau_ext(constant_run):
    est, truth, _, _ = constant_run
    settled = slice(1000, 2000)  # [1 s, 2 s]
    truth_mean = truth[settled].mean(axis=0)
    assert np.abs(truth_mean).max() > 5.0  # [Nm] the wrench loads the joints
    err = est[settled].mean(axis=0) - truth_mean
    assert np.all(np.abs(err) < _settled_tolerance(truth_mean)), err
    # The estimate starts at 0: it did have to converge.
    assert np.abs(est[0] - truth[0]).max() > 1.0


def test_covariance_stays_symmetric_positive_definite(constant_run):
    *_, snapshots = constant_run
    assert len(snapshots) == 20
    for P, P_prior, S in snapshots:
        for A, size in ((P, NX), (P_prior, NX), (S, NZ)):
            assert A.shape == (size, size)
            np.testing.assert_allclose(A, A.T, rtol=0, atol=1e-12 * np.abs(A).max())
            np.linalg.cholesky(A)  # raises LinAlgError if not positive-definite
            d = np.sqrt(np.diag(A))
            correlation = A / np.outer(d, d)  # scale-free: the blocks differ by 10 decades
            assert np.linalg.eigvalsh(correlation).min() > 1e-6


def test_nis_has_the_measurement_dimension_as_mean(constant_run):
    """For a consistent filter NIS ~ chi^2(14): mean 14 (generous factor for the model's
    approximations: semi-implicit Euler, random-walk tau_ext)."""
    _, _, nis, _ = constant_run
    assert np.all(nis[1:] >= 0.0)
    mean = nis[500:].mean()
    assert NZ / 1.5 < mean < NZ * 1.5, mean


@pytest.fixture(scope="module")
def ramp_run():
    """The wrench ramps linearly from 0 at 0.5 s to WRENCH at 1.5 s and holds until 2 s."""
    def wrench(t):
        return WRENCH * float(np.clip((t - 0.5) / 1.0, 0.0, 1.0))

    loop = ClosedLoop(RunSettings(wrench_source="ekf", momentum_sweep=()), wrench, Q_READY)
    log = loop.run(2000)
    t = log.stamp_ns * 1e-9
    return t, log.estimates["ekf_observer"][0], log.truth_tau


def test_tracks_a_ramped_tau_ext_with_a_lag_of_a_few_ms(ramp_run):
    t, est, truth = ramp_run
    during = (t > 0.8) & (t < 1.5)  # away from the ramp's start
    slope = np.polyfit(t[during], truth[during], 1)[0]  # [Nm/s] per joint
    assert np.abs(slope).max() > 4.0
    mean_err = (est[during] - truth[during]).mean(axis=0)
    bound = np.abs(slope) * RAMP_LAG_BOUND + NOISE_MEAN_BOUND
    assert np.all(np.abs(mean_err) < bound), (mean_err, bound)


def test_settles_after_the_ramp(ramp_run):
    t, est, truth = ramp_run
    after = t > 1.7
    truth_mean = truth[after].mean(axis=0)
    err = est[after].mean(axis=0) - truth_mean
    assert np.all(np.abs(err) < _settled_tolerance(truth_mean)), err


# --------------------------------------------------------------------------------------------------
# A change of the PID gains mid-run
# --------------------------------------------------------------------------------------------------
K_SWITCH = 1000  # sample at which the gains change
#: New gains: stiffer P, more integral. The integral term carries tau_ext in steady state, so
#: Ki x 1.15 steps the command by ~0.15 tau_ext (< 1 Nm: within Franka's torque-rate limit, which
#: the EKF does not model).
GAIN_FACTORS = {"kp": 1.3, "ki": 1.15}


def _gain_switch_errors(ekf_delay: int) -> np.ndarray:
    """EKF error (est - truth) of a run whose controller gains change before sample K_SWITCH; the
    EKF is told ``ekf_delay`` samples later."""
    base = make_config("controller")
    new = make_config("controller", {k: tuple(getattr(base, k) * f)
                                     for k, f in GAIN_FACTORS.items()})
    loop = ClosedLoop(RunSettings(wrench_source="ekf", momentum_sweep=()),
                      lambda t: WRENCH.copy(), Q_READY)
    logs = [loop.run(K_SWITCH)]
    loop.controller.set_config(new)
    if ekf_delay:
        logs.append(loop.run(ekf_delay))
    loop.ekf.set_pid_gains(new.kp, new.kd, new.ki)
    logs.append(loop.run(300))
    est = np.vstack([lg.estimates["ekf_observer"][0] for lg in logs])
    truth = np.vstack([lg.truth_tau for lg in logs])
    assert loop.plant.n_rate_limited == 0  # the switch stayed within the torque-rate limit
    return est - truth


def _assert_no_jump(err: np.ndarray) -> None:
    envelope = np.abs(err[K_SWITCH - 300:K_SWITCH]).max(axis=0)  # noise before the switch
    after = np.abs(err[K_SWITCH:K_SWITCH + 50]).max(axis=0)
    bound = 1.5 * envelope + 0.01
    assert np.all(after < bound), {"after [Nm]": after.round(3), "bound [Nm]": bound.round(3)}


def test_gain_change_does_not_make_the_estimate_jump_when_the_ekf_follows_the_command():
    """The EKF learns the new gains after it has predicted the last period commanded with the
    old ones (one sample after the controller): the estimate stays within its noise."""
    _assert_no_jump(_gain_switch_errors(ekf_delay=1))


def test_gain_change_through_the_runner_does_not_make_the_estimate_jump():
    """ClosedLoop.set_controller_config switches the controller now and the EKF's model at the
    first prediction that spans a command computed with the new gains."""
    base = make_config("controller")
    new = make_config("controller", {k: tuple(getattr(base, k) * f)
                                     for k, f in GAIN_FACTORS.items()})
    loop = ClosedLoop(RunSettings(wrench_source="ekf", momentum_sweep=()),
                      lambda t: WRENCH.copy(), Q_READY)
    logs = [loop.run(K_SWITCH)]
    loop.set_controller_config(new)
    logs.append(loop.run(300))
    est = np.vstack([lg.estimates["ekf_observer"][0] for lg in logs])
    truth = np.vstack([lg.truth_tau for lg in logs])
    np.testing.assert_allclose(loop.ekf.kp, new.kp)
    _assert_no_jump(est - truth)


def test_gain_change_told_to_the_ekf_one_sample_early_is_a_model_error():
    """The contract of set_pid_gains matters: switching the EKF's model at the same sample as
    the controller mis-models the last old-gain command, and the estimate jumps."""
    err = _gain_switch_errors(ekf_delay=0)
    envelope = np.abs(err[K_SWITCH - 300:K_SWITCH]).max(axis=0)
    after = np.abs(err[K_SWITCH:K_SWITCH + 50]).max(axis=0)
    assert np.any(after > 1.5 * envelope + 0.01)
