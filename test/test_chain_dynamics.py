"""The compiled revolute-chain dynamics (kernels.chain_dynamics) behind
RobotModel.inverse_mass_times: Pinocchio's ABA derivatives on the gravity-free model at rest,
the finite differences of its own a(q), and the model's parameters as they are now."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from sensorless_impedance.core import kernels
from sensorless_impedance.core.calibration import (
    Calibration,
    LinkInertial,
    Payload,
    nominal_calibration,
)
from sensorless_impedance.core.robot_model import RobotModel, chain_parameters

#: Bound on max |kernel - Pinocchio| / max |Pinocchio| of a, B^-1 and da/dq. Both are double
#: precision evaluations of the same quantities by different algorithms (CRBA + Cholesky here,
#: ABA there): their difference is rounding, about cond(B) (at most ~1e3 within the joint
#: limits) times 2e-16. A wrong term (an armature, a link's inertia, a sign of the derivative)
#: is orders of magnitude above it.
REL_TOL = 1e-10
N_CONFIGURATIONS = 50


def _calibrated() -> RobotModel:
    """A calibrated model: every link's mass, centre of mass and inertia changed, a payload,
    an armature per joint."""
    rng = np.random.default_rng(7)
    nominal = RobotModel().model
    links = []
    for j in range(1, 8):
        inertia = nominal.inertias[j]
        M = inertia.inertia * rng.uniform(0.8, 1.2)
        links.append(LinkInertial(inertia.mass * rng.uniform(0.8, 1.2),
                                  tuple(inertia.lever + rng.uniform(-0.01, 0.01, 3)),
                                  (M[0, 0], M[0, 1], M[1, 1], M[0, 2], M[1, 2], M[2, 2])))
    base = nominal_calibration(1.0)
    cal = Calibration(base.friction, base.offset, np.linspace(0.02, 0.2, 7),
                      Payload(0.7, (0.01, 0.0, 0.06)), tuple(links))
    return RobotModel(calibration=cal)


MODELS = {
    "nominal": RobotModel,
    "armature": lambda: RobotModel(armature=np.array([0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05])),
    "calibrated": _calibrated,
}


def _pinocchio(model: pin.Model, q: np.ndarray, y: np.ndarray):
    """(a, Binv, da_dq) of Pinocchio's ABA derivatives on a gravity-free copy of ``model``."""
    nograv = model.copy()
    nograv.gravity = pin.Motion.Zero()
    data = nograv.createData()
    da_dq, _, Minv = pin.computeABADerivatives(nograv, data, q, np.zeros(nograv.nv), y)
    return data.ddq.copy(), Minv.copy(), da_dq.copy()


