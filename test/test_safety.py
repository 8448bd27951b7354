"""The core's safety layer alone (no ROS): each bad input gets a defined answer with a reason
(docs/faults.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensorless_impedance.core.conventions import (
    DT,
    JOINT_NAMES,
    Q_READY,
)
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.rotations import log_so3
from sensorless_impedance.core.safety import (
    EkfHealth,
    EquilibriumLimiter,
    JointLimitMonitor,
    JointStateGate,
    WrenchGate,
    WrenchRateLimiter,
    applied_wrench_fault,
    command_fault,
    is_spd,
    joint_limit_fault,
    limit_wrench,
)

NS = int(round(DT * 1e9))


def test_command_fault_reasons():
    assert command_fault(np.zeros(7)) is None
    assert "wrong length" in command_fault(np.zeros(6))
    assert "not finite" in command_fault(np.array([0, 0, math.nan, 0, 0, 0, 0.0]))
    assert "not finite" in command_fault(np.array([0, 0, 0, 0, 0, 0, math.inf]))


def test_joint_state_gate_maps_by_name_and_refuses_with_a_reason():
    gate = JointStateGate(need_effort=True)
    q = Q_READY + 0.01 * np.arange(7)
    qd = 0.1 * np.arange(7)
    tau = np.arange(7.0)
    names = list(JOINT_NAMES)
    out = gate.check(names, q, qd, tau, 0)
    np.testing.assert_array_equal(out[0], q)
    perm = [3, 0, 6, 1, 5, 2, 4]
    out = gate.check([names[i] for i in perm], q[perm], qd[perm], tau[perm], NS)
    for got, want in zip(out, (q, qd, tau), strict=True):
        np.testing.assert_array_equal(got, want)
    assert gate.check(names, q, qd, tau, NS) is None and "not after" in gate.last_reason
    assert gate.check(names, q[:6], qd, tau, 2 * NS) is None and "6 positions" in gate.last_reason
    assert gate.check(names, q, qd, [], 2 * NS) is None  # the observer needs the effort
    assert gate.check(names[:6] + ["panda_joint8"], q, qd, tau, 2 * NS) is None
    assert "panda_joint7" in gate.last_reason and "panda_joint8" in gate.last_reason
    assert gate.check([], q, qd, tau, 2 * NS) is None and "no joint names" in gate.last_reason
    bad = q.copy()
    bad[2] = math.nan
    assert gate.check(names, bad, qd, tau, 2 * NS) is None and "not finite" in gate.last_reason
    assert dict(gate.rejected) == {"stamp": 1, "length": 2, "names": 2, "finite": 1}
    assert gate.refusal() == ("joint state refused (6 so far), keeping the last valid state: "
                              "not finite")
    assert gate.last_stamp_ns == NS  # the last valid sample is kept
    assert JointStateGate().check(names, q, qd, [], 0) is not None  # the controller does not


def test_joint_state_gate_refuses_the_sample_after_a_gap_and_flags_the_next():
    gate = JointStateGate(max_gap_samples=5)
    names, q, qd = list(JOINT_NAMES), Q_READY, np.zeros(7)
    assert gate.check(names, q, qd, [], 0) is not None and not gate.after_gap
    assert gate.check(names, q, qd, [], 3 * NS) is not None  # 2 samples lost: not a gap
    assert gate.check(names, q, qd, [], 9 * NS) is None      # 6 ms after the last: a gap
    assert gate.rejected["gap"] == 1 and "gap of 6 ms" in gate.last_reason
    assert gate.check(names, q, qd, [], 10 * NS) is not None and gate.after_gap
    assert gate.check(names, q, qd, [], 11 * NS) is not None and not gate.after_gap


def test_wrench_gate_falls_back_on_stale_or_invalid_and_ramps_back():
    gate = WrenchGate(stale_samples=5, ramp_time=0.01)
    h = np.array([10.0, 0, 0, 0, 0, 0])
    assert gate(h, 0, 5 * NS) is h and not gate.fallback
    assert not gate(h, 0, 6 * NS).any() and "old" in gate.reason  # stale
    assert not gate(np.full(6, math.nan), 7 * NS, 7 * NS).any() and "finite" in gate.reason
    ramp = [gate(h, k * NS, k * NS)[0] for k in range(8, 20)]
    np.testing.assert_allclose(ramp[:10], np.arange(1, 11))  # 10 samples to full
    assert ramp[-1] == 10.0 and not gate.fallback and gate.fallbacks == 1


def _ekf():
    from sensorless_impedance.core.ekf import PaperEKF

    cfg = make_config("controller")
    ekf = PaperEKF(RobotModel(), make_config("ekf"), (cfg.kp, cfg.kd, cfg.ki), DT)
    ekf.step(np.zeros(7), Q_READY, None)
    return ekf


def test_ekf_health_resets_a_diverged_filter_and_repairs_a_bad_covariance():
    ekf = _ekf()
    health = EkfHealth(window=10, false_alarm=1e-6, scale=3.0)
    assert health.bound == pytest.approx(3.0 * 234.6, rel=1e-3)  # chi2(140) quantile x 3
    assert health.sample_cap == pytest.approx(3.0 * 54.64, rel=0.02)  # chi2(14) quantile x 3
    ekf.x[21:] = 5.0
    for _ in range(9):
        ekf.nis = 20.0  # a consistent-enough filter: no alarm
        assert health.check(ekf, np.zeros(7), Q_READY) is None
    # One outlier (in realtime: a late cycle, a held command the model does not know), however
    # large, is not a divergence; NaN counts as an outlier.
    for nis in (1e9, math.nan):
        ekf.nis = nis
        assert health.check(ekf, np.zeros(7), Q_READY) is None
        ekf.nis = 20.0
        for _ in range(9):
            assert health.check(ekf, np.zeros(7), Q_READY) is None
    assert ekf.tau_ext.all()
    # A diverged filter: its NIS stays high, and the test trips once bound / cap samples are in.
    ekf.nis = 1e4
    for _ in range(math.ceil(health.bound / health.sample_cap) - 2):
        assert health.check(ekf, np.zeros(7), Q_READY) is None
    reason = health.check(ekf, np.zeros(7), Q_READY)
    assert "divergence" in reason and health.divergences == 1
    assert not ekf.tau_ext.any() and is_spd(ekf.P)
    ekf.P[0, 1] += 1.0  # not symmetric (and indefinite)
    assert "repaired" in health.check(ekf, np.zeros(7), Q_READY) and is_spd(ekf.P)
    ekf.update_ok = False
    assert "S not positive-definite" in health.check(ekf, np.zeros(7), Q_READY)
    ekf.update_ok = True
    ekf.P[3, 3] = math.nan
    assert "reset" in health.check(ekf, np.zeros(7), Q_READY)
    assert is_spd(ekf.P) and health.resets == 1 and health.repairs == 2


def test_equilibrium_limiter_refuses_or_approaches_far_targets():
    from sensorless_impedance.core.rotations import rot_z

    R0, p0 = np.eye(3), np.zeros(3)
    refuse = EquilibriumLimiter(0.1, 0.5, "refuse")
    assert refuse.request(p0, R0, np.array([0.05, 0, 0]), R0) is None
    p, R = refuse.next(p0, R0)
    assert p[0] == 0.05 and not refuse.approaching  # within the step: at once
    assert "0.3 m" in refuse.request(p0, R0, np.array([0.3, 0, 0]), R0)
    assert "rad" in refuse.request(p0, R0, p0, rot_z(1.0))
    assert refuse.next(p0, R0) is None
    approach = EquilibriumLimiter(0.1, 0.5, "approach", speed=0.05, angular_speed=0.25)
    assert approach.request(p0, R0, np.array([0.3, 0, 0]), rot_z(1.0)) is None
    path = []
    p, R = p0, R0
    while approach.approaching:
        p_next, R_next = approach.next(p, R)
        path.append((np.linalg.norm(p_next - p), np.linalg.norm(log_so3(R.T @ R_next))))
        p, R = p_next, R_next
    steps = np.array(path)
    assert steps[:, 0].max() <= 0.05 * DT + 1e-15 and steps[:, 1].max() <= 0.25 * DT + 1e-12
    assert len(path) == pytest.approx(6000, abs=2)  # 0.3 m at 0.05 m/s (1 rad takes 4 s)
    np.testing.assert_allclose(p, [0.3, 0, 0])
    np.testing.assert_allclose(R, rot_z(1.0), atol=1e-12)


def test_joint_limit_fault_names_the_joint_and_the_libfranka_reflex():
    from sensorless_impedance.core.conventions import Q_MAX, QD_MAX

    assert joint_limit_fault(Q_READY, np.zeros(7)) is None
    q = Q_READY.copy()
    q[3] = Q_MAX[3] + 0.01
    assert joint_limit_fault(q, np.zeros(7)).startswith(
        "joint_position_limits_violation: joint 4")
    assert joint_limit_fault(Q_READY, np.zeros(7), margin=1.0) is not None  # near a limit
    qd = np.zeros(7)
    qd[5] = -1.01 * QD_MAX[5]
    assert joint_limit_fault(Q_READY, qd).startswith("joint_velocity_violation: joint 6")


def test_limit_wrench_scales_down_to_the_force_limit():
    h = np.array([0.0, 0.0, -100.0, 1.0, 0.0, 0.0])
    out, reason = limit_wrench(h, 150.0)
    assert out is h and reason is None
    out, reason = limit_wrench(3 * h, 150.0)
    assert np.linalg.norm(out[:3]) == pytest.approx(150.0) and "300 N above" in reason


#: The package's joint PID gains (Kp [1/s^2], Kd [1/s], Ki [1/s^3]), and joint 7's derivative
#: gain of the paper (10 Nm s/rad on the hand's 0.0067 kg m^2: dt kd = 1.5).
DEFAULT_PID = tuple(np.array(getattr(make_config("controller"), n)) for n in ("kp", "kd", "ki"))
PAPER_KD7 = 10.0 / 0.006684


def test_applied_wrench_fault_refuses_beyond_the_bounds_and_accepts_at_them():
    at_bounds = np.array([180.0, 240.0, 0.0, 0.0, 18.0, 24.0])  # 300 N, 30 Nm
    assert applied_wrench_fault(at_bounds, 300.0, 30.0) is None
    assert applied_wrench_fault(at_bounds * [1, 1, 1, 0, 0, 0], 300.0, 30.0) is None
    assert applied_wrench_fault(at_bounds + [0, 0, 1, 0, 0, 0], 300.0, 30.0) == \
        "force 300 N is above max_applied_force 300 N"
    assert applied_wrench_fault(at_bounds + [0, 0, 0, 1, 0, 0], 300.0, 30.0) == \
        "torque 30.02 Nm is above max_applied_torque 30 Nm"
    peer = np.array([2.8e-313, 5.0e228, 0.0, 0.0, 0.0, 0.0])  # what a peer once sent
    assert applied_wrench_fault(peer, 300.0, 30.0) == \
        "force 5e+228 N is above max_applied_force 300 N"
    assert applied_wrench_fault(np.r_[np.nan, peer[1:]], 300.0, 30.0).startswith(
        "not 6 finite values")


def test_pid_stability_check_passes_the_defaults_and_names_an_unstable_joint():
    from sensorless_impedance.core.position_controller import (
        check_pid_stability,
        pid_loop_spectral_radius,
    )

    kp, kd, ki = (g.copy() for g in DEFAULT_PID)
    check_pid_stability(kp, kd, ki, DT)
    # The paper's joint 7 damping: stable with the command on time, unstable one sample late.
    bad_kd = kd.copy()
    bad_kd[6] = PAPER_KD7
    check_pid_stability(kp, bad_kd, ki, DT, required_lag=0)
    with pytest.raises(ValueError,
                       match=r"joint 7 \(panda_joint7\): kp 22000, kd 1496.1.* 1 sample late"):
        check_pid_stability(kp, bad_kd, ki, DT)
    # Past dt kd = 2 the loop fails even on time.
    bad_kd[6] = 2.5 / DT
    with pytest.raises(ValueError, match=r"joint 7 .*on time"):
        check_pid_stability(kp, bad_kd, ki, DT, required_lag=0)
    # An integral gain the proportional and derivative ones cannot carry (the continuous-time
    # bound is ki < kp kd).
    bad_ki = ki.copy()
    bad_ki[0] = 2.0 * kp[0] * kd[0]
    with pytest.raises(ValueError, match=r"joint 1 .*ki 32000"):
        check_pid_stability(kp, kd, bad_ki, DT)
    bad_kp = kp.copy()
    bad_kp[2] = -1.0
    with pytest.raises(ValueError, match="kp: joint 3 has a negative gain"):
        check_pid_stability(bad_kp, kd, ki, DT)
    # The root test agrees with Jury's conditions of the PD loop (ki = 0), z^2 - (2 - a - c) z
    # + 1 - a with a = dt kd, c = dt^2 kp: stable iff 0 < a < 2 and c < 4 - 2 a.
    rng = np.random.default_rng(0)
    for a, c in rng.uniform([0.01, 0.0], [2.5, 4.0], size=(200, 2)):
        jury = a < 2.0 and c < 4.0 - 2.0 * a
        if min(abs(a - 2.0), abs(c - 4.0 + 2.0 * a)) > 1e-6:
            assert (pid_loop_spectral_radius(c / DT ** 2, a / DT, 0.0, DT) < 1.0) == jury


def _simulate_lagged_pid(kp, kd, ki, lag, n=300):
    """|qd| over n samples of one joint, qdd = e (the inertia-shaped PID's acceleration), the
    plant's semi-implicit Euler, each command applied ``lag`` samples after the state it was
    computed from."""
    qd, q, iq = 0.0, 1e-3, 0.0
    pending = [0.0] * lag
    out = []
    for _ in range(n):
        pending.append(-(kd * qd + kp * q + ki * iq))
        acc = pending.pop(0)
        qd += DT * acc
        q += DT * qd
        iq += DT * q
        out.append(abs(qd))
    return np.array(out)


def test_lag_tolerance_matches_a_simulation_and_the_defaults_tolerate_two_late_samples():
    """The paper's joint 7 damping (dt kd = 1.5) is stable with the command on time and unstable
    when commands lag one cycle (the plant holding old ones): the root the analysis gives is the
    growth a direct simulation shows. The defaults tolerate at least two samples on every joint."""
    from sensorless_impedance.core.position_controller import (
        lag_tolerance,
        pid_loop_lag_spectral_radius,
    )

    kp, kd, ki = (g.copy() for g in DEFAULT_PID)
    tolerance, root = lag_tolerance(kp, kd, ki, DT)
    assert np.all(tolerance >= 2) and np.all(root < 1.0)
    kd[6] = PAPER_KD7
    tolerance, root = lag_tolerance(kp, kd, ki, DT)
    assert tolerance[6] == 0 and np.all(tolerance[:6] >= 2)
    assert root[6] == pytest.approx(1.232, abs=0.002)
    assert float(pid_loop_lag_spectral_radius(kp[6], kd[6], ki[6], DT, 0)) < 1.0
    for lag in (1, 2):  # growing: the largest root dominates after a few samples
        rho = float(pid_loop_lag_spectral_radius(kp[6], kd[6], ki[6], DT, lag))
        x = _simulate_lagged_pid(kp[6], kd[6], ki[6], lag)
        growth = (x[-1] / x[-101]) ** (1 / 100)  # per sample, once the largest root dominates
        assert growth == pytest.approx(rho, rel=0.01), (lag, growth, rho)
    nominal = _simulate_lagged_pid(kp[6], kd[6], ki[6], 0)
    lagged = _simulate_lagged_pid(kp[6], kd[6], ki[6], 1)
    assert nominal[-1] < 0.2 * nominal.max()
    assert lagged[-1] > 1e6 * lagged[:10].max()
    # Halving joint 7's kd buys one cycle of lag.
    kd[6] /= 2.0
    assert lag_tolerance(kp, kd, ki, DT)[0][6] >= 1


def test_wrench_rate_limiter_ramps_a_step_and_passes_a_push_exactly():
    rate = WrenchRateLimiter(max_force_rate=5000.0, max_torque_rate=1000.0)
    # A person's push (25 N over a 0.5 s raised-cosine ramp) with estimator-like noise passes
    # unchanged: the very arrays, never limited.
    rng = np.random.default_rng(0)
    k = np.arange(600)
    push = 25.0 * 0.5 * (1.0 - np.cos(np.pi * np.minimum(k / 500.0, 1.0)))
    for f in push:
        h = np.array([0.0, 0.0, -f, 0.0, 0.0, 0.0]) + rng.normal(0.0, [0.5] * 3 + [0.05] * 3)
        out, reason = rate(h)
        assert out is h and reason is None
    assert rate.limited_samples == 0
    # A 400 N step (scaled to 150 N first) is followed at 5 N and 1 Nm per 1 ms sample, in the
    # step's direction; then exactly.
    rate = WrenchRateLimiter(5000.0, 1000.0)
    step = np.array([0.0, 300.0, -400.0, 0.0, 0.0, 20.0])
    limited, _ = limit_wrench(step, 150.0)
    outs = []
    for _ in range(40):
        out, reason = rate(limited)
        outs.append(out.copy())
    outs = np.array(outs)
    dv = np.diff(np.vstack([np.zeros(6), outs]), axis=0)
    assert np.linalg.norm(dv[:, :3], axis=1).max() == pytest.approx(5.0)
    assert np.linalg.norm(dv[:, 3:], axis=1).max() <= 1.0 + 1e-12
    direction = limited[:3] / np.linalg.norm(limited[:3])
    np.testing.assert_allclose(outs[9, :3], 10 * 5.0 * direction)
    np.testing.assert_array_equal(outs[-1], limited)  # 150 N reached at the 30th sample,
    assert reason is None and rate.episodes == 1 and rate.limited_samples == 29  # a last 5 N
    assert "force changing at" in rate.reason and "5000 N/s" in rate.reason
    off = WrenchRateLimiter(0.0, 0.0)  # 0: no bound
    assert off(limited)[0] is limited and off.limited_samples == 0
    with pytest.raises(ValueError, match="rates must be"):
        WrenchRateLimiter(-1.0, 0.0)


def test_joint_limit_monitor_trips_and_lets_a_recovered_joint_back_in_only():
    from sensorless_impedance.core.conventions import Q_MAX, Q_MIN, QD_MAX

    monitor = JointLimitMonitor(margin=0.0)
    zero = np.zeros(7)
    assert monitor.check(Q_READY, zero) is None
    q = Q_READY.copy()
    q[6] = Q_MAX[6] + 0.01
    assert monitor.check(q, zero) == joint_limit_fault(q, zero)
    assert monitor.check(q, zero).startswith("joint_position_limits_violation: joint 7")
    q[6], q[3] = Q_READY[6], Q_MIN[3] - 0.02
    assert monitor.check(q, zero).startswith("joint_position_limits_violation: joint 4")
    qd = zero.copy()
    qd[1] = 1.01 * QD_MAX[1]
    assert monitor.check(Q_READY, qd).startswith("joint_velocity_violation: joint 2")
    assert JointLimitMonitor(margin=0.1).check(
        np.where(np.arange(7) == 6, Q_MAX - 0.05, Q_READY), zero) is not None
    # Recovered at q (joint 4 0.02 rad past its lower limit): it may stay, not go further out
    # (by more than the 1 mrad slack), and once back inside the nominal limit is in force.
    monitor.recover(q)
    assert monitor.check(q, zero) is None
    further = q.copy()
    further[3] -= 0.002
    assert "further out" in monitor.check(further, zero)
    inside = q.copy()
    inside[3] = Q_MIN[3] + 0.05
    assert monitor.check(inside, zero) is None
    assert monitor.low[3] == Q_MIN[3] and monitor.check(q, zero) is not None
