"""The controller's per-sample pipeline alone (no ROS): the safety layer in front of the
ImpedanceController, the checks of a new configuration or equilibrium, and that with valid
inputs it is the bare controller, bit for bit."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from sensorless_impedance.core.controller import ImpedanceController
from sensorless_impedance.core.controller_pipeline import (
    ControllerPipeline,
    SafetyOptions,
    WrenchBuffer,
)
from sensorless_impedance.core.conventions import DT, Q_READY
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.stability import LoopGains

NS = int(round(DT * 1e9))  # [ns] per sample
PUSH = np.array([0.0, 0.0, -20.0, 0.0, 0.0, 0.5])  # [N, Nm]
CONFIG = make_config("controller")


@pytest.fixture(scope="module")
def model():
    return RobotModel(armature=CONFIG.armature)


def _pipeline(model, observer="ekf", **options) -> ControllerPipeline:
    opts = dataclasses.replace(SafetyOptions.defaults(), **options)
    return ControllerPipeline(model, CONFIG, opts, LoopGains(controller=CONFIG, observer=observer))


def _states(n: int):
    """A smooth joint motion around the ready pose: (q (7,) [rad], qd (7,) [rad/s]) per sample."""
    t = np.arange(n) * DT
    amp = 0.02 * np.arange(1, 8)
    q = np.asarray(Q_READY) + amp * np.sin(2.0 * np.pi * 0.5 * t)[:, None]
    qd = amp * 2.0 * np.pi * 0.5 * np.cos(2.0 * np.pi * 0.5 * t)[:, None]
    return q, qd


def _record(pipeline):
    """The wrench the impedance law gets at each step (the pipeline's output to it)."""
    used, step = [], pipeline.controller.step
    pipeline.controller.step = lambda q, qd, h: (used.append(h.copy()), step(q, qd, h))[1]
    return used


def _run(pipeline, wrench, n, h_stamp=lambda k: (k - 1) * NS):
    """n samples; sample k gets ``wrench(k)`` (the estimate of k-1) stamped ``h_stamp(k)``."""
    q, qd = _states(n)
    return [pipeline.step(k * NS, q[k], qd[k], wrench(k), h_stamp(k)).copy() for k in range(n)]


def test_with_valid_inputs_the_command_is_the_impedance_controllers_bit_for_bit(model):
    n = 300
    q, qd = _states(n)
    pipeline = _pipeline(model)
    bare = ImpedanceController(model, CONFIG, DT)
    bare.reset(q[0])
    ramp = lambda k: PUSH * min(1.0, k / 200)
    ours = _run(pipeline, ramp, n)
    theirs = [bare.step(q[k], qd[k], np.zeros(6) if k == 0 else ramp(k)).copy()
              for k in range(n)]
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(pipeline.reference, bare.reference())
    assert not pipeline.faults.counts
    # Negative control: a force above the limit makes them differ.
    strong = _pipeline(model, max_wrench_force=10.0)
    assert not np.array_equal(_run(strong, ramp, n), theirs)


def test_a_stale_estimate_falls_back_to_zero_and_ramps_back(model):
    pipeline = _pipeline(model, stale_wrench_samples=5, wrench_ramp_time=0.01,  # 10 samples
                         max_wrench_force_rate=0.0, max_wrench_torque_rate=0.0)
    used = _record(pipeline)
    # Estimates fresh until sample 50, then frozen at the one of sample 49 until sample 80.
    _run(pipeline, lambda k: PUSH, 120,
         h_stamp=lambda k: (k - 1 if not 50 <= k < 80 else 49) * NS)
    used = np.array(used)
    np.testing.assert_array_equal(used[1:55], np.tile(PUSH, (54, 1)))  # 5 samples old: fresh
    np.testing.assert_array_equal(used[56:80], 0.0)  # older: stale, zero
    alpha = used[80:91, 2] / PUSH[2]
    np.testing.assert_allclose(alpha, np.minimum(1.0, np.arange(1, 12) / 10))  # ramped back
    np.testing.assert_array_equal(used[90:], np.tile(PUSH, (30, 1)))
    assert pipeline.faults.counts["wrench_fallback"] == 1
    assert "ms old" in pipeline.faults.last["wrench_fallback"]
    assert not pipeline.wrench_gate.fallback


def test_a_missing_or_invalid_estimate_falls_back(model):
    pipeline = _pipeline(model, wrench_ramp_time=0.0,  # back at once
                         max_wrench_force_rate=0.0, max_wrench_torque_rate=0.0)
    used = _record(pipeline)
    nan = np.full(6, np.nan)
    _run(pipeline, lambda k: None if k == 3 else (nan if k == 6 else PUSH), 8,
         h_stamp=lambda k: None if k == 3 else (k - 1) * NS)
    used = np.array(used)
    assert np.all(used[[3, 6]] == 0.0) and np.all(used[[2, 4, 5, 7]] == PUSH)
    assert pipeline.faults.counts["wrench_fallback"] == 2
    assert "not finite" in pipeline.faults.last["wrench_fallback"]


def test_a_force_above_the_limit_is_scaled_to_it_and_counted(model):
    pipeline = _pipeline(model, max_wrench_force_rate=0.0, max_wrench_torque_rate=0.0)
    used = _record(pipeline)
    strong = np.array([0.0, 300.0, -400.0, 0.0, 0.0, 1.0])  # 500 N
    _run(pipeline, lambda k: strong if k >= 10 else PUSH, 20)
    used = np.array(used)
    np.testing.assert_array_equal(used[1:10], np.tile(PUSH, (9, 1)))  # within: unchanged
    np.testing.assert_allclose(np.linalg.norm(used[10:, :3], axis=1), 150.0)
    np.testing.assert_allclose(used[10:], np.tile(strong * 150.0 / 500.0, (10, 1)))
    assert pipeline.faults.counts["wrench_force_limited"] == 10
    assert "500 N above the limit 150 N" in pipeline.wrench_limit_reason


def test_a_step_wrench_is_followed_at_the_rate_bound(model):
    step = np.array([0.0, 0.0, -100.0, 0.0, 0.0, 0.0])
    pipeline = _pipeline(model)  # 5000 N/s: 5 N per sample
    used = _record(pipeline)
    _run(pipeline, lambda k: step if k >= 10 else np.zeros(6), 40)
    fz = np.array(used)[:, 2]
    np.testing.assert_allclose(fz[10:30], -5.0 * np.arange(1, 21))
    np.testing.assert_array_equal(fz[30:], -100.0)
    assert pipeline.faults.counts["wrench_rate_limited"] == 19  # the 20th step is within it
    unbounded = _pipeline(model, max_wrench_force_rate=0.0, max_wrench_torque_rate=0.0)
    used = _record(unbounded)
    _run(unbounded, lambda k: step if k >= 10 else np.zeros(6), 12)
    assert used[10][2] == -100.0 and not unbounded.faults.counts


@pytest.mark.parametrize("policy", ["refuse", "approach"])
def test_a_far_equilibrium_is_refused_or_approached(model, policy):
    pipeline = _pipeline(model, observer="none", equilibrium_policy=policy,
                         equilibrium_speed=0.1)
    _run(pipeline, lambda k: None, 5)
    imp = pipeline.controller.impedance
    p0, R0 = imp.p_d.copy(), imp.R_d.copy()
    pipeline.request_equilibrium(p0 + [0.0, 0.0, -0.12], R0)  # beyond the 0.1 m step
    q, qd = _states(1)
    for k in range(5, 25):
        pipeline.step(k * NS, q[0], qd[0])
    if policy == "refuse":
        assert pipeline.faults.counts["equilibrium_refused"] == 1
        assert "0.12 m" in pipeline.faults.last["equilibrium_refused"]
        np.testing.assert_array_equal(imp.p_d, p0)
    else:
        assert not pipeline.faults.counts
        np.testing.assert_allclose(imp.p_d, p0 + [0.0, 0.0, -0.1 * DT * 20], atol=1e-12)
    # Within the step: taken at once, whatever the policy.
    pipeline.request_equilibrium(imp.p_d + [0.0, 0.02, 0.0], imp.R_d)
    p_before = imp.p_d.copy()
    pipeline.step(25 * NS, q[0], qd[0])
    assert imp.p_d[1] == pytest.approx(p_before[1] + 0.02, abs=1e-12)


def test_an_unreachable_equilibrium_is_refused_for_its_margin(model):
    pipeline = _pipeline(model, observer="none")
    _run(pipeline, lambda k: None, 3)
    imp = pipeline.controller.impedance
    p0 = imp.p_d.copy()
    pipeline.request_equilibrium(np.array([2.0, 0.0, 0.5]), imp.R_d)  # 2 m out: out of reach
    _run(pipeline, lambda k: None, 2)
    assert "cannot reach it" in pipeline.faults.last["equilibrium_refused"]
    np.testing.assert_array_equal(imp.p_d, p0)


def test_a_gain_change_without_margin_is_refused_and_the_old_gains_stay(model):
    pipeline = _pipeline(model, observer="none")
    no_margin = make_config("controller", {"kd": (900.0,) * 7})
    # Before any sample the configuration is unknown: only the per-joint checks run.
    assert pipeline.check_config(no_margin) is None
    q, qd = np.asarray(Q_READY, dtype=float), np.zeros(7)
    pipeline.step(0, q, qd)
    reason = pipeline.configure(no_margin)
    assert re.search(r"delay margin [01] sample\(s\) \(required 2\)", reason), reason
    assert pipeline.controller.config is CONFIG
    assert pipeline.faults.counts["config_refused"] == 1
    unstable = make_config("controller", {"mass": (1e-3,) * 6})
    assert "impedance axis 0" in pipeline.configure(unstable)
    assert pipeline.controller.config is CONFIG
    with_margin = make_config("controller", {"kd": CONFIG.kd[:6].tolist() + [300.0]})
    assert pipeline.configure(with_margin) is None
    assert pipeline.controller.config is with_margin
    assert pipeline.faults.counts["config_refused"] == 2


def test_faults_are_reported_once_each_with_the_count_so_far(model):
    pipeline = _pipeline(model, max_wrench_force=10.0, max_wrench_force_rate=0.0)
    _run(pipeline, lambda k: PUSH, 5)
    (line,) = pipeline.faults.unreported()
    assert line.startswith("wrench_force_limited: 4 new (4 so far), last: estimated force")
    assert pipeline.faults.unreported() == []
    _run(pipeline, lambda k: PUSH, 2)  # restarts nothing: both samples limited
    assert pipeline.faults.unreported()[0].startswith("wrench_force_limited: 2 new (6 so far)")


def test_restart_resets_at_the_next_sample_with_zero_wrench(model):
    pipeline = _pipeline(model)
    used = _record(pipeline)
    _run(pipeline, lambda k: PUSH, 5)
    pipeline.restart()
    q = np.asarray(Q_READY, dtype=float)
    pipeline.step(10 * NS, q, np.zeros(7), PUSH, 9 * NS)
    np.testing.assert_array_equal(used[-1], 0.0)
    np.testing.assert_allclose(pipeline.controller.impedance.p_d, model.forward_kinematics(q)[0])


def test_wrench_buffer_finds_the_newest_estimate_at_or_before_a_stamp():
    buf = WrenchBuffer(size=4)
    assert buf.newest_at(10) == (None, None) and buf.newest_stamp_ns is None
    for k in range(6):  # stamps 0, 10, ..., 50; the buffer keeps 20..50
        buf.add(10 * k, np.full(3, float(k)), np.full(3, -float(k)))
    h, s = buf.newest_at(35)
    assert s == 30 and h.tolist() == [3.0] * 3 + [-3.0] * 3
    assert buf.newest_at(50)[1] == 50 and buf.newest_stamp_ns == 50
    assert buf.newest_at(15) == (None, None)  # 10 was dropped


def _runner(force_limit: float):
    from sensorless_impedance.core.runner import ClosedLoop, RunSettings

    settings = RunSettings(wrench_source="truth", momentum_sweep=(), commanded_torque_ekf=False,
                           safety=dataclasses.replace(SafetyOptions.defaults(),
                                                      max_wrench_force=force_limit))
    push = np.array([0.0, 0.0, -60.0, 0.0, 0.0, 0.0])  # [N] ramped in over 0.1 s
    return ClosedLoop(settings, lambda t: push * min(1.0, t / 0.1), Q_READY)


def test_the_runner_closes_its_loop_through_the_same_limits_and_checks():
    loop = _runner(force_limit=40.0)
    used = _record(loop.pipeline)
    loop.run(200)
    used = np.array(used)
    # Sample k yields to the truth of k - 1, 60 N min(1, (k - 1) dt / 0.1 s): above 40 N from
    # k - 1 = 67 on.
    above = sum(60.0 * min(1.0, (k - 1) * DT / 0.1) > 40.0 for k in range(1, 200))
    assert loop.pipeline.faults.counts["wrench_force_limited"] == above
    assert np.linalg.norm(used[:, :3], axis=1).max() == pytest.approx(40.0)
    # Negative control: a limit above the push.
    free = _runner(force_limit=150.0)
    used = _record(free.pipeline)
    free.run(200)
    assert not free.pipeline.faults.counts
    assert np.linalg.norm(np.array(used)[-1, :3]) == pytest.approx(60.0)
    # A gain change without margin is refused by the runner too; the old gains stay.
    with pytest.raises(ValueError, match=r"delay margin [01] sample"):
        free.set_controller_config(make_config("controller", {"kd": (900.0,) * 7}))
    np.testing.assert_array_equal(free.controller.config.kd, CONFIG.kd)
