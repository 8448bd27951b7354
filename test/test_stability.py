"""The linearised loop (core.stability) against the simulation, over the regular workspace, near
singularities, and the conditioning of the wrench the impedance yields to."""

from __future__ import annotations

import re

import numpy as np
import pytest

from sensorless_impedance.core import kernels
from sensorless_impedance.core.controller import WrenchConditioner, wrench_conditioning
from sensorless_impedance.core.conventions import DT, Q_READY
from sensorless_impedance.core.ekf import PaperEKF
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.reflex import Reflex
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.runner import ClosedLoop, RunSettings
from sensorless_impedance.core.stability import (
    OBSERVERS,
    REQUIRED_DELAY_MARGIN,
    WORKSPACE_SIGMA_MIN,
    LoopGains,
    LoopModel,
    WorkspaceSampler,
    check_equilibrium,
    check_loop,
)


@pytest.fixture(scope="module")
def sampler():
    return WorkspaceSampler()


def _near_singular(sampler, n, seed, low=0.001, high=WORKSPACE_SIGMA_MIN):
    """n configurations within the limits less 0.1 rad, free of self-collision, with the
    Jacobian's smallest singular value in [low, high)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = sampler.low + (sampler.high - sampler.low) * rng.random(7)
        if low <= sampler.sigma(q) < high and not sampler.self_collision(q):
            out.append(q)
    return np.array(out)


def _run(q0, lag=0, steps=1500, wrench=None, gains=None, torque_limits=False, seed=0):
    """The runner with every command ``lag`` samples late; (log or None, the reflex or None)."""
    settings = RunSettings(controller=gains or make_config("controller"), momentum_sweep=(),
                           plant=make_config("plant", {"torque_limits": torque_limits,
                                                       "seed": seed}),
                           command_lag=lag, commanded_torque_ekf=False)
    loop = ClosedLoop(settings, wrench or (lambda t: np.zeros(6)), np.asarray(q0))
    try:
        return loop.run(steps), None, loop
    except Reflex as r:
        return r.log, r, loop


# --- the analysis against the simulation ---------------------------------------------------
def _growth_per_sample(log) -> float:
    """Growth per sample of the joint velocities' 20-sample RMS while it rises from 0.02 to
    0.3 rad/s (well above the measurement noise, below the nonlinear range)."""
    v = np.linalg.norm(log.qd, axis=1)
    w = np.sqrt(np.convolve(v ** 2, np.ones(20) / 20, mode="valid"))
    idx = np.flatnonzero((w > 0.02) & (w < 0.3))
    assert idx.size > 10, w.max()
    a, b = idx[0], idx[-1]
    return float(np.exp((np.log(w[b]) - np.log(w[a])) / (b - a)))


def test_the_delay_margin_the_analysis_gives_is_the_lag_the_simulation_survives(sampler):
    """At the configuration of a seeded sample with the smallest delay margin m_lo and at the one
    with the largest m_hi (they differ: the margin depends on the configuration), in the runner
    with every command late: the first holds still m_lo - 1 samples late and diverges to a reflex
    m_lo + 1 samples late, growing per sample as the analysis' root; the second holds m_lo + 1
    samples late. (At the margin itself the loop is near marginal and the simulation's noise and
    friction decide.) The plant's torque limits are off, so the growth is not capped into a limit
    cycle by the rate limit."""
    lm = LoopModel()
    results = [lm.analyse(q) for q in sampler.sample(12, seed=4)]
    lo = min(results, key=lambda r: (r.delay_margin, -r.rho[max(r.rho)]))
    hi = max(results, key=lambda r: (r.delay_margin, -r.rho[max(r.rho)]))
    m = lo.delay_margin
    assert REQUIRED_DELAY_MARGIN <= m and m + 2 <= hi.delay_margin, \
        [r.delay_margin for r in results]
    log, reflex, _ = _run(lo.q, lag=m - 1)
    assert reflex is None, str(reflex)
    assert np.sqrt(np.mean(log.qd[-300:] ** 2)) < 0.02  # [rad/s]: still (noise ~1e-3)
    log, reflex, _ = _run(lo.q, lag=m + 1)
    assert reflex is not None and reflex.reason.startswith(("joint_velocity", "joint_position",
                                                            "simulation_unstable"))
    rho = float(np.abs(np.linalg.eigvals(lm.build(lo.q, m + 1).A)).max())
    assert rho > 1.0 and _growth_per_sample(log) == pytest.approx(rho, abs=0.015)
    log, reflex, _ = _run(hi.q, lag=m + 1)
    assert reflex is None, str(reflex)
    assert np.sqrt(np.mean(log.qd[-300:] ** 2)) < 0.02


def test_an_unstable_gain_set_is_called_unstable_and_diverges_a_stable_one_holds():
    """On time (lag 0): a CLIK faster than slowed-down, underdamped joint loops (kp / 100,
    kd / 50, ki / 1000, K_pc 60 1/s) is unstable in the analysis and in the runner, growing as
    the analysis' root; the defaults hold."""
    c = make_config("controller")
    slow = make_config("controller", {"kp": (c.kp / 100).tolist(), "kd": (c.kd / 50).tolist(),
                                      "ki": (c.ki / 1000).tolist(), "k_pc": 60.0})
    q = Q_READY
    r = LoopModel(LoopGains(controller=slow)).analyse(q, max_lag=0)
    assert r.delay_margin == -1 and r.rho[0] > 1.003
    log, reflex, _ = _run(q, gains=slow, steps=4000)
    assert reflex is not None
    assert _growth_per_sample(log) == pytest.approx(r.rho[0], abs=0.002)
    r = LoopModel(LoopGains()).analyse(q, max_lag=0)
    assert r.delay_margin == 0
    log, reflex, _ = _run(q, steps=1000)
    assert reflex is None and np.abs(log.qd).max() < 0.05


