"""Tests of the generalised momentum observer (De Luca): a first-order filter of tau_ext, 1/K_O.

In the ideal case r_dot = K_O (tau_ext - r): after a step of tau_ext at t_s, r(t) = (1 - exp(-K_O
(t - t_s))) tau_ext, so r reaches 1 - 1/e = 63.2% at t_s + 1/K_O and half the step at t_s +
ln 2 / K_O. The plant runs without measurement noise so that the response is the observer's alone.
"""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.conventions import DT, N_JOINTS, Q_READY
from sensorless_impedance.core.momentum_observer import MomentumObserver, momentum_terms
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.plant import PandaPlant
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.runner import ClosedLoop, RunSettings, momentum_prefix

GAINS = (20.0, 50.0)  # K_O [1/s]
T_STEP = 0.2  # [s]
WRENCH = np.array([8.0, -5.0, -15.0, 0.5, -0.3, 0.8])  # [N, Nm] at the TCP, base frame
NOISE_FREE = {"noise_position": 0.0, "noise_velocity": 0.0}


def _step_wrench(t: float) -> np.ndarray:
    return WRENCH.copy() if t >= T_STEP - 1e-12 else np.zeros(6)


@pytest.fixture(scope="module")
def stiff_run():
    """Closed loop under stiff position control ('none'), a wrench step at T_STEP."""
    settings = RunSettings(wrench_source="none", plant=make_config("plant", NOISE_FREE),
                           momentum_sweep=GAINS)
    loop = ClosedLoop(settings, _step_wrench, Q_READY)
    n = int(round((T_STEP + 5.0 / min(GAINS)) / DT))
    log = loop.run(n)
    k_step = int(np.argmax(np.any(log.truth_tau != 0.0, axis=1)))
    assert log.stamp_ns[k_step] == pytest.approx(T_STEP * 1e9, abs=1)
    return log, k_step


def _first_order(truth: np.ndarray, k_o: float) -> np.ndarray:
    """The ideal continuous first-order filter of the sampled truth (zero-order hold)."""
    a = np.exp(-k_o * DT)
    out = np.zeros_like(truth)
    for k in range(1, len(truth)):
        out[k] = a * out[k - 1] + (1.0 - a) * truth[k - 1]
    return out


def test_residual_is_zero_at_rest(stiff_run):
    log, k_step = stiff_run
    for k_o in GAINS:
        r = log.estimates[momentum_prefix(k_o)][0]
        assert np.abs(r[:k_step + 1]).max() < 1e-6  # [Nm]; before the step reaches it


@pytest.mark.parametrize("k_o", GAINS)
def test_step_response_reaches_63_percent_at_one_time_constant(stiff_run, k_o):
    log, k_step = stiff_run
    r = log.estimates[momentum_prefix(k_o)][0]
    truth = log.truth_tau
    joints = np.abs(truth[k_step]) > 1.0  # joints the step loads [Nm]
    assert joints.sum() >= 3
    for t_rel, expected in ((np.log(2.0) / k_o, 0.5), (1.0 / k_o, 1.0 - np.exp(-1.0)),
                            (3.0 / k_o, 1.0 - np.exp(-3.0))):
        k = k_step + int(round(t_rel / DT))
        fraction = r[k, joints] / truth[k, joints]
        # Tolerance: the 1 kHz discretisation (forward rectangle) shifts the fraction by O(K_O dt).
        np.testing.assert_allclose(fraction, expected, atol=0.02 + 0.5 * k_o * DT)


@pytest.mark.parametrize("k_o", GAINS)
def test_fitted_time_constant_is_one_over_k_o(stiff_run, k_o):
    """log(1 - r / tau_ext) is linear in time with slope -K_O."""
    log, k_step = stiff_run
    r = log.estimates[momentum_prefix(k_o)][0]
    truth = log.truth_tau
    n = int(round(2.0 / k_o / DT))
    t = np.arange(1, n + 1) * DT
    for j in np.flatnonzero(np.abs(truth[k_step]) > 1.0):
        rest = 1.0 - r[k_step + 1:k_step + 1 + n, j] / truth[k_step + 1:k_step + 1 + n, j]
        slope = np.polyfit(t, np.log(rest), 1)[0]
        assert -slope == pytest.approx(k_o, rel=0.05), f"joint {j + 1}"


@pytest.mark.parametrize("k_o", GAINS)
def test_residual_follows_the_first_order_filter_of_the_truth(stiff_run, k_o):
    log, _ = stiff_run
    r = log.estimates[momentum_prefix(k_o)][0]
    ideal = _first_order(log.truth_tau, k_o)
    scale = np.abs(log.truth_tau).max()
    assert np.abs(r - ideal).max() < 0.02 * scale


def test_configured_observer_uses_the_configured_gain():
    """The runner's 'momentum_observer' uses settings.momentum.k_o (per joint)."""
    k_o = np.array([20.0, 20.0, 50.0, 50.0, 20.0, 50.0, 20.0])
    settings = RunSettings(wrench_source="none", plant=make_config("plant", NOISE_FREE),
                           momentum=make_config("momentum", {"k_o": tuple(k_o)}),
                           momentum_sweep=())
    loop = ClosedLoop(settings, _step_wrench, Q_READY)
    log = loop.run(int(round((T_STEP + 0.1) / DT)))
    r = log.estimates["momentum_observer"][0]
    ideal = np.column_stack([_first_order(log.truth_tau[:, [j]], k_o[j])[:, 0]
                             for j in range(N_JOINTS)])
    assert np.abs(r - ideal).max() < 0.02 * np.abs(log.truth_tau).max()


@pytest.mark.parametrize("k_o", GAINS)
def test_observer_is_independent_of_the_motion(k_o):
    """Open loop (constant command, the robot falls and swings): the residual still filters
    tau_ext only, the velocity terms (C^T qd, friction) cancel."""
    model = RobotModel()
    plant = PandaPlant(make_config("plant", NOISE_FREE))
    plant.reset(Q_READY)
    observer = MomentumObserver(model, k_o, DT)
    unbalance = 2.0  # [Nm] per joint beyond gravity: the robot accelerates
    tau_cmd = model.gravity(Q_READY) + unbalance
    n, k_step = 150, 30
    r = np.zeros((n, N_JOINTS))
    truth = np.zeros((n, N_JOINTS))
    for k in range(n):
        q, qd, effort = plant.measure()
        p, beta = momentum_terms(model, q, qd)
        r[k] = observer.step(p, beta, effort)
        plant.step(tau_cmd, WRENCH if k >= k_step else np.zeros(6))
        truth[k] = plant.truth_tau_ext
    assert np.abs(plant.qd).max() > 1.0  # [rad/s] it did move
    # The unbalanced command is not mistaken for tau_ext (up to the O(dt) discretisation error
    # of the observer's rectangle rule while the robot accelerates).
    assert np.abs(r[:k_step + 1]).max() < 0.01 * unbalance
    assert np.abs(r - _first_order(truth, k_o)).max() < 0.02 * np.abs(truth).max()