def _relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def _samples(model: RobotModel, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(N_CONFIGURATIONS):
        yield rng.uniform(model.q_min, model.q_max), rng.normal(scale=20.0, size=7)


@pytest.mark.parametrize("which", MODELS)
def test_the_chain_kernel_is_pinocchios_aba_derivatives(which):
    model = MODELS[which]()
    assert model.chain is not None, "the Panda is a chain of revolute joints"
    worst = np.zeros(3)
    for q, y in _samples(model, 1):
        got = [v.copy() for v in model.inverse_mass_times(q, y)]
        ref = _pinocchio(model.model, q, y)
        worst = np.maximum(worst, [_relative_error(g, r) for g, r in zip(got, ref, strict=True)])
        assert np.array_equal(got[1], got[1].T)
        assert np.allclose(got[1] @ model.mass_matrix(q), np.eye(7), atol=1e-9)
    assert worst.max() < REL_TOL, dict(zip(("a", "Binv", "da_dq"), worst, strict=True))


def test_the_kernels_da_dq_is_the_central_difference_of_its_a():
    model = MODELS["calibrated"]()
    step = 1e-6  # [rad]
    for q, y in list(_samples(model, 2))[:10]:
        _, _, da_dq = (v.copy() for v in model.inverse_mass_times(q, y))
        fd = np.empty((7, 7))
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = step
            a_plus = model.inverse_mass_times(q + dq, y)[0].copy()
            a_minus = model.inverse_mass_times(q - dq, y)[0].copy()
            fd[:, j] = (a_plus - a_minus) / (2.0 * step)
        assert _relative_error(da_dq, fd) < 1e-6


def _heavier_link(model: RobotModel, joint: int, factor: float) -> None:
    inertia = model.model.inertias[joint]
    model.model.inertias[joint] = pin.Inertia(factor * inertia.mass, inertia.lever,
                                              factor * inertia.inertia)


def test_a_mutated_model_gives_the_mutated_dynamics_after_refresh_dynamics():
    model, nominal = RobotModel(), RobotModel()
    q, y = next(_samples(model, 3))
    before = [v.copy() for v in nominal.inverse_mass_times(q, y)]
    _heavier_link(model, 4, 1.5)
    mutated = _pinocchio(model.model, q, y)
    # The negative control: a link 50 % heavier is a different B(q)...
    for m, b in zip(mutated, before, strict=True):
        assert _relative_error(b, m) > 1e-3
    # ...which the extracted parameters do not know until they are taken up again,
    stale = [v.copy() for v in model.inverse_mass_times(q, y)]
    for s, b in zip(stale, before, strict=True):
        assert _relative_error(s, b) < REL_TOL
    # and do after refresh_dynamics.
    model.refresh_dynamics()
    after = [v.copy() for v in model.inverse_mass_times(q, y)]
    for a, m in zip(after, mutated, strict=True):
        assert _relative_error(a, m) < REL_TOL
    assert np.allclose(np.linalg.inv(model.mass_matrix(q)), after[1], rtol=1e-9, atol=0.0)


def _random_chain(axes) -> pin.Model:
    """A serial chain of revolute joints (Pinocchio joint models ``axes``) with random
    placements and physical random link inertias."""
    rng = np.random.default_rng(11)
    model = pin.Model()
    parent = 0
    for k, joint in enumerate(axes):
        placement = pin.SE3(pin.exp3(rng.normal(size=3)), rng.uniform(-0.3, 0.3, 3))
        parent = model.addJoint(parent, joint, placement, f"j{k}")
        A = rng.normal(size=(3, 3))
        model.appendBodyToJoint(parent, pin.Inertia(rng.uniform(0.5, 3.0),
                                                    rng.uniform(-0.1, 0.1, 3),
                                                    0.05 * (A @ A.T) + 0.01 * np.eye(3)),
                                pin.SE3.Identity())
    model.armature = rng.uniform(0.0, 0.2, model.nv)
    return model


def test_the_kernel_follows_any_chain_of_joints_about_a_frame_axis():
    model = _random_chain([pin.JointModelRX(), pin.JointModelRY(), pin.JointModelRZ(),
                           pin.JointModelRY(), pin.JointModelRX()])
    chain = chain_parameters(model)
    assert chain is not None
    rng = np.random.default_rng(5)
    a, Binv, da_dq = np.empty(5), np.empty((5, 5)), np.empty((5, 5))
    for _ in range(N_CONFIGURATIONS):
        q, y = rng.uniform(-np.pi, np.pi, 5), rng.normal(size=5)
        assert kernels.chain_dynamics(q, y, chain, a, Binv, da_dq)
        for g, r in zip((a, Binv, da_dq), _pinocchio(model, q, y), strict=True):
            assert _relative_error(g, r) < REL_TOL


def test_other_joint_types_and_trees_are_left_to_pinocchio():
    assert chain_parameters(_random_chain([pin.JointModelRZ(), pin.JointModelPZ()])) is None
    assert chain_parameters(_random_chain([pin.JointModelFreeFlyer(),
                                           pin.JointModelRZ()])) is None
    assert chain_parameters(_random_chain([pin.JointModelRevoluteUnaligned(
        np.array([0.6, 0.8, 0.0]))])) is None
    tree = _random_chain([pin.JointModelRZ()])
    tree.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "branch")  # two joints on the base
    assert chain_parameters(tree) is None
    assert chain_parameters(_random_chain([pin.JointModelRZ(), pin.JointModelRX()])) is not None