# --- the regular workspace -------------------------------------------------------------------
def test_sampler_draws_only_regular_configurations(sampler):
    qs = sampler.sample(50, seed=1)
    assert np.all(qs >= sampler.low) and np.all(qs <= sampler.high)
    assert all(sampler.sigma(q) >= WORKSPACE_SIGMA_MIN for q in qs)
    assert not any(sampler.self_collision(q) for q in qs)
    # The collision check is not vacuous: the elbow folded onto the upper arm collides.
    assert sampler.self_collision([0.0, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0])
    assert not sampler.self_collision(Q_READY)
    np.testing.assert_array_equal(sampler.sample(5, seed=1), qs[:5])  # seeded


@pytest.mark.parametrize("observer", OBSERVERS)
def test_every_regular_configuration_of_a_sample_of_200_has_the_required_margin(
        observer, sampler):
    lm = LoopModel(LoopGains(observer=observer))
    margins = [lm.analyse(q, max_lag=REQUIRED_DELAY_MARGIN).delay_margin
               for q in sampler.sample(200, seed=0)]
    assert min(margins) >= REQUIRED_DELAY_MARGIN, np.bincount(np.array(margins) + 1)


def test_without_conditioning_the_ekf_loop_loses_its_margin_near_singularities(sampler):
    """Negative control of the conditioning: near singularities (smallest singular value
    0.001-0.03) the loop closed through the EKF's raw J^-T wrench is unstable with a late
    command at most of them; conditioned, it keeps at least one sample of margin at all."""
    qs = _near_singular(sampler, 12, seed=5)
    raw = LoopModel(LoopGains(controller=make_config("controller",
                                                     {"wrench_sigma_threshold": 0.0})))
    cond = LoopModel(LoopGains())
    raw_m = np.array([raw.analyse(q, max_lag=1).delay_margin for q in qs])
    cond_m = np.array([cond.analyse(q, max_lag=1).delay_margin for q in qs])
    assert np.sum(raw_m < 1) >= len(qs) // 2, raw_m
    assert np.all(cond_m >= 1), cond_m


# --- the Kalman gain and the conditioning ---------------------------------------------------
def test_steady_kalman_gain_is_the_gain_the_filter_reaches_at_rest():
    model = RobotModel()
    c = make_config("controller")
    ekf = PaperEKF(model, make_config("ekf"), (c.kp, c.kd, c.ki), DT)
    q = np.array([0.65, -0.606, 1.209, -1.067, -1.406, 2.873, 0.788])
    ekf.step(np.zeros(7), q, None)
    u = np.concatenate([np.zeros(7), q, ekf.x[14:21]])
    for _ in range(2500):
        u[14:] = ekf.x[14:21]
        ekf.step(np.zeros(7), q, u)
    _, F = ekf.transition(ekf.x, u)
    K = ekf.steady_gain(F)
    np.testing.assert_allclose(K, ekf.K, rtol=0, atol=1e-9 * np.abs(ekf.K).max())
    K8 = ekf.steady_gain(F, doublings=6)
    assert np.abs(K8 - ekf.K).max() > 1e-3 * np.abs(ekf.K).max()  # 64 steps: not there yet


