"""Observers on recorded data (`observe`) and calibration from a bag (`calibrate`)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from sensorless_impedance.analysis.report import analyze_bag
from sensorless_impedance.cli import main
from sensorless_impedance.core.calibration import load_calibration
from sensorless_impedance.core.conventions import JOINT_NAMES, Q_READY, Topics
from sensorless_impedance.core.operator import ScriptedOperator, load_scenario
from sensorless_impedance.core.reference import MultiSine
from sensorless_impedance.core.robot_model import RobotModel, friction_torque
from sensorless_impedance.core.runner import ClosedLoop
from sensorless_impedance.formats.bag import BagWriter, read_bag
from sensorless_impedance.formats.cdr import JointStateEncoder, MsgType
from sensorless_impedance.formats.recording import config_yaml_text, write_run_bag
from sensorless_impedance.studies.experiment import build_settings
from sensorless_impedance.studies.replay import observe_bag

N_STEPS = 1800


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 1.8 s push_hold run (the push starts at 1 s) and its bag."""
    sc = load_scenario("push_hold")
    settings = build_settings(scenario=sc)
    op = ScriptedOperator(sc)
    loop = ClosedLoop(settings, lambda t: op.wrench(t).copy(), np.array(sc.initial_configuration))
    log = loop.run(N_STEPS)
    bag = tmp_path_factory.mktemp("run") / "bag"
    write_run_bag(log, bag, config_yaml_text(settings))
    return log, bag


def _joint_states_only(log, path, with_effort=True):
    enc = JointStateEncoder(JOINT_NAMES)
    with BagWriter(path) as w:
        w.add_topic(Topics.JOINT_STATES, MsgType.JOINT_STATE)
        for k in range(log.n):
            t = int(log.stamp_ns[k])
            w.write(Topics.JOINT_STATES, enc.encode(t, log.q[k], log.qd[k],
                                                    log.effort[k] if with_effort else None), t)
    return path


@pytest.mark.parametrize("observer, prefix", [
    ("ekf_commanded_torque", "ekf_commanded_torque_observer"),
    ("momentum", "momentum_observer"),
    ("ekf", "ekf_observer"),
])
def test_replay_reproduces_the_online_estimates(run, tmp_path, observer, prefix):
    log, bag = run
    out = tmp_path / "observed"
    result = observe_bag(bag, observer, out)
    assert result["prefix"] == prefix and result["samples"] == N_STEPS
    back = read_bag(out)
    for topic in (Topics.JOINT_STATES, Topics.EFFORT_COMMAND, Topics.REFERENCE,
                  Topics.TRUTH_TORQUES, Topics.TRUTH_WRENCH, Topics.estimate_torques(prefix),
                  Topics.estimate_wrench(prefix)):
        assert back.counts[topic] == N_STEPS, topic
    assert not any(t.startswith("/momentum_observer_ko") for t in back.types)  # inputs only
    est = back.topics[Topics.estimate_torques(prefix)]
    assert np.array_equal(est.stamp_ns, log.stamp_ns)
    assert np.allclose(est.effort, log.estimates[prefix][0], atol=1e-9)
    metrics = analyze_bag(out)
    assert metrics["ground_truth"] and prefix in metrics["observers"]
    assert metrics["observers"][prefix]["mean_rmse"] < 0.5


def test_without_ground_truth_analyze_reports_statistics(run, tmp_path):
    log, _ = run
    bag = _joint_states_only(log, tmp_path / "js")
    out = tmp_path / "observed"
    assert main(["observe", str(bag), "--observer", "ekf_commanded_torque", "--out", str(out)]) == 0
    metrics = analyze_bag(out)
    assert metrics["ground_truth"] is False
    joints = metrics["observers"]["ekf_commanded_torque_observer"]["joints"]
    assert set(joints) == set(JOINT_NAMES)
    assert joints["panda_joint2"]["rms"] > 0.5  # the push is in the estimate
    assert any("no ground truth" in n for n in metrics["notes"])


def test_paper_ekf_needs_the_reference_and_effort_is_required(run, tmp_path, capsys):
    log, _ = run
    bag = _joint_states_only(log, tmp_path / "js")
    assert main(["observe", str(bag), "--observer", "ekf", "--out", str(tmp_path / "o")]) == 2
    assert "/impedance_controller/reference" in capsys.readouterr().err
    no_effort = _joint_states_only(log, tmp_path / "js2", with_effort=False)
    with pytest.raises(ValueError, match="effort is missing"):
        observe_bag(no_effort, "momentum", tmp_path / "o2")
    with pytest.raises(ValueError, match="observer"):
        observe_bag(no_effort, "kalman", tmp_path / "o3")


def test_calibrate_command_on_a_free_motion_bag(tmp_path, capsys):
    """A synthetic 16 s free-motion log of a robot with friction x1.5: `calibrate` writes a file
    the observers load, and the held-out error drops."""
    traj = MultiSine(tuple(Q_READY), (0.4, 0.35, 0.4, 0.4, 0.5, 0.4, 0.5), (0.13, 0.23, 0.37),
                     0.0, 16.0, 1.0)
    dt = 1e-3
    t = np.arange(0.0, 16.0, dt)
    q = np.array([traj(ti) for ti in t])
    qd = np.gradient(q, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    model = RobotModel()
    tau = np.array([pin.rnea(model.model, model.data, q[k], qd[k], qdd[k]) for k in range(len(t))])
    tau += 1.5 * friction_torque(qd) + np.array([0.0, 0.3, 0.0, -0.2, 0.0, 0.0, 0.0])
    effort = np.vstack([tau[:1], 0.5 * (tau[:-1] + tau[1:])])
    enc = JointStateEncoder(JOINT_NAMES)
    bag = tmp_path / "free"
    with BagWriter(bag) as w:
        w.add_topic(Topics.JOINT_STATES, MsgType.JOINT_STATE)
        for k in range(len(t)):
            stamp = int(round(t[k] * 1e9))
            w.write(Topics.JOINT_STATES, enc.encode(stamp, q[k], qd[k], effort[k]), stamp)
    out = tmp_path / "cal.yaml"
    assert main(["calibrate", str(bag), "--out", str(out), "--level", "friction"]) == 0
    text = capsys.readouterr().out
    assert "held-out prediction RMSE" in text
    cal = load_calibration(out)
    before, after = cal.fit["held_out_rmse_before"], cal.fit["held_out_rmse_after"]
    assert after[1] < 0.5 * before[1] and after[3] < 0.5 * before[3]
    assert cal.offset[1] == pytest.approx(0.3, abs=0.05)
