"""Reflexes of the ROS-free loop: a run whose plant diverges (a joint beyond its limits, MuJoCo's
"Nan, Inf or huge value in QACC", a non-finite command) stops with panda_sim's reason, the
sample and its time; the experiment then exits 3 and writes no metrics or figures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sensorless_impedance import cli
from sensorless_impedance.analysis.report import FIGURES
from sensorless_impedance.core.conventions import DT, Q_MAX, Q_MIN, Q_READY, QD_MAX, Topics
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.plant import PandaPlant
from sensorless_impedance.core.reflex import Reflex
from sensorless_impedance.core.runner import ClosedLoop, RunSettings
from sensorless_impedance.core.safety import JointLimitMonitor, plant_fault
from sensorless_impedance.formats.bag import REFLEX_RECORD, read_bag


def _joint7(kp: float, kd: float, ki: float) -> dict:
    c = make_config("controller")
    return {name: [float(v) for v in getattr(c, name)[:6]] + [value]
            for name, value in (("kp", kp), ("kd", kd), ("ki", ki))}


#: Joint 7's PID with an integral gain above kp kd (the continuous-time bound of its loop,
#: s^3 + kd s^2 + kp s + ki): unstable at ~50 rad/s (the controller node refuses these gains,
#: core configs take them); joint 7 passes its velocity limit in ~0.4 s.
UNSTABLE_GAINS = _joint7(kp=1000.0, kd=20.0, ki=1e5)


def _settings(gains=None) -> RunSettings:
    controller = make_config("controller", gains or {})
    return RunSettings(controller=controller, momentum_sweep=())


def _zero(t):
    return np.zeros(6)


def test_plant_fault_names_mujoco_divergence_not_the_state_it_reset_to():
    """A 1e12 N push: MuJoCo warns mjWARN_BADQACC and resets the state to q = 0, where joint 4
    is past its limit; plant_fault reports the divergence, not that limit. A normal step and a
    non-finite velocity are the controls."""
    plant = PandaPlant(make_config("plant"))
    plant.reset(Q_READY)
    limits = JointLimitMonitor()
    plant.step(plant.brake_torque(Q_READY), np.zeros(6))
    assert plant_fault(plant, limits) is None
    plant.step(plant.brake_torque(Q_READY), np.array([0.0, 0.0, 1e12, 0.0, 0.0, 0.0]))
    fault = plant_fault(plant, limits)
    assert fault.startswith("simulation_unstable: MuJoCo mjWARN_BADQACC: Nan, Inf or huge value "
                            "in QACC at DOF "), fault
    assert "MuJoCo reset the state" in fault
    # What the joint limit check alone says of the reset state: the misleading reason.
    assert limits.check(plant.q, plant.qd).startswith("joint_position_limits_violation: joint 4")
    assert plant_fault(plant, limits).startswith("joint_position_limits_violation")  # reported once
    plant.reset(Q_READY)
    plant.step(plant.brake_torque(Q_READY), np.zeros(6))
    assert plant_fault(plant, limits) is None
    plant.data.qvel[2] = np.nan
    assert plant_fault(plant, limits).startswith("simulation_unstable: state not finite")


def test_unstable_gain_stops_the_runner_with_the_reason_sample_and_time():
    blocks = []
    loop = ClosedLoop(_settings(UNSTABLE_GAINS), _zero, Q_READY)
    with pytest.raises(Reflex) as caught:
        loop.run(1000, on_block=lambda rows: blocks.append(rows.q.copy()), block=16)
    reflex = caught.value
    assert reflex.reason.startswith("joint_velocity_violation: joint 7 at ")
    assert f"(limit {QD_MAX[6]:g} rad/s)" in reflex.reason
    log = reflex.log
    assert 0 < log.n < 1000 and reflex.sample == log.n + 1  # the state after the last logged one
    assert reflex.t == pytest.approx(reflex.sample * DT)
    assert str(reflex) == f"{reflex.reason} at t = {reflex.t:.3f} s (sample {reflex.sample})"
    # Every sample before it was handed on (and is within the limits); none after.
    np.testing.assert_array_equal(np.vstack(blocks), log.q)
    assert np.all((log.q_true >= Q_MIN) & (log.q_true <= Q_MAX))
    assert Reflex.from_record(reflex.record()).args == reflex.args


def test_the_paper_gains_run_the_same_samples_without_a_reflex():
    """Negative control of the test above: the same loop with the default gains."""
    log = ClosedLoop(_settings(), _zero, Q_READY).run(1000)
    assert log.n == 1000
    assert np.abs(log.qd).max() < 0.1  # [rad/s]: a still hold


def test_mujoco_divergence_stops_the_runner_at_the_period_it_happened():
    def wrench(t):  # an absurd push from sample 10 on
        return np.array([0.0, 0.0, 1e12 if t >= 10 * DT else 0.0, 0.0, 0.0, 0.0])

    with pytest.raises(Reflex) as caught:
        ClosedLoop(_settings(), wrench, Q_READY).run(100)
    assert caught.value.reason.startswith("simulation_unstable: MuJoCo mjWARN_BADQACC")
    assert caught.value.sample == 11 and caught.value.log.n == 10


def test_non_finite_command_stops_the_runner_before_the_plant_applies_it():
    loop = ClosedLoop(_settings(), _zero, Q_READY)
    step = loop.controller.step

    def controller_step(q, qd, h):
        tau = step(q, qd, h)
        return np.full(7, np.nan) if loop.k == 5 else tau

    loop.controller.step = controller_step
    with pytest.raises(Reflex) as caught:
        loop.run(20)
    assert caught.value.reason.startswith("command of the controller not finite: [nan")
    assert (caught.value.sample, caught.value.log.n, loop.plant.step_count) == (5, 5, 5)


@pytest.fixture
def unstable_params(tmp_path):
    path = tmp_path / "unstable.yaml"
    path.write_text("impedance_controller:\n  ros__parameters:\n" + "".join(
        f"    {name}: {value}\n" for name, value in UNSTABLE_GAINS.items()))
    return path


def test_cli_diverged_experiment_exits_3_with_the_reason_and_writes_no_metrics(
        tmp_path, unstable_params, capsys):
    out = tmp_path / "results"
    out.mkdir()
    stale = ["metrics.json", FIGURES[0]]  # of an earlier run in the same folder
    for name in stale:
        (out / name).write_text("earlier run")
    code = cli.main(["experiment", "--scenario", "push_hold", "--duration", "1.0",
                     "--params-file", str(unstable_params), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == cli.EXIT_REFLEX == 3
    assert "experiment: reflex: joint_velocity_violation: joint 7 at " in err
    assert " rad/s (limit 2.61 rad/s) at t = 0." in err and "no metrics or figures" in err
    assert not (out / "metrics.json").exists()
    assert not any((out / name).exists() for name in FIGURES)
    record = json.loads((out / "reflex.json").read_text())
    assert record["valid"] is False
    assert record["reflex"]["reason"].startswith("joint_velocity_violation: joint 7")
    # The bag: the samples before the reflex, marked; analyze refuses it.
    bag = read_bag(out / "bag")
    assert bag.metadata[REFLEX_RECORD]["reason"] == record["reflex"]["reason"]
    assert len(bag.topics[Topics.JOINT_STATES].stamp_ns) == record["run"]["samples"] > 0
    code = cli.main(["analyze", str(out / "bag"), "--out", str(tmp_path / "analysis")])
    assert code == 3 and "bag of a run stopped by a reflex" in capsys.readouterr().err
    assert not (tmp_path / "analysis" / "metrics.json").exists()