def test_wrench_conditioning_scales_only_the_near_singular_directions():
    rng = np.random.default_rng(2)
    s0 = 0.03
    U, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    V, _ = np.linalg.qr(rng.normal(size=(7, 7)))
    s = np.array([1.0, 0.5, 0.2, 0.08, 0.02, 0.006])
    J = U @ np.hstack([np.diag(s), np.zeros((6, 1))]) @ V.T
    C = wrench_conditioning(J, s0)
    scale = np.minimum(1.0, (s / s0) ** 2)
    np.testing.assert_allclose(U.T @ C @ U, np.diag(scale), atol=1e-12)
    # Torque -> wrench gain C J^-T: 1/s above the threshold, s / s0^2 <= 1/s0 below.
    gain = np.linalg.svd(C @ np.linalg.pinv(J.T), compute_uv=False)
    np.testing.assert_allclose(np.sort(gain), np.sort(np.where(s >= s0, 1 / s, s / s0 ** 2)),
                               rtol=1e-9)
    # Continuous across the threshold.
    J2 = U @ np.hstack([np.diag(np.r_[s[:5], s0 * (1 - 1e-9)]), np.zeros((6, 1))]) @ V.T
    J3 = U @ np.hstack([np.diag(np.r_[s[:5], s0 * (1 + 1e-9)]), np.zeros((6, 1))]) @ V.T
    assert np.abs(wrench_conditioning(J2, s0) - wrench_conditioning(J3, s0)).max() < 1e-6


