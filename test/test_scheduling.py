"""The controller's and the plant's executor-ordering policies (nodes/scheduling.py), without a
ROS graph: which joint state is processed when, and when records and ground truth go out."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.nodes.scheduling import CommandScheduler, TickScheduler

Q = np.zeros(7)


class FakeExecutor:
    """Holds the tasks created on it, as an executor does until its next turn."""

    def __init__(self):
        self.tasks = []

    def create_task(self, fn, *args):
        self.tasks.append((fn, args))

    def run(self):
        tasks, self.tasks = self.tasks, []
        for fn, args in tasks:
            fn(*args)


class Controller:
    """The state a CommandScheduler reads: the previous stamp processed, the newest estimate."""

    def __init__(self, mode: str, waits_for_estimate: bool = True, executor=None):
        self.prev, self.newest = None, None
        self.processed, self.records, self.drops = [], [], 0
        self.executor = executor
        self.scheduler = CommandScheduler(
            mode, waits_for_estimate, self.process, lambda: self.prev, lambda: self.newest,
            self.drop, lambda: self.executor, lambda r, p: self.records.append((r, p)))

    def process(self, stamp_ns, q, qd):
        self.processed.append(stamp_ns)
        self.prev = stamp_ns

    def drop(self):
        self.drops += 1


def test_lockstep_joint_state_waits_for_the_estimate_of_the_previous_sample():
    c = Controller("lockstep")
    c.scheduler.joint_state(0, Q, Q)
    assert c.processed == [0], "the first joint state has no previous estimate to wait for"
    c.scheduler.joint_state(1, Q, Q)
    assert c.processed == [0], "processed before the estimate stamped 0 arrived"
    c.newest = -1  # an older estimate is not the one it waits for
    c.scheduler.estimate()
    assert c.processed == [0]
    c.newest = 0
    c.scheduler.estimate()
    assert c.processed == [0, 1]
    c.scheduler.estimate()  # nothing waiting: nothing processed twice
    assert c.processed == [0, 1] and c.drops == 0


def test_lockstep_newer_joint_state_replaces_the_waiting_one_and_counts_a_drop():
    c = Controller("lockstep")
    c.scheduler.joint_state(0, Q, Q)
    c.scheduler.joint_state(1, Q, Q)
    c.scheduler.joint_state(2, Q, Q)
    assert c.drops == 1
    c.newest = 0
    c.scheduler.estimate()
    assert c.processed == [0, 2]


@pytest.mark.parametrize("mode,waits", [("realtime", True), ("lockstep", False)])
def test_joint_state_processed_at_once_in_realtime_or_without_an_estimate(mode, waits):
    c = Controller(mode, waits_for_estimate=waits)
    for k in range(3):
        c.scheduler.joint_state(k, Q, Q)
    assert c.processed == [0, 1, 2] and c.drops == 0


def test_realtime_records_go_out_at_the_executor_turn_after_the_command():
    ex = FakeExecutor()
    c = Controller("realtime", executor=ex)
    c.scheduler.records(b"ref", b"pose")
    assert c.records == [], "published before the executor's next turn"
    ex.run()
    assert c.records == [(b"ref", b"pose")]


@pytest.mark.parametrize("mode,executor", [("lockstep", FakeExecutor()), ("realtime", None)])
def test_records_go_out_at_once_in_lockstep_or_without_an_executor(mode, executor):
    c = Controller(mode, executor=executor)
    c.scheduler.records(b"ref", b"pose")
    assert c.records == [(b"ref", b"pose")]
    assert executor is None or executor.tasks == []


class Plant:
    def __init__(self, mode: str):
        self.queue, self.commands, self.truths = [], [], []
        self.scheduler = TickScheduler(mode, self.take, self.commands.append,
                                       lambda t, w: self.truths.append((t, w)))

    def take(self):
        waiting, self.queue = self.queue, []
        return waiting


def test_tick_takes_every_waiting_command_before_releasing_the_truth():
    p = Plant("realtime")
    p.scheduler.truth((b"tau0", b"w0"), final=False)
    assert p.truths == [], "realtime truth went out before the command for the next sample"
    p.queue = [b"c1", b"c2"]
    p.scheduler.tick()
    assert p.commands == [b"c1", b"c2"] and p.truths == [(b"tau0", b"w0")]
    p.scheduler.tick()  # nothing held, nothing waiting
    assert p.commands == [b"c1", b"c2"] and p.truths == [(b"tau0", b"w0")]


def test_realtime_truth_released_once_by_the_command_and_at_the_final_step():
    p = Plant("realtime")
    p.scheduler.truth((b"tau0", b"w0"), final=False)
    p.scheduler.release_truth()
    p.scheduler.release_truth()
    assert p.truths == [(b"tau0", b"w0")]
    p.scheduler.truth((b"tau1", b"w1"), final=True)
    assert p.truths[-1] == (b"tau1", b"w1")


def test_lockstep_truth_goes_out_at_once_and_none_publishes_nothing():
    p = Plant("lockstep")
    p.scheduler.truth((b"tau0", b"w0"), final=False)
    assert p.truths == [(b"tau0", b"w0")]
    p.scheduler.truth(None, final=False)
    assert p.truths == [(b"tau0", b"w0")]