def test_a_non_finite_q_is_refused_and_left_to_pinocchio():
    model = RobotModel()
    q = np.array(model.q_min + model.q_max) / 2.0
    q[2] = np.nan
    a, Binv, da_dq = np.empty(7), np.empty((7, 7)), np.empty((7, 7))
    assert not kernels.chain_dynamics(q, np.ones(7), model.chain, a, Binv, da_dq)
    got = model.inverse_mass_times(q, np.ones(7))
    ref = _pinocchio(model.model, q, np.ones(7))
    for g, r in zip(got, ref, strict=True):
        assert np.array_equal(g, r, equal_nan=True)


def test_the_paper_ekf_on_the_compiled_dynamics_is_the_one_on_pinocchio():
    """The filter's one-call step (kernels.paper_ekf_chain_step) against the same filter whose
    model is left to Pinocchio (no chain parameters), over a pushed closed-loop run."""
    from sensorless_impedance.core.conventions import DT, Q_READY
    from sensorless_impedance.core.ekf import PaperEKF
    from sensorless_impedance.core.params import make_config

    c = make_config("controller")
    gains = (c.kp, c.kd, c.ki)
    compiled = PaperEKF(RobotModel(armature=c.armature), make_config("ekf"), gains, DT)
    reference = RobotModel(armature=c.armature)
    reference.chain = None
    on_pinocchio = PaperEKF(reference, make_config("ekf"), gains, DT)
    rng = np.random.default_rng(4)
    t = np.arange(400) * DT
    q = Q_READY + 0.1 * np.sin(2.0 * np.pi * np.outer(t, np.linspace(0.5, 1.5, 7)))
    qd = np.gradient(q, DT, axis=0) + rng.normal(scale=1e-3, size=q.shape)
    u = np.concatenate([qd + 0.02, q + 0.01, np.cumsum(q, axis=0) * DT], axis=1)
    a = np.array([compiled.step(qd[k], q[k], u[k - 1]).copy() for k in range(len(t))])
    b = np.array([on_pinocchio.step(qd[k], q[k], u[k - 1]).copy() for k in range(len(t))])
    assert np.abs(a).max() > 1.0  # the offset reference is a torque the filter sees
    assert np.abs(a - b).max() < 1e-9
    assert np.abs(compiled.P - on_pinocchio.P).max() < 1e-9 * np.abs(on_pinocchio.P).max()
    # Negative control: the filter whose link is heavier is not within the bound.
    _heavier_link(reference, 4, 1.5)
    reference.refresh_dynamics()
    reference.chain = None
    heavy = PaperEKF(reference, make_config("ekf"), gains, DT)
    c_ = np.array([heavy.step(qd[k], q[k], u[k - 1]).copy() for k in range(len(t))])
    assert np.abs(a - c_).max() > 1e-3


# --- in motion, under gravity: the commanded-torque EKF's dynamics and the momentum terms ------
def _moving(model: RobotModel, seed: int):
    """Configurations within the limits, velocities up to the Panda's 2.6 rad/s and torques."""
    rng = np.random.default_rng(seed)
    for _ in range(N_CONFIGURATIONS):
        yield (rng.uniform(model.q_min, model.q_max), rng.uniform(-2.6, 2.6, 7),
               rng.normal(scale=20.0, size=7))


def _aba(model: RobotModel, q, qd, tau):
    """(a, Binv, da_dq, da_dv) of the chain kernel (new arrays); asserts it accepted q."""
    out = np.empty(7), np.empty((7, 7)), np.empty((7, 7)), np.empty((7, 7))
    assert kernels.chain_aba_derivatives(q, qd, tau, model.chain, model.gravity_vector, *out)
    return out


