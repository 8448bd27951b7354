"""Tests of core.metrics and of analysis.analyze_bag on synthetic recordings (no bag file, no
ROS)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sensorless_impedance.analysis import report as analysis
from sensorless_impedance.core import metrics
from sensorless_impedance.core.conventions import JOINT_NAMES, Topics
from sensorless_impedance.core.series import Bag, JointStateSeries, WrenchSeries

DT = 1e-3  # [s]
T0_NS = 5_000_000_000  # a recording that does not start at 0


# --------------------------------------------------------------------------------------------------
# Synthetic signals
# --------------------------------------------------------------------------------------------------
def _rotvec_to_R(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v)
    if angle < 1e-15:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _smooth_random(rng, n: int, k: int = 1) -> np.ndarray:
    """(n, k) band-limited noise: white noise through a 60-sample Hann window, unit std."""
    window = np.hanning(60)
    x = np.column_stack(
        [np.convolve(rng.standard_normal(n + 200), window, mode="same")[100:-100] for _ in range(k)]
    )
    return x / x.std(axis=0)


def _ramp(t, t_on, ramp_s):
    """0 before t_on, cosine ramp to 1 over ramp_s."""
    s = np.clip((t - t_on) / ramp_s, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def _profile(t, pulses, ramp_s=0.5) -> np.ndarray:
    """(N, 6) scripted wrench: pulses of (onset [s], flat-top duration [s], wrench (6,))."""
    w = np.zeros((t.size, 6))
    for onset, hold_s, wrench in pulses:
        shape = _ramp(t, onset, ramp_s) - _ramp(t, onset + ramp_s + hold_s, ramp_s)
        w += shape[:, None] * np.asarray(wrench, dtype=float)
    return w


PUSH = (2.0, 3.0, [0, 0, -10.0, 0, 0, 0])  # onset [s], flat top [s], wrench
TWIST = (7.0, 3.0, [0, 0, 0, 0, 0, 1.0])
BLIP = (0.3, 0.6, [5.0, 0, 0, 0, 0, 0])  # flat top shorter than min_duration


# --------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------
def test_rmse_nrmse_peak_on_known_signals():
    t = np.arange(0, 10, DT)
    truth = np.column_stack(
        [np.sin(2 * np.pi * t), 3 * np.sin(2 * np.pi * 0.5 * t), np.full(t.size, 2.0)]
    )
    alternating = np.where(np.arange(t.size) % 2 == 0, 0.3, -0.3)
    est = truth + np.column_stack([np.full(t.size, 0.1), alternating, np.full(t.size, 0.2)])

    np.testing.assert_allclose(metrics.rmse(est, truth), [0.1, 0.3, 0.2], rtol=1e-9)
    np.testing.assert_allclose(metrics.peak_error(est, truth), [0.1, 0.3, 0.2], rtol=1e-9)
    nr = metrics.nrmse(est, truth)
    np.testing.assert_allclose(nr[:2], [0.1 * math.sqrt(2), 0.3 * math.sqrt(2) / 3], rtol=1e-3)
    assert math.isnan(nr[2])  # constant truth: nothing to normalize by
    assert metrics.rmse(est[:, 0], truth[:, 0]).shape == ()


def test_peak_error_is_the_largest_deviation():
    truth = np.zeros((100, 2))
    est = truth.copy()
    est[40, 0], est[70, 1] = -2.5, 0.7
    np.testing.assert_allclose(metrics.peak_error(est, truth), [2.5, 0.7])


def test_align_by_stamp_intersects_and_sorts():
    stamp_a = np.array([30, 10, 20, 40], dtype=np.int64)
    a = np.array([3.0, 1.0, 2.0, 4.0])
    stamp_b = np.array([20, 40, 50, 10], dtype=np.int64)
    b = np.array([[2.0, -2.0], [4.0, -4.0], [5.0, -5.0], [1.0, -1.0]])
    stamp, a_rows, b_rows = metrics.align_by_stamp(stamp_a, a, stamp_b, b)
    np.testing.assert_array_equal(stamp, [10, 20, 40])
    np.testing.assert_array_equal(a_rows, [1.0, 2.0, 4.0])
    np.testing.assert_array_equal(b_rows[:, 0], a_rows)


@pytest.mark.parametrize("shift", [7, -7, 0])
def test_delay_recovers_a_known_shift(shift):
    rng = np.random.default_rng(1)
    n, pad = 20_000, 100
    signal = _smooth_random(rng, n + 2 * pad, 3)
    truth = signal[pad : pad + n]
    est = signal[pad - shift : pad - shift + n]  # est(t) = truth(t - shift)
    delay = metrics.delay_ms(est, truth, DT)
    np.testing.assert_allclose(delay, shift * DT * 1e3, atol=0.1)
    assert delay.shape == (3,)


def test_delay_per_column_and_for_one_signal():
    rng = np.random.default_rng(2)
    n, pad = 10_000, 50
    signal = _smooth_random(rng, n + 2 * pad, 3)
    shifts = [0, 3, -12]
    truth = signal[pad : pad + n]
    est = np.column_stack([signal[pad - s : pad - s + n, j] for j, s in enumerate(shifts)])
    np.testing.assert_allclose(metrics.delay_ms(est, truth, DT), shifts, atol=0.1)
    one = metrics.delay_ms(est[:, 2], truth[:, 2], DT)
    assert np.ndim(one) == 0 and abs(one + 12) < 0.1
    # A lag beyond the search range cannot be found: the search is bounded.
    assert abs(metrics.delay_ms(est[:, 2], truth[:, 2], DT, max_lag_s=0.005)) <= 5.0 + 1e-9


def test_delay_of_a_constant_signal_is_nan():
    truth = np.sin(np.arange(1000) * 0.01)
    assert math.isnan(metrics.delay_ms(np.ones(1000), truth, DT))


def test_estimate_statistics():
    t = np.arange(0, 10, DT)
    est = np.column_stack([2 * np.sin(2 * np.pi * t), np.full(t.size, -1.5)])
    stats = metrics.estimate_statistics(est)
    np.testing.assert_allclose(stats["rms"], [math.sqrt(2), 1.5], rtol=1e-6)
    np.testing.assert_allclose(stats["mean"], [0.0, -1.5], atol=1e-9)
    np.testing.assert_allclose(stats["peak"], [2.0, 1.5], rtol=1e-6)


# --------------------------------------------------------------------------------------------------
# Holds and compliance
# --------------------------------------------------------------------------------------------------
def test_detect_holds_finds_flat_tops_and_ignores_short_ones():
    t = np.arange(0, 12, DT)
    wrench = _profile(t, [BLIP, PUSH, TWIST])
    holds = metrics.detect_holds(t, wrench, min_duration=1.5)

    assert [h.kind for h in holds] == ["push", "twist"]
    for hold, (onset, hold_s, w) in zip(holds, [PUSH, TWIST], strict=True):
        assert abs(hold.t_start - (onset + 0.5)) < 0.1
        assert abs(hold.t_end - (onset + 0.5 + hold_s)) < 0.1
        assert hold.t_end - hold.t_start > hold_s - 0.2
        np.testing.assert_allclose(hold.wrench, w, atol=5e-3)  # includes ramp ends within tol
        assert abs(hold.t_onset - onset) < 2e-3  # the ramp's start, not the flat top's
        assert abs(hold.t_release - (onset + 1.0 + hold_s)) < 2e-3


def test_detect_holds_ignores_zero_and_slow_ramps():
    t = np.arange(0, 10, DT)
    assert metrics.detect_holds(t, np.zeros((t.size, 6))) == []
    slow = np.zeros((t.size, 6))
    slow[:, 0] = 2.0 * t  # 2 N/s: never constant within 0.2 N for 1.5 s
    assert metrics.detect_holds(t, slow) == []


def _pose_trace(t, wrench, stiffness, factor, rng):
    """TCP poses displaced by factor * wrench / K from a fixed pose, with measurement noise."""
    p0 = np.array([0.4, -0.1, 0.5])
    R0 = _rotvec_to_R([np.pi, 0.1, 0.0])
    disp = factor * wrench / stiffness
    p = p0 + disp[:, :3] + 2e-5 * rng.standard_normal((t.size, 3))
    R = np.stack([_rotvec_to_R(d[3:] + 2e-4 * rng.standard_normal(3)) @ R0 for d in disp])
    return p, R


@pytest.mark.parametrize("factor", [1.0, 0.5])
def test_compliance_ratio_of_a_trace_that_yields_factor_times_f_over_k(factor):
    rng = np.random.default_rng(3)
    t = np.arange(0, 12, DT)
    wrench = _profile(t, [PUSH, TWIST])
    stiffness = np.array([2000.0, 2000.0, 2000.0, 100.0, 100.0, 100.0])
    p, R = _pose_trace(t, wrench, stiffness, factor, rng)
    holds = metrics.detect_holds(t, wrench)
    results = metrics.compliance_during_holds(t, p, R, holds, stiffness)

    assert [r["kind"] for r in results] == ["push", "twist"]
    for r in results:
        assert r["note"] == ""
        assert abs(r["ratio"] - factor) < 0.01
        assert abs(r["error_pct"] - 100 * (factor - 1)) < 1.0
        np.testing.assert_allclose(r["actual"], factor * r["expected"], atol=2e-4)
    np.testing.assert_allclose(results[0]["expected"][:3], [0, 0, -0.005], atol=1e-5)
    np.testing.assert_allclose(results[1]["expected"][3:], [0, 0, 0.01], atol=1e-5)


def test_compliance_baseline_is_taken_before_the_ramp():
    """A trace that moves only during the ramp and flat top: a baseline right before t_start
    (inside the ramp) would halve the displacement; the ramp start gives the full one."""
    t = np.arange(0, 12, DT)
    wrench = _profile(t, [PUSH])
    stiffness = np.full(6, 1000.0)
    p, R = _pose_trace(t, wrench, stiffness, 1.0, np.random.default_rng(4))
    holds = metrics.detect_holds(t, wrench)
    late = [
        metrics.Hold(h.t_start, h.t_end, h.wrench, h.kind, h.t_start, h.t_release) for h in holds
    ]
    assert abs(metrics.compliance_during_holds(t, p, R, holds, stiffness)[0]["ratio"] - 1) < 0.01
    assert metrics.compliance_during_holds(t, p, R, late, stiffness)[0]["ratio"] < 0.8


def test_so3_log_inverts_the_exponential():
    rng = np.random.default_rng(5)
    for v in [
        np.zeros(3), [1e-9, 0, 0], [0, 0, 0.3], *rng.normal(size=(5, 3)), [0, np.pi - 1e-6, 0]
    ]:
        v = np.asarray(v, dtype=float)
        if np.linalg.norm(v) > np.pi:
            v = v / np.linalg.norm(v) * 2.5
        np.testing.assert_allclose(metrics.so3_log(_rotvec_to_R(v)), v, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# Shape errors
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: metrics.rmse(np.zeros((10, 7)), np.zeros((10, 6))), "est"),
        (lambda: metrics.nrmse(np.zeros((10, 2, 2)), np.zeros((10, 2, 2))), "est"),
        (lambda: metrics.peak_error(np.zeros(5), np.zeros((0,))), "truth"),
        (lambda: metrics.delay_ms(np.zeros(10), np.zeros(11), DT), "est"),
        (lambda: metrics.delay_ms(np.zeros(10), np.zeros(10), 0.0), "dt"),
        (lambda: metrics.align_by_stamp(np.arange(3), np.zeros(4), np.arange(3), np.zeros(3)), "a"),
        (
            lambda: metrics.align_by_stamp(
                np.arange(3), np.zeros(3), np.zeros((3, 1)), np.zeros(3)
            ),
            "stamp_b",
        ),
        (lambda: metrics.detect_holds(np.arange(10.0), np.zeros((10, 5))), "wrench"),
        (lambda: metrics.detect_holds(np.zeros((10, 1)), np.zeros((10, 6))), "t"),
        (lambda: metrics.estimate_statistics(np.zeros((0, 3))), "est"),
        (
            lambda: metrics.compliance_during_holds(
                np.arange(4.0), np.zeros((4, 3)), np.zeros((4, 3)), [], np.ones(6)
            ),
            "tcp_R",
        ),
        (
            lambda: metrics.compliance_during_holds(
                np.arange(4.0), np.zeros((3, 3)), np.zeros((4, 3, 3)), [], np.ones(6)
            ),
            "tcp_p",
        ),
        (
            lambda: metrics.compliance_during_holds(
                np.arange(4.0), np.zeros((4, 3)), np.zeros((4, 3, 3)), [], np.ones(3)
            ),
            "stiffness6",
        ),
    ],
)
def test_shape_errors_name_the_argument(call, name):
    with pytest.raises(ValueError, match=rf"^{name}:"):
        call()


# --------------------------------------------------------------------------------------------------
# analyze_bag on synthetic recordings
# --------------------------------------------------------------------------------------------------
STIFFNESS = np.array([1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0])
CONFIG_YAML = (
    "controller:\n  stiffness: [1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0]\n  damping_ratio: 0.7\n"
)


def _joint_series(stamp, names, effort, position=None) -> JointStateSeries:
    zeros = np.zeros((stamp.size, len(names)))
    return JointStateSeries(
        stamp, stamp.copy(), tuple(names), zeros if position is None else position, zeros, effort
    )


def _wrench_series(stamp, wrench) -> WrenchSeries:
    return WrenchSeries(
        stamp, stamp.copy(), "panda_link0", wrench[:, :3].copy(), wrench[:, 3:].copy()
    )


def _fk(q):
    """Stand-in forward kinematics: the TCP position is q[:3], its rotation vector q[3:6]."""
    return np.asarray(q[:3]), _rotvec_to_R(q[3:6])


def _truth_torques(t):
    j = np.arange(7)[None, :]
    return (1 + 0.5 * j) * np.sin(2 * np.pi * (0.3 + 0.1 * j) * t[:, None] + j) + 0.5 * np.sin(
        2 * np.pi * 1.7 * t[:, None] + 2 * j
    )


def _synthetic_bag(seed=0, truth=True, config=True, reorder_ekf=False) -> Bag:
    rng = np.random.default_rng(seed)
    t = np.arange(0, 12, DT)
    stamp = T0_NS + np.round(t * 1e9).astype(np.int64)
    names = list(JOINT_NAMES)
    wrench = _profile(t, [BLIP, PUSH, TWIST])

    ekf = _truth_torques(t - 0.005) + 0.02 * rng.standard_normal((t.size, 7))
    momentum = _truth_torques(t - 0.020) + 0.2 * rng.standard_normal((t.size, 7))
    ekf_names = names
    if reorder_ekf:
        order = [3, 6, 0, 5, 1, 4, 2]
        ekf, ekf_names = ekf[:, order], [names[i] for i in order]

    # Measured joint positions whose stand-in FK yields exactly K^-1 wrench from a fixed pose
    # (+ noise), published in reversed name order to exercise the name mapping of /joint_states too.
    q = np.zeros((t.size, 7))
    q[:, :3] = (
        np.array([0.4, 0.0, 0.5])
        + wrench[:, :3] / STIFFNESS[:3]
        + 1e-5 * rng.standard_normal((t.size, 3))
    )
    q[:, 3:6] = wrench[:, 3:] / STIFFNESS[3:]

    topics = {
        Topics.JOINT_STATES: _joint_series(stamp, names[::-1], np.zeros((t.size, 7)), q[:, ::-1]),
        Topics.estimate_torques("ekf_observer"): _joint_series(stamp, ekf_names, ekf),
        Topics.estimate_torques("momentum_observer"): _joint_series(stamp, names, momentum),
        Topics.estimate_wrench("ekf_observer"): _wrench_series(
            stamp, wrench + 0.05 * rng.standard_normal(wrench.shape)
        ),
        Topics.estimate_wrench("momentum_observer"): _wrench_series(
            stamp, wrench + 0.5 * rng.standard_normal(wrench.shape)
        ),
    }
    if truth:
        topics[Topics.TRUTH_TORQUES] = _joint_series(stamp, names, _truth_torques(t))
        topics[Topics.TRUTH_WRENCH] = _wrench_series(stamp, wrench)
    metadata = {"sensorless_impedance": {"config_yaml": CONFIG_YAML}} if config else {}
    return Bag(topics=topics, metadata=metadata)


@pytest.fixture(scope="module")
def result():
    return analysis.analyze_bag(_synthetic_bag(), fk=_fk)


def test_analyze_bag_ranks_the_observers(result):
    assert result["ground_truth"] is True
    assert sorted(result["observers"]) == ["ekf_observer", "momentum_observer"]
    ekf, momentum = result["observers"]["ekf_observer"], result["observers"]["momentum_observer"]
    assert list(ekf["joints"]) == list(JOINT_NAMES)
    assert ekf["mean_rmse"] < momentum["mean_rmse"]
    assert ekf["max_nrmse"] < momentum["max_nrmse"]
    for name in JOINT_NAMES:
        assert abs(ekf["joints"][name]["delay_ms"] - 5.0) < 0.5
        assert abs(momentum["joints"][name]["delay_ms"] - 20.0) < 1.0
        assert ekf["joints"][name]["rmse"] < momentum["joints"][name]["rmse"]
    assert abs(ekf["max_delay_ms"] - 5.0) < 0.5
    assert set(ekf["wrench_rmse"]) == {"fx", "fy", "fz", "tx", "ty", "tz"}
    for axis in ekf["wrench_rmse"]:
        assert abs(ekf["wrench_rmse"][axis] - 0.05) < 0.01
        assert ekf["wrench_rmse"][axis] < momentum["wrench_rmse"][axis]
    assert abs(result["duration_s"] - 12.0) < 2e-3 and result["samples"] == 12_000
    json.dumps(result, allow_nan=False)  # plain JSON: no numpy types, no NaN


def test_analyze_bag_maps_joints_by_name(result):
    reordered = analysis.analyze_bag(_synthetic_bag(reorder_ekf=True), fk=_fk)
    assert reordered["observers"]["ekf_observer"] == result["observers"]["ekf_observer"]


def test_analyze_bag_compliance_uses_the_configured_stiffness(result):
    assert result["stiffness_source"] == "config: controller.stiffness"
    np.testing.assert_allclose(result["stiffness"], STIFFNESS)
    holds = result["holds"]
    assert [h["kind"] for h in holds] == ["push", "twist"]
    for h in holds:
        assert abs(h["ratio"] - 1.0) < 0.01, h
    np.testing.assert_allclose(holds[0]["expected"], [0, 0, -0.01, 0, 0, 0], atol=1e-5)

    default = analysis.analyze_bag(_synthetic_bag(config=False), fk=_fk)
    assert default["stiffness_source"].startswith("default")
    np.testing.assert_allclose(default["stiffness"], analysis.DEFAULT_STIFFNESS)
    for h in default["holds"]:  # the trace yields 1/K_config = 2/K_default
        assert abs(h["ratio"] - 2.0) < 0.02


def test_analyze_bag_without_ground_truth_reports_statistics():
    stats = analysis.analyze_bag(_synthetic_bag(truth=False), fk=_fk)
    assert stats["ground_truth"] is False
    assert stats["holds"] == []
    truth_rms = np.sqrt(np.mean(_truth_torques(np.arange(0, 12, DT)) ** 2, axis=0))
    for prefix in ("ekf_observer", "momentum_observer"):
        joints = stats["observers"][prefix]["joints"]
        assert list(joints) == list(JOINT_NAMES)
        assert "rmse" not in joints["panda_joint1"]
        np.testing.assert_allclose([joints[n]["rms"] for n in JOINT_NAMES], truth_rms, rtol=0.05)
        assert set(stats["observers"][prefix]["wrench"]) == {"fx", "fy", "fz", "tx", "ty", "tz"}
    json.dumps(stats, allow_nan=False)
    assert "no ground truth" in analysis.format_table(stats)


@pytest.mark.parametrize("truth", [True, False])
def test_analyze_bag_writes_metrics_and_figures(tmp_path, truth):
    out = analysis.analyze_bag(_synthetic_bag(truth=truth), out_dir=tmp_path / "out", fk=_fk)
    for name in ("metrics.json", *analysis.FIGURES):
        path = tmp_path / "out" / name
        assert path.is_file() and path.stat().st_size > 1000, name
    for name in analysis.FIGURES:
        assert (tmp_path / "out" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "out" / "metrics.json", encoding="utf-8") as f:
        assert json.load(f) == out


def test_format_table_lists_observers_joints_and_holds(result):
    table = analysis.format_table(result)
    for text in (
        "ekf_observer", "momentum_observer", "panda_joint7", "wrench RMSE", "holds: 2", "push",
        "twist",
    ):
        assert text in table
    assert "nan" not in table.lower()