def test_the_conditioner_passes_a_regular_jacobian_unchanged_and_reports_a_singular_one(sampler):
    model = RobotModel()
    cond = WrenchConditioner(WORKSPACE_SIGMA_MIN)
    h = np.array([1.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    assert cond(model.jacobian(Q_READY), h) is h and not cond.reduced and cond.status() == ""
    q = _near_singular(sampler, 1, seed=3)[0]
    J = model.jacobian(q)
    s = np.linalg.svd(J, compute_uv=False)
    assert s[-1] < WORKSPACE_SIGMA_MIN
    out = cond(J, h)
    assert cond.reduced and cond.sigma_min == pytest.approx(s[-1])
    np.testing.assert_allclose(out, wrench_conditioning(J, WORKSPACE_SIGMA_MIN) @ h)
    assert "compliance reduced near a singularity" in cond.status()
    # The kernel's test agrees with the SVD on both sides of the threshold.
    buf = np.empty((6, 6))
    rng = np.random.default_rng(3)
    for _ in range(200):
        J = model.jacobian(Q_READY + rng.normal(0.0, 1.0, 7))
        smin = np.linalg.svd(J, compute_uv=False)[-1]
        if abs(smin - 0.1) > 1e-6:
            assert kernels.singular_values_above(J, 0.1, buf) == (smin > 0.1)


# --- run-time checks ----------------------------------------------------------------------
def test_check_loop_refuses_gains_the_per_joint_check_lets_through():
    """kd 900 1/s on every joint: each joint's own loop survives a late sample (dt kd < 1), the
    whole loop (coupled through B(q), the CLIK and the observer) does not: refused with its
    margin."""
    from sensorless_impedance.core.position_controller import check_pid_stability

    assert check_loop(Q_READY, LoopGains()) is None
    fast_d = make_config("controller", {"kd": [900.0] * 7})
    check_pid_stability(fast_d.kp, fast_d.kd, fast_d.ki, DT)
    reason = check_loop(Q_READY, LoopGains(controller=fast_d))
    assert reason is not None and re.search(r"delay margin [01] sample\(s\) \(required 2\)",
                                            reason), reason
    assert "spectral radius by command lag {0: 1.00000, 1: 1.0" in reason


def test_check_equilibrium_refuses_an_unreachable_or_joint_limit_target():
    model = RobotModel()
    p, R = model.forward_kinematics(Q_READY)
    assert check_equilibrium(model, Q_READY, p + [0.0, 0.0, -0.05], R, LoopGains()) is None
    why = check_equilibrium(model, Q_READY, p + [0.0, 0.0, 1.0], R, LoopGains())
    assert why is not None and "cannot reach" in why


# --- closed loop over the workspace and near singularities --------------------------------
def _push(direction, start=2.0, duration=5.0, ramp=0.3, force=20.0):
    direction = np.asarray(direction, dtype=float) / np.linalg.norm(direction)

    def wrench(t):
        s = np.clip(min(t - start, start + duration - t) / ramp, 0.0, 1.0)
        w = 0.5 - 0.5 * np.cos(np.pi * s) if 0.0 < s < 1.0 else float(s >= 1.0)
        out = np.zeros(6)
        out[:3] = force * w * direction
        return out
    return wrench


def test_pushes_at_ten_regular_configurations_yield_f_over_k(sampler):
    """Ten configurations of the regular workspace, the EKF closing the loop: hold 2 s, then a
    20 N push along a random direction for 5 s. Stable, the actual TCP within 5 % of F/K over
    the last 2 s of the push, the EKF's force within 0.5 N RMSE over the push."""
    rng = np.random.default_rng(11)
    k_t = make_config("controller").stiffness[:3]
    for i, q0 in enumerate(sampler.sample(10, seed=11)):
        d = rng.normal(size=3)
        wrench = _push(d)
        log, reflex, loop = _run(q0, steps=7000, wrench=wrench, torque_limits=True, seed=i)
        assert reflex is None, (i, str(reflex))
        model = loop.model
        p = np.array([model.forward_kinematics(q)[0] for q in log.q_true[::50]])
        t = np.arange(0, 7000, 50) * DT
        f = np.array([wrench(tk)[:3] for tk in t])
        held = (t > 5.0) & (t < 7.0)
        moved = (p[held] - p[t < 1.9].mean(axis=0)).mean(axis=0)
        expected = f[held].mean(axis=0) / k_t
        assert np.linalg.norm(moved - expected) <= 0.05 * np.linalg.norm(expected), (
            i, moved, expected)
        h = log.estimates["ekf_observer"][1][:, :3]
        pushed = slice(2000, 7000)
        rmse = np.sqrt(np.mean((h[pushed] - log.truth_wrench[pushed, :3]) ** 2, axis=0))
        assert np.all(rmse <= 0.5), (i, rmse)


def test_near_singular_configurations_stay_bounded_and_report_reduced_compliance(sampler):
    """Smallest singular value 0.001-0.02, the EKF closing the loop, 1 s holding and a 10 N
    push for 1.5 s: no reflex (no oscillation grows), joint velocities below 0.3 rad/s (the
    CLIK's damping rises near the singularity; without it they reach ~0.5 rad/s and keep
    moving), the TCP within 5 mm of F/K's reach, and the controller reports that compliance is
    reduced."""
    for i, q0 in enumerate(_near_singular(sampler, 4, seed=8, high=0.02)):
        wrench = _push([0.3, -0.5, 1.0], start=1.0, duration=1.5, force=10.0)
        log, reflex, loop = _run(q0, steps=3000, wrench=wrench, torque_limits=True, seed=i)
        assert reflex is None, (i, str(reflex))
        assert np.abs(log.qd).max() < 0.3, i  # [rad/s]
        model = loop.model
        p0 = model.forward_kinematics(log.q_true[0])[0]
        drift = max(np.linalg.norm(model.forward_kinematics(q)[0] - p0)
                    for q in log.q_true[::100])
        assert drift < 10.0 / 2000.0 + 0.005, (i, drift)  # [m]: F/K plus 5 mm
        cond = loop.controller.conditioner
        assert cond.reduced and cond.sigma_min < WORKSPACE_SIGMA_MIN, i
        assert "compliance reduced near a singularity" in cond.status()


def test_cli_stability_reports_the_margin_and_exits_1_without_it(tmp_path, capsys):
    import json

    from sensorless_impedance import cli

    figure = tmp_path / "stability.png"
    assert cli.main(["stability", "--sample", "3", "--seed", "2", "--observer", "all",
                     "--json", "--figure", str(figure)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["observers"]) == set(OBSERVERS) and figure.stat().st_size > 10_000
    for r in report["observers"].values():
        assert r["all_have_margin"] and len(r["configurations"]) == 3
        assert r["worst"]["delay_margin"] >= REQUIRED_DELAY_MARGIN
        assert r["limiting_gains"][0][0].startswith("controller.")
    params = tmp_path / "fast_d.yaml"
    params.write_text("impedance_controller:\n  ros__parameters:\n    kd: [900.0, 900.0, 900.0, "
                      "900.0, 900.0, 900.0, 900.0]\n")
    assert cli.main(["stability", "--params-file", str(params), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "NOT MET" in out and "worst at q = [0.000, -0.785" in out
    assert cli.main(["stability", "--q", "0 0 0"]) == 2
    assert "--q: expected 7 joint positions" in capsys.readouterr().err


def test_the_damped_wrench_kernel_is_the_damped_least_squares_wrench():
    from sensorless_impedance.core.controller import (
        jacobian_transpose_pinv,
        wrench_from_joint_torques,
    )

    model = RobotModel()
    rng = np.random.default_rng(6)
    for _ in range(20):
        J = model.jacobian(Q_READY + rng.normal(0.0, 0.5, 7))
        tau = rng.normal(0.0, 2.0, 7)
        for damping in (1e-6, 0.05):
            np.testing.assert_allclose(wrench_from_joint_torques(J, tau, damping),
                                       jacobian_transpose_pinv(J, damping) @ tau,
                                       rtol=1e-9, atol=1e-9)
