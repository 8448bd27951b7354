"""The simulated robot's per-sample logic alone (no ROS): lockstep waits for every input of a
sample, the realtime deadline raises the communication reflex, a reflex brakes until recovery,
refused commands and applied wrenches keep what was in force."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.sim_loop import SimLoop

CONFIG = make_config("plant", {"gravity_compensation": True})


def _loop(mode: str, **kwargs) -> SimLoop:
    loop = SimLoop.for_scenario(None, CONFIG, mode, **kwargs)
    loop.started = True
    return loop


def test_lockstep_steps_once_the_command_and_every_estimate_are_in():
    loop = _loop("lockstep", duration=0.003, observers=("ekf_observer", "momentum_observer"))
    loop.measured()
    hold = loop.plant.tau_applied.copy()
    assert not loop.command_lockstep(hold)
    assert not loop.command_lockstep(hold)  # a second command for the same sample: ignored
    assert loop.faults.counts["unexpected_command"] == 1
    assert not loop.estimate("ekf_observer", loop.stamp_ns)
    assert not loop.estimate("momentum_observer", loop.stamp_ns + 1)  # another sample's
    assert loop.estimate("momentum_observer", loop.stamp_ns)
    loop.advance(loop.lockstep_torque())
    assert loop.k == 1 and not loop.ready() and not loop.done
    for _ in range(2):
        loop.measured()
        loop.command_lockstep(hold)
        loop.estimate("ekf_observer", loop.stamp_ns)
        loop.estimate("momentum_observer", loop.stamp_ns)
        loop.advance(loop.lockstep_torque())
    assert loop.done and loop.k == 3


def test_a_refused_command_holds_the_torque_applied():
    loop = _loop("lockstep")
    applied = loop.plant.tau_applied
    assert loop.check_command(np.full(7, np.nan), None) is applied
    assert loop.check_command(None, "malformed message: 3 bytes") is applied
    assert loop.rejected_commands == 2 and loop.last_command_fault.startswith("malformed")
    tau = np.ones(7)
    assert loop.check_command(tau, None) is tau and loop.rejected_commands == 2


def test_missed_cycles_raise_the_communication_reflex_which_brakes_until_recovery():
    loop = _loop("realtime", max_missed_cycles=3)
    for _ in range(5):  # no command yet: the deadline is not armed
        loop.advance(loop.tick())
    assert loop.reflex is None and loop.missing_commands == 5
    push = np.full(7, 5.0)  # [Nm]
    assert loop.command_realtime(push)
    np.testing.assert_array_equal(loop.tick(), push)
    for _ in range(2):
        loop.advance(loop.tick())
    assert loop.reflex is None and loop.consecutive_missed == 2
    loop.tick()
    assert loop.reflex.startswith("communication_constraints_violation: 3 consecutive cycles")
    assert loop.reflexes.counts["reflex"] == 1
    q_hold = loop.plant.q.copy()
    for _ in range(300):  # braking: commands are ignored
        assert not loop.command_realtime(push)
        loop.advance(loop.tick())
    assert loop.ignored_commands == 300
    assert np.abs(loop.plant.q - q_hold).max() < 0.01
    assert loop.recover() == "recovered from communication_constraints_violation"
    assert loop.reflex is None and loop.recover() == "no error to recover from"
    assert loop.command_realtime(push)
    loop.tick()
    assert loop.success_rate() == pytest.approx(1 / 100)  # the last 100 cycles: 1 fresh


def test_an_applied_wrench_beyond_a_bound_or_in_another_frame_is_refused():
    loop = _loop("lockstep")
    ok, text = loop.apply_wrench(np.array([0.0, 0.0, -10.0, 0, 0, 0]), "", 300.0, 30.0, 0.0)
    assert ok and loop.applied_from == 0.0 and "from t = 0.000 s" in text
    ok, text = loop.apply_wrench(np.array([0.0, 0.0, -301.0, 0, 0, 0]), "", 300.0, 30.0, 0.0)
    assert not ok and "above max_applied_force 300 N" in text
    ok, text = loop.apply_wrench(np.zeros(6), "panda_hand", 300.0, 30.0, 0.0)
    assert not ok and "frame 'panda_hand' is not 'panda_link0'" in text
    assert loop.refused_wrenches == 2
    h, step = [], loop.plant.step
    loop.plant.step = lambda tau, w: (h.append(w.copy()), step(tau, w))
    loop.advance(loop.plant.tau_applied.copy())
    np.testing.assert_array_equal(h[-1], [0.0, 0.0, -10.0, 0, 0, 0])  # the first one stays