@pytest.mark.parametrize("which", MODELS)
def test_the_moving_chain_kernel_is_pinocchios_aba_derivatives(which):
    model = MODELS[which]()
    data = model.model.createData()
    worst = np.zeros(4)
    for q, qd, tau in _moving(model, 6):
        da_dq, da_dv, Minv = pin.computeABADerivatives(model.model, data, q, qd, tau)
        Minv = np.triu(Minv) + np.triu(Minv, 1).T  # Pinocchio fills the upper triangle
        ref = (data.ddq, Minv, da_dq, da_dv)
        got = _aba(model, q, qd, tau)
        worst = np.maximum(worst, [_relative_error(g, r) for g, r in zip(got, ref, strict=True)])
    assert worst.max() < REL_TOL, dict(zip(("a", "Binv", "da_dq", "da_dv"), worst, strict=True))


def test_the_moving_kernels_derivatives_are_the_central_differences_of_its_a():
    model = MODELS["calibrated"]()
    step = 1e-6  # [rad], [rad/s]
    for q, qd, tau in list(_moving(model, 7))[:10]:
        _, _, da_dq, da_dv = _aba(model, q, qd, tau)
        for analytic, of_q in ((da_dq, True), (da_dv, False)):
            fd = np.empty((7, 7))
            for j in range(7):
                d = np.zeros(7)
                d[j] = step
                plus = _aba(model, q + d, qd, tau) if of_q else _aba(model, q, qd + d, tau)
                minus = _aba(model, q - d, qd, tau) if of_q else _aba(model, q, qd - d, tau)
                fd[:, j] = (plus[0] - minus[0]) / (2.0 * step)
            assert _relative_error(analytic, fd) < 1e-6


def test_at_rest_without_gravity_the_moving_kernel_is_the_resting_one():
    model = MODELS["armature"]()
    resting = [np.empty(7), np.empty((7, 7)), np.empty((7, 7))]
    moving = [np.empty(7), np.empty((7, 7)), np.empty((7, 7)), np.empty((7, 7))]
    for q, _, tau in list(_moving(model, 8))[:10]:
        assert kernels.chain_dynamics(q, tau, model.chain, *resting)
        assert kernels.chain_aba_derivatives(q, np.zeros(7), tau, model.chain, np.zeros(3),
                                             *moving)
        for r, m in zip(resting, moving[:3], strict=True):
            assert _relative_error(m, r) < REL_TOL
        # ...and gravity is what makes them differ (the kernel reads the vector it is given).
        assert kernels.chain_aba_derivatives(q, np.zeros(7), tau, model.chain,
                                             model.gravity_vector, *moving)
        assert _relative_error(moving[0], resting[0]) > 1e-3


def test_a_non_finite_state_is_refused_by_the_moving_kernel():
    model = RobotModel()
    q = (model.q_min + model.q_max) / 2.0
    q[4] = np.inf
    out = np.empty(7), np.empty((7, 7)), np.empty((7, 7)), np.empty((7, 7))
    assert not kernels.chain_aba_derivatives(q, np.zeros(7), np.ones(7), model.chain,
                                             model.gravity_vector, *out)


@pytest.mark.parametrize("which", MODELS)
def test_the_momentum_kernel_is_pinocchios_b_qd_and_c_transpose_qd_minus_g(which):
    model = MODELS[which]()
    p, beta = np.empty(7), np.empty(7)
    worst = np.zeros(2)
    for q, qd, _ in _moving(model, 9):
        kernels.chain_momentum(q, qd, model.chain, model.gravity_vector, p, beta)
        ref_p = model.mass_matrix(q) @ qd
        ref_beta = model.coriolis_matrix(q, qd).T @ qd - model.gravity(q)
        worst = np.maximum(worst, [_relative_error(p, ref_p), _relative_error(beta, ref_beta)])
    assert worst.max() < REL_TOL, dict(zip(("p", "beta"), worst, strict=True))


