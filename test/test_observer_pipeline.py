"""The observer pipeline of the core alone (no ROS): joint-state gate -> observer -> health monitor
-> restart after a gap -> wrench, on a short simulated run (the runner's measurements and
references, a wrench pushing from 50 ms on), against the bare filters as the oracle."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.controller import (
    wrench_from_joint_torques,
    wrenches_from_joint_torques,
)
from sensorless_impedance.core.conventions import DT, JOINT_NAMES, OBSERVER_PREFIX, Q_READY
from sensorless_impedance.core.ekf import PaperEKF
from sensorless_impedance.core.ekf_commanded import CommandedTorqueEKF
from sensorless_impedance.core.momentum_observer import MomentumObserver, momentum_terms
from sensorless_impedance.core.observer_pipeline import ObserverPipeline
from sensorless_impedance.core.observers import OBSERVERS, make_observer, observer_entry
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.runner import ClosedLoop, RunSettings
from sensorless_impedance.core.safety import JointStateGate

N_SAMPLES = 400
WRENCH = np.array([6.0, -4.0, -10.0, 0.3, -0.2, 0.5])  # [N, Nm] at the TCP, base frame
GAP = range(200, 250)  # samples lost


@pytest.fixture(scope="module")
def run():
    """(q, qd, effort (N, 7), reference (N, 21): row k the controller's reference of sample k)."""
    loop = ClosedLoop(RunSettings(wrench_source="none", momentum_sweep=()),
                      lambda t: WRENCH.copy() if t >= 0.05 else np.zeros(6), Q_READY)
    log = loop.run(N_SAMPLES)
    return log.q.copy(), log.qd.copy(), log.effort.copy(), log.reference.copy()


def _config(name: str):
    return make_config(OBSERVERS[name].group)


def _pipeline(name: str, **kwargs) -> ObserverPipeline:
    return ObserverPipeline(make_observer(name, _config(name), DT,
                                          controller=make_config("controller")), **kwargs)


def _bare(name: str):
    """The bare filter of ``name``: step(k, q, qd, effort, reference) -> tau_ext (7,)."""
    cfg, ctrl, model = _config(name), make_config("controller"), RobotModel()
    if name == "ekf":
        kf = PaperEKF(model, cfg, (ctrl.kp, ctrl.kd, ctrl.ki), DT,
                      pid_model=RobotModel(armature=ctrl.armature))
        return lambda k, q, qd, e, ref: kf.step(qd[k], q[k], ref[k - 1] if k else None)
    if name == "ekf_commanded_torque":
        kf = CommandedTorqueEKF(model, cfg, DT)
        return lambda k, q, qd, e, ref: kf.step(qd[k], q[k], e[k])
    mo = MomentumObserver(model, cfg.k_o, DT)
    return lambda k, q, qd, e, ref: mo.step(*momentum_terms(model, q[k], qd[k]), e[k])


def _estimates(pipeline: ObserverPipeline, run, skip=(), shift: int = 1,
               restarts: list | None = None) -> np.ndarray:
    """tau_ext (N, 7) of the samples through the pipeline's gate (NaN rows where none), the
    reference of sample k - shift as input; the samples where it restarted into ``restarts``."""
    q, qd, effort, ref = run
    out = np.full((len(q), 7), np.nan)
    for k in range(len(q)):
        if k in skip:
            continue
        sample = pipeline.admit(JOINT_NAMES, q[k], qd[k], effort[k], k * 1_000_000)
        if sample is not None:
            est = pipeline.process(sample, ref[k - shift] if k >= shift else None)
            out[k] = est.tau_ext
            if est.restarted and restarts is not None:
                restarts.append((k, pipeline.observer.filter.x[7:14].copy()
                                 if pipeline.observer.filter is not None else None))
    return out


@pytest.mark.parametrize("name", list(OBSERVERS))
def test_each_registry_entry_matches_its_bare_filter_bit_for_bit(run, name):
    q, qd, effort, ref = run
    pipeline, bare = _pipeline(name), _bare(name)
    model = RobotModel()
    for k in range(N_SAMPLES):
        est = pipeline.step(q[k], qd[k], effort[k], ref[k - 1] if k else None)
        tau = bare(k, q, qd, effort, ref)
        np.testing.assert_array_equal(est.tau_ext, tau)
        np.testing.assert_array_equal(est.wrench,
                                      wrench_from_joint_torques(model.jacobian(q[k]), tau))
    assert np.abs(est.tau_ext).max() > 1.0  # it sees the push
    assert not pipeline.faults and pipeline.samples == N_SAMPLES
    assert OBSERVERS[name].prefix == OBSERVER_PREFIX[name]


def test_the_wrenches_of_a_recording_in_one_call_are_those_of_one_sample_at_a_time(rng):
    """ObserverPipeline.run's wrenches (one compiled call) against the per-sample function of
    the node's step, bit for bit, at configurations across the joint range and one near a
    singularity (the elbow stretched)."""
    model = RobotModel()
    q = rng.uniform(model.q_min, model.q_max, size=(40, 7))
    q[0] = np.array(Q_READY)
    q[1, 3] = -0.07  # panda_joint4 near its upper limit: the arm nearly stretched
    Js = np.stack([model.jacobian(qk) for qk in q])
    tau = rng.normal(0.0, 3.0, size=(40, 7))
    bulk = wrenches_from_joint_torques(Js, tau)
    one = np.stack([wrench_from_joint_torques(J, t) for J, t in zip(Js, tau, strict=True)])
    assert np.array_equal(bulk, one)
    assert np.all(np.isfinite(bulk)) and np.abs(bulk).max() > 1.0


@pytest.mark.parametrize("name", [n for n in OBSERVERS if n != "momentum"])
def test_a_recordings_run_recovers_as_its_steps_do(run, name):
    """ObserverPipeline.run (the compiled run of the EKFs, back in Python at each recovery)
    against ObserverPipeline.step one sample at a time, on a recording that trips the health
    monitor: a measurement 0.3 rad off for 60 samples (the windowed NIS trips: divergence), and
    a non-finite position (the state not finite: reset at that measurement; at the next sample
    the compiled dynamics refuse the non-finite q, Pinocchio's step it, and the filter is reset
    again at the next, finite, measurement)."""
    q, qd, effort, ref = (a.copy() for a in run)
    q[100:160, 1] += 0.3
    q[300, 2] = np.nan
    by_run = _pipeline(name)
    tau, wrench = by_run.run(q, qd, effort, ref)
    by_step = _pipeline(name)
    for k in range(N_SAMPLES):
        est = by_step.step(q[k], qd[k], effort[k], ref[k - 1] if k else None)
        np.testing.assert_array_equal(tau[k], est.tau_ext, err_msg=f"sample {k}")
        np.testing.assert_allclose(wrench[k], est.wrench, rtol=1e-12, atol=1e-12,
                                   err_msg=f"sample {k}")  # J in bulk: equal to rounding
    assert np.all(np.isnan(wrench[300])) and np.all(np.isfinite(tau[301:]))
    assert by_run.faults.counts == by_step.faults.counts
    assert by_run.faults.counts["divergence"] >= 1 and by_run.faults.counts["reset"] >= 2
    h_run, h_step = by_run.health, by_step.health
    assert np.array_equal(h_run.nis_window, h_step.nis_window)
    assert np.array_equal(h_run.window_state, h_step.window_state)
    kf_run, kf_step = by_run.observer.filter, by_step.observer.filter
    assert np.array_equal(kf_run.P, kf_step.P) and kf_run.nis == kf_step.nis


def test_the_paper_ekf_is_fed_the_reference_of_the_previous_sample(run):
    """Negative control of the comparison above: the reference of the same sample as input
    gives other estimates."""
    right, wrong = _pipeline("ekf", gate=JointStateGate()), _pipeline("ekf", gate=JointStateGate())
    a, b = _estimates(right, run), _estimates(wrong, run, shift=0)
    assert np.abs(a - b).max() > 1e-6


@pytest.mark.parametrize("name", list(OBSERVERS))
def test_a_restart_after_a_gap_keeps_tau_ext_and_tracks_on(run, name):
    q = run[0]
    full = _estimates(_pipeline(name, gate=JointStateGate(max_gap_samples=5)), run)
    pipeline = _pipeline(name, gate=JointStateGate(max_gap_samples=5))
    restarts = []
    gapped = _estimates(pipeline, run, skip=GAP, restarts=restarts)
    k_gap, k_restart = GAP.stop, GAP.stop + 1
    assert np.all(np.isnan(gapped[k_gap]))  # the first sample after the gap is refused ...
    assert pipeline.faults["gap"] == 1 and pipeline.faults["restart"] == 1
    assert "restarted" in pipeline.faults.last_reason
    kept = gapped[GAP.start - 1]
    assert np.abs(kept).max() > 1.0  # there is an estimate to keep
    np.testing.assert_array_equal(gapped[k_restart], kept)  # ... the next restarts, tau kept
    ((k, q_filter),) = restarts
    assert k == k_restart
    if q_filter is not None:  # the EKFs: restarted at the measurement
        np.testing.assert_array_equal(q_filter, q[k_restart])
    # tracking on: the estimate joins the one of the run without a gap
    assert np.abs(gapped[-1] - full[-1]).max() < 0.2 * np.abs(full[-1]).max()
    # Negative control: a restart that forgets tau_ext (a fresh observer) is far from it.
    fresh = _pipeline(name)
    fresh.step(q[k_restart], run[1][k_restart], run[2][k_restart], run[3][k_restart - 1])
    assert np.abs(fresh.estimate.tau_ext - kept).max() > 1.0


def test_a_refused_joint_state_is_counted_and_changes_nothing(run):
    q, qd, effort, ref = run
    clean, faulty = _pipeline("ekf", gate=JointStateGate()), _pipeline("ekf", gate=JointStateGate())
    bad = q[150].copy()
    bad[3] = np.nan
    out_clean, out_faulty = np.zeros((N_SAMPLES, 7)), np.zeros((N_SAMPLES, 7))
    for k in range(N_SAMPLES):
        u = ref[k - 1] if k else None
        out_clean[k] = clean.process(clean.admit(JOINT_NAMES, q[k], qd[k], effort[k],
                                                 k * 1_000_000), u).tau_ext
        if k == 150:
            x, P = faulty.observer.filter.x.copy(), faulty.observer.filter.P.copy()
            est = faulty.estimate.tau_ext.copy()
            assert faulty.admit(JOINT_NAMES, bad, qd[k], effort[k], k * 1_000_000) is None
            assert faulty.admit(JOINT_NAMES[::-1], q[k], qd[k], effort[k][:3],
                                k * 1_000_000) is None
            np.testing.assert_array_equal(faulty.observer.filter.x, x)
            np.testing.assert_array_equal(faulty.observer.filter.P, P)
            np.testing.assert_array_equal(faulty.estimate.tau_ext, est)
        out_faulty[k] = faulty.process(faulty.admit(JOINT_NAMES, q[k], qd[k], effort[k],
                                                    k * 1_000_000), u).tau_ext
    assert dict(faulty.faults.counts) == {"finite": 1, "length": 1}
    assert "expected 7" in faulty.faults.last_reason
    assert faulty.samples == clean.samples == N_SAMPLES
    np.testing.assert_array_equal(out_faulty, out_clean)


@pytest.mark.parametrize("name", [n for n in OBSERVERS if n != "momentum"])
def test_a_diverged_ekf_is_reset_counted_and_tracks_again(run, name):
    q, qd, effort, ref = run
    pipeline = _pipeline(name)
    window = pipeline.health.window
    events = []
    for k in range(N_SAMPLES):
        if k == 100:
            pipeline.observer.filter.x[-7:] += 200.0  # the fault: tau_ext far off
        est = pipeline.step(q[k], qd[k], effort[k], ref[k - 1] if k else None)
        if est.health is not None:
            events.append((k, est.health, est.tau_ext.copy()))
    # (with the push on, the first recovery may not be the last: each is counted)
    assert pipeline.faults["divergence"] == len(events) >= 1
    assert set(pipeline.faults.counts) == {"divergence"}
    k, reason, tau = events[0]
    assert 100 < k <= 100 + window + 1 and "divergence" in reason
    assert pipeline.faults.last_reason == events[-1][1]
    np.testing.assert_array_equal(tau, np.zeros(7))  # the estimate of that sample: reset
    bare = _bare(name)
    truth = np.array([bare(k, q, qd, effort, ref) for k in range(N_SAMPLES)])
    assert np.abs(est.tau_ext - truth[-1]).max() < 0.5  # tracking again


def test_without_a_fault_the_health_monitor_stays_silent(run):
    """Negative control of the divergence test: the same run, not corrupted."""
    q, qd, effort, ref = run
    pipeline = _pipeline("ekf")
    for k in range(N_SAMPLES):
        assert pipeline.step(q[k], qd[k], effort[k], ref[k - 1] if k else None).health is None
    assert not pipeline.faults and pipeline.faults.last_reason == ""


def test_a_bad_covariance_is_repaired_and_counted(run):
    q, qd, effort, ref = run
    pipeline = _pipeline("ekf_commanded_torque")
    for k in range(50):
        if k == 20:
            pipeline.observer.filter.P[0, 1] += 1.0  # not symmetric
        pipeline.step(q[k], qd[k], effort[k])
    assert dict(pipeline.faults.counts) == {"repair": 1}
    assert "repaired" in pipeline.faults.last_reason
    P = pipeline.observer.filter.P
    assert np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > 0.0


@pytest.mark.parametrize("period", [1, 4])
def test_diagnostics_come_with_the_first_step_and_every_period_th(run, period):
    q, qd, effort, ref = run
    pipeline = _pipeline("ekf", diagnostics_period=period)
    kf = pipeline.observer.filter
    given = []
    for k in range(20):
        est = pipeline.step(q[k], qd[k], effort[k], ref[k - 1] if k else None)
        if est.diagnostics is not None:
            given.append(k)
            y = kf.y
            np.testing.assert_array_equal(est.diagnostics, [np.sqrt(y[:7] @ y[:7]),
                                                            np.sqrt(y[7:] @ y[7:]), kf.nis])
    assert given == list(range(0, 20, period))
    momentum = _pipeline("momentum", diagnostics_period=period)
    assert momentum.step(q[0], qd[0], effort[0]).diagnostics is None  # it has none


def test_an_unknown_observer_name_is_refused_naming_the_choices():
    for call in (lambda: observer_entry("kalman"),
                 lambda: make_observer("kalman", _config("ekf"))):
        with pytest.raises(ValueError, match="'kalman'") as info:
            call()
        assert all(name in str(info.value) for name in OBSERVERS)
