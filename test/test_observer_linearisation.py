"""Each observer's linearisation (core.observer_linearisation), found through the registry, against
the observer's own nonlinear filter at rest, and the loop of core.stability built from it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from sensorless_impedance.core.conventions import DT, OBSERVER_PREFIX, Q_READY, Topics
from sensorless_impedance.core.ekf import PaperEKF
from sensorless_impedance.core.ekf_commanded import CommandedTorqueEKF
from sensorless_impedance.core.momentum_observer import MomentumObserver, momentum_terms
from sensorless_impedance.core.observer_linearisation import LoopSignals
from sensorless_impedance.core.observers import OBSERVERS as REGISTRY
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.stability import (
    NO_OBSERVER,
    OBSERVERS,
    LoopGains,
    LoopModel,
    observer_for_wrench_topic,
)

N = 7
Q0 = np.array([0.65, -0.606, 1.209, -1.067, -1.406, 2.873, 0.788])


@pytest.fixture(scope="module")
def model():
    return RobotModel(armature=make_config("controller").armature)


def _linearisation(name, model):
    entry = REGISTRY[name]
    return entry.linearisation(make_config(entry.group), make_config("controller"), model, DT)


def _input_jacobian(f, u0, eps=1e-6):
    """Central differences of f (nx,) in u (nu,) at u0: (nx, nu)."""
    cols = []
    for j in range(u0.size):
        du = np.zeros_like(u0)
        du[j] = eps
        cols.append((f(u0 + du) - f(u0 - du)) / (2 * eps))
    return np.stack(cols, axis=1)


def test_the_ekf_linearisations_input_blocks_are_the_filters_own_derivative_at_rest(model):
    """The input matrices the EKF linearisations write by hand (the paper EKF's reference, the
    commanded-torque EKF's effort) equal the derivative of the filter's nonlinear transition in
    its input at rest; F is the filter's own Jacobian there."""
    c = make_config("controller")
    Binv = np.linalg.inv(model.mass_matrix(Q0))

    paper = PaperEKF(model, make_config("ekf"), (c.kp, c.kd, c.ki), DT)
    paper.reset(np.zeros(N), Q0)
    x0 = paper.x.copy()
    u0 = np.concatenate([np.zeros(N), Q0, x0[2 * N:3 * N]])
    F, Bu, _ = _linearisation("ekf", model).terms(Q0, Binv)
    d = _input_jacobian(lambda u: paper.transition(x0, u, with_jacobian=False)[0], u0)
    np.testing.assert_allclose(Bu, d, rtol=0, atol=1e-7 * np.abs(d).max())
    np.testing.assert_allclose(F, paper.transition(x0, u0)[1], rtol=0, atol=1e-12)

    commanded = CommandedTorqueEKF(model, make_config("ekf_commanded"), DT)
    commanded.reset(np.zeros(N), Q0)
    x0 = commanded.x.copy()
    F, Bu, _ = _linearisation("ekf_commanded_torque", model).terms(Q0, Binv)
    d = _input_jacobian(lambda u: commanded.transition(x0, u, with_jacobian=False)[0],
                        model.gravity(Q0))
    np.testing.assert_allclose(Bu, d, rtol=0, atol=1e-7 * np.abs(d).max())
    # Negative control: the paper EKF's input block is not the commanded one's shape or value.
    assert Bu.shape != _linearisation("ekf", model).terms(Q0, Binv)[1].shape


def test_the_momentum_linearisation_is_the_observers_step_linearised_at_rest(model):
    """One step of the momentum observer from rest at Q0 with a small perturbation of its state
    (integral, beta, r) and of the sample (qd, q, effort) moves its state as the linearisation's
    rows say, to second order in the perturbation."""
    lin = _linearisation("momentum", model)
    k_o = np.asarray(make_config("momentum").k_o, dtype=float)
    # Columns of the perturbation d (42,): qd, q, effort, integral, beta, r (7 each).
    eye = np.eye(6 * N)
    rows = [eye[i * N:(i + 1) * N] for i in range(6)]
    Gq = pin.computeGeneralizedGravityDerivatives(model.model, model.data, Q0).copy()
    B = model.mass_matrix(Q0)
    zeros = np.zeros((N, 6 * N))
    signals = LoopSignals(q0=Q0, qd=rows[0], q=rows[1], effort=rows[2], qd_d=zeros, q_d=zeros,
                          iq_d=zeros, B=B, Binv=np.linalg.inv(B), Gq=Gq,
                          fslope=model.friction_jacobian_diag(np.zeros(N)))
    x = {"momentum_integral": rows[3], "momentum_beta": rows[4], "momentum_r": rows[5]}
    step = lin.step(x, signals)
    M = np.vstack([step["momentum_integral"], step["momentum_beta"], step["momentum_r"]])
    g0 = model.gravity(Q0)

    def nonlinear(d):
        """The observer's state after one step from rest (p = 0, beta = -g(q0), r = 0) moved by
        d; its integral is p_0 + integral (only that sum enters r)."""
        mo = MomentumObserver(model, k_o, DT)
        mo.r[:] = d[5 * N:]
        mo.restart(d[3 * N:4 * N] + d[5 * N:] / k_o, -g0 + d[4 * N:5 * N])  # integral -r/k_o
        p, beta = momentum_terms(model, Q0 + d[N:2 * N], d[:N])
        mo.step(p, beta, g0 + d[2 * N:3 * N])
        return np.concatenate([mo.p0 + mo.integral, beta + g0, mo.r])

    d = 1e-5 * np.random.default_rng(0).standard_normal(6 * N)
    fd = (nonlinear(d) - nonlinear(-d)) / 2
    np.testing.assert_allclose(M @ d, fd, rtol=0, atol=1e-6 * np.abs(fd).max())
    # Negative control: without the friction slope in beta the rows miss the observer's step.
    wrong = lin.step(x, dataclasses.replace(signals, fslope=np.zeros(N)))
    M_wrong = np.vstack([wrong["momentum_integral"], wrong["momentum_beta"],
                         wrong["momentum_r"]])
    assert np.abs(M_wrong @ d - fd).max() > 1e-3 * np.abs(fd).max()


@pytest.mark.parametrize("name", OBSERVERS)
def test_the_loop_closed_by_each_observer_holds_its_states_and_yields_to_its_estimate(
        name, model):
    loop = LoopModel(LoopGains(observer=name), model).build(Q_READY, lag=1)
    observer_labels = loop.names[loop.names.index("command_2_old[7]") + 1:]
    rate = [i for i, s in enumerate(loop.names) if s.startswith("impedance_rate[")]
    if name == NO_OBSERVER:
        assert observer_labels == []
        return
    lin = _linearisation(name, model)
    assert observer_labels == [f"{block}[{label}]" for block, size, labels in lin.states()
                               for label in labels]
    for p in lin.sensitivity:  # what limiting_gain scales is a parameter of the observer's group
        assert hasattr(make_config(REGISTRY[name].group), p)
    # The impedance yields to the estimate: its rate depends on the tau_ext states, and on no
    # other observer state.
    tau = [loop.names.index(s) for s in observer_labels
           if s.startswith(("ekf[tau", "ekf_commanded[tau", "momentum_r["))]
    others = [loop.names.index(s) for s in observer_labels if loop.names.index(s) not in tau]
    assert len(tau) == N
    assert np.abs(loop.A[np.ix_(rate, tau)]).max() > 0.0
    assert np.abs(loop.A[np.ix_(rate, others)]).max() == 0.0


def test_an_unknown_observer_is_refused_naming_every_choice():
    with pytest.raises(ValueError) as info:
        LoopGains(observer="kalman")
    assert "'kalman'" in str(info.value)
    assert all(f"'{name}'" in str(info.value) for name in OBSERVERS)
    assert OBSERVERS == (*REGISTRY, NO_OBSERVER)


def test_each_observers_wrench_topic_names_that_observer():
    for name, prefix in OBSERVER_PREFIX.items():
        assert observer_for_wrench_topic(Topics.estimate_wrench(prefix)) == name
    assert observer_for_wrench_topic("") == NO_OBSERVER
    assert observer_for_wrench_topic("/someone_else/external_wrench_in_base_frame") == "ekf"