def test_the_momentum_kernels_terms_are_the_rate_of_the_momentum():
    """dp/dt = tau + C^T qd - g along the motion under tau (B qdd + C qd + g = tau): the
    momentum observer's equation, checked by differentiating the kernel's own p along a
    trajectory of the moving kernel's accelerations (no C from anywhere else)."""
    model = MODELS["calibrated"]()
    h = 1e-6  # [s]
    p_plus, p_minus, p0, beta = (np.empty(7) for _ in range(4))
    for q, qd, tau in list(_moving(model, 10))[:10]:
        a = _aba(model, q, qd, tau)[0]
        kernels.chain_momentum(q, qd, model.chain, model.gravity_vector, p0, beta)
        kernels.chain_momentum(q + h * qd, qd + h * a, model.chain, model.gravity_vector,
                               p_plus, np.empty(7))
        kernels.chain_momentum(q - h * qd, qd - h * a, model.chain, model.gravity_vector,
                               p_minus, np.empty(7))
        rate = (p_plus - p_minus) / (2.0 * h)
        assert _relative_error(tau + beta, rate) < 1e-6


def test_momentum_terms_on_the_kernel_are_those_on_pinocchio():
    from sensorless_impedance.core.momentum_observer import momentum_terms

    for which in ("nominal", "calibrated"):  # the Gaz friction, and a calibration's
        model = MODELS[which]()
        reference = MODELS[which]()
        reference.chain = None
        for q, qd, _ in list(_moving(model, 11))[:10]:
            for got, ref in zip(momentum_terms(model, q, qd), momentum_terms(reference, q, qd),
                                strict=True):
                assert _relative_error(got, ref) < REL_TOL


@pytest.mark.parametrize("which", ("armature", "calibrated"))
def test_the_commanded_ekf_on_the_compiled_dynamics_is_the_one_on_pinocchio(which):
    """The commanded-torque EKF's one-call step (kernels.commanded_ekf_chain_step, with the
    nominal friction compiled in or a calibration's computed first) against the same filter
    whose model is left to Pinocchio, over a moving run with a torque the filter must see."""
    from sensorless_impedance.core.conventions import DT, Q_READY
    from sensorless_impedance.core.ekf_commanded import CommandedTorqueEKF
    from sensorless_impedance.core.params import make_config

    config = make_config("ekf_commanded")
    model = MODELS[which]()
    compiled = CommandedTorqueEKF(model, config, DT)
    reference = MODELS[which]()
    reference.chain = None
    on_pinocchio = CommandedTorqueEKF(reference, config, DT)
    rng = np.random.default_rng(12)
    t = np.arange(400) * DT
    q = Q_READY + 0.2 * np.sin(2.0 * np.pi * np.outer(t, np.linspace(0.5, 1.5, 7)))
    qd = np.gradient(q, DT, axis=0) + rng.normal(scale=1e-3, size=q.shape)
    u = np.array([model.gravity(qk) + 2.0 for qk in q])  # 2 Nm more than gravity on each joint
    a = np.array([compiled.step(qd[k], q[k], u[k]).copy() for k in range(len(t))])
    b = np.array([on_pinocchio.step(qd[k], q[k], u[k]).copy() for k in range(len(t))])
    assert np.abs(a).max() > 1.0
    assert np.abs(a - b).max() < 1e-9
    assert np.abs(compiled.P - on_pinocchio.P).max() < 1e-9 * np.abs(on_pinocchio.P).max()
    # Negative control: the filter whose link is heavier is not within the bound.
    _heavier_link(reference, 4, 1.5)
    reference.refresh_dynamics()
    reference.chain = None
    heavy = CommandedTorqueEKF(reference, config, DT)
    c_ = np.array([heavy.step(qd[k], q[k], u[k]).copy() for k in range(len(t))])
    assert np.abs(a - c_).max() > 1e-3
