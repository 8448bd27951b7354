"""The nodes' executor-ordering policies: when each node runs a step of its core pipeline and
publishes its results, relative to the other nodes' callbacks (which may share its executor).

- :class:`StepScheduler` (:mod:`.ekf_observer`): which joint state with which reference, and at
  which callback;
- :class:`CommandScheduler` (:mod:`.impedance_controller`): when a joint state is processed, and
  when the records of its cycle go out after the command;
- :class:`TickScheduler` (:mod:`.panda_sim`): the commands taken at the plant's tick, and when
  the ground truth of a step goes out.

:class:`StepScheduler`: an observer whose input is the controller's reference (the paper's EKF)
processes joint state k with the reference of sample k-1:

- lockstep: the references in order, one per joint state (reliable transport); the first joint
  state is processed without one;
- realtime: the newest reference; a joint state that comes before any reference is dropped (the
  filter starts later, from the reference's int q_d), and the node never processes behind time
  (a joint state waiting when the next one comes is dropped, or processed at once, see below).

``process_on_reference`` (realtime, an observer that takes the reference): when the controller
node shares the observer node's executor (one process, one thread of callbacks), a step run when
joint state k arrives would fall between the controller's command k and the plant's receipt of
it. Then joint state k is processed when the reference of k arrives (published right after the
command), with the reference of k-1 as without it. If joint state k+1 is already waiting in the
reader queue then (that reference came late in the cycle), the controller's callback for k+1 and
the plant's for its command are still to come: step k is postponed to the next reference. At
most one step waits. 'always' / 'never' / 'auto' (on when the controller node is on the observer
node's executor, decided at the first joint state).

Observers whose input is the applied torque step at once on every joint state.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable

import numpy as np

from .runtime import take_waiting


def reader(subscription) -> Callable[[], list[bytes]]:
    """A callable that takes every message (CDR bytes) waiting in the reader queue of an rclpy
    ``subscription`` out of it, without the executor: an event whose message was taken so calls
    nothing when the executor comes to it."""
    handle, msg_type = subscription.handle, subscription.msg_type
    return lambda: [data for data, _ in take_waiting(handle, msg_type)]


class StepScheduler:
    """Queues the joint states and references of an observer node and calls ``process`` for each
    step, in the order the module docstring gives.

    Args:
        mode: 'lockstep' or 'realtime'.
        takes_reference: whether the observer's input is the controller's reference.
        process_on_reference: 'always', 'never' or 'auto'.
        process: ``process(sample, reference)``: one step of the pipeline with an admitted
            sample and the reference of the previous sample (None without one).
        ready: whether the node can step (e.g. the controller's PID gains are known).
        waiting: the joint-state messages (CDR bytes) waiting in the subscription's reader
            queue, taken out of it.
        resubmit: hands such a message to the node's joint-state callback.

    Attributes:
        deferred: whether joint states are processed when their reference arrives.
        postponed_steps: steps postponed to the next reference (see the module docstring).
    """

    def __init__(self, mode: str, takes_reference: bool, process_on_reference: str,
                 process: Callable[[tuple, np.ndarray | None], None], ready: Callable[[], bool],
                 waiting: Callable[[], Iterable[bytes]], resubmit: Callable[[bytes], None]):
        self.realtime = mode == "realtime"
        self.takes_reference = takes_reference
        self.deferred = takes_reference and self.realtime and process_on_reference == "always"
        self.decided = process_on_reference != "auto"
        self.postponed_steps = 0
        self._process, self._ready = process, ready
        self._waiting, self._resubmit = waiting, resubmit
        self._js: deque[tuple] = deque()
        self._refs: deque[np.ndarray] = deque()
        self._postponed: list[tuple] = []
        self._first = True

    def decide(self, local_nodes: Iterable[str] | None, controller_node: str) -> bool:
        """'auto': decide, from the fully qualified names of the nodes on this node's executor
        (None: none), whether ``controller_node`` shares it; returns :attr:`deferred`."""
        self.decided = True
        if self.takes_reference and self.realtime and local_nodes is not None \
                and controller_node:
            self.deferred = controller_node in set(local_nodes)
        return self.deferred

    # --- inputs ---------------------------------------------------------------------------
    def joint_state(self, sample: tuple) -> None:
        """An admitted joint-state sample (``ObserverPipeline.admit``)."""
        if self.realtime:
            if self._js:
                if self.deferred and self._refs:
                    # Its reference has not come (yet, or lost): with the input it has, at the
                    # next reference, not here, where in one process the controller's callback
                    # for this joint state and the plant's for its command may still be queued.
                    self._process_pending(self._refs[0], postpone=True)
                self._js.clear()  # never process behind time
            if self.takes_reference and not self._refs:
                return  # no reference of a previous sample yet: the filter starts later
        self._js.append(sample)
        if not self.deferred:
            self.flush()

    def reference(self, u: np.ndarray) -> None:
        """A valid reference (21,) (the node's own copy)."""
        newer = []
        if self.realtime:
            if self.deferred and self._js and self._refs:
                # The reference of the pending joint state k: process k now, with the
                # reference of k-1, unless k+1 is already out (then at the next reference).
                newer = list(self._waiting())
                self._process_pending(self._refs[0], postpone=len(newer) == 1)
            elif self.deferred and self._postponed:
                self._run_postponed()
            self._refs.clear()
        self._refs.append(u)
        for data in newer:  # k+1 pending (or, two or more behind, processed)
            self._resubmit(data)
        if not self.deferred:
            self.flush()

    # --- steps ----------------------------------------------------------------------------
    def flush(self) -> None:
        """Process the joint states that have their input (when :attr:`ready`)."""
        while self._js and self._ready():
            # In realtime the first sample has a reference too (a joint state that comes
            # before any is dropped): a filter that starts after the controller takes its int q
            # from it.
            if self.takes_reference and (not self._first or self.realtime):
                if not self._refs:
                    return  # the reference of the previous sample is not in yet
                u = self._refs[0] if self.realtime else self._refs.popleft()
            else:
                u = None
            self._step(self._js.popleft(), u)

    def _step(self, sample: tuple, u: np.ndarray | None) -> None:
        self._process(sample, u)
        self._first = False

    def _process_pending(self, u: np.ndarray, postpone: bool = False) -> None:
        """The pending joint state, with input u, after the steps postponed before it; with
        ``postpone``, at the next reference (or the next step not postponed). At most one step
        waits: a second one runs the first now."""
        if not self._ready():
            return
        sample = self._js.popleft()
        if postpone:
            self.postponed_steps += 1
            if self._postponed:
                self._run_postponed()  # two behind: the older one now
            self._postponed.append((sample, u))
        else:
            self._run_postponed()
            self._step(sample, u)

    def _run_postponed(self) -> None:
        while self._postponed:
            self._step(*self._postponed.pop(0))


class CommandScheduler:
    """When the controller node processes a joint state, and publishes the records of its cycle.

    Command k is computed from joint state k and the wrench estimate of sample k-1. Lockstep,
    with an estimate subscribed: a joint state waits until the estimate stamped with the previous
    sample's stamp (or a newer one) has arrived, as ``core.runner`` orders it; one joint state
    waits at most (a newer one replaces it, and ``dropped`` is called). Realtime: a joint state is
    processed at once (the pipeline takes the newest estimate stamped at or before the previous).

    The records of cycle k (reference, TCP pose) follow its command. Realtime, on an executor:
    at the executor's next turn, because in one process (bringup) the plant's command callback,
    queued by the command, then runs before these publications (each costs tens of microseconds
    with the recorder subscribed), long before the next joint state. Otherwise at once.

    Args:
        mode: 'lockstep' or 'realtime'.
        waits_for_estimate: whether a wrench estimate is subscribed.
        process: ``process(stamp_ns, q, qd)``: one cycle (computes and publishes the command,
            then hands the records to :meth:`records`).
        prev_stamp_ns: the stamp [ns] of the previous joint state processed (None before the
            first).
        newest_estimate_ns: the stamp [ns] of the newest estimate received (None before any).
        dropped: called when a waiting joint state is replaced by a newer one (lockstep).
        executor: the node's executor (None when the node is spun by no executor).
        publish_records: ``publish_records(reference, pose)``, each CDR bytes.
    """

    def __init__(self, mode: str, waits_for_estimate: bool,
                 process: Callable[[int, np.ndarray, np.ndarray], None],
                 prev_stamp_ns: Callable[[], int | None],
                 newest_estimate_ns: Callable[[], int | None], dropped: Callable[[], None],
                 executor: Callable[[], object | None],
                 publish_records: Callable[[bytes, bytes], None]):
        self.lockstep = mode == "lockstep"
        self.waits = waits_for_estimate and self.lockstep
        self._process, self._prev, self._newest = process, prev_stamp_ns, newest_estimate_ns
        self._dropped, self._executor, self._publish = dropped, executor, publish_records
        self._pending: tuple[int, np.ndarray, np.ndarray] | None = None

    def joint_state(self, stamp_ns: int, q: np.ndarray, qd: np.ndarray) -> None:
        """A valid joint state (stamp [ns], q [rad], qd [rad/s])."""
        if self._pending is not None and self.lockstep:
            self._dropped()
        self._pending = (stamp_ns, q, qd)
        self.estimate()

    def estimate(self) -> None:
        """A wrench estimate arrived (or a joint state): process the waiting joint state if its
        input is in."""
        sample = self._pending
        if sample is None:
            return
        if self.waits:
            prev, newest = self._prev(), self._newest()
            if prev is not None and (newest is None or newest < prev):
                return  # the estimate of the previous sample is not in yet
        self._pending = None
        self._process(*sample)

    def records(self, reference: bytes, pose: bytes) -> None:
        """The records of the cycle just commanded, published now or at the executor's next
        turn (see the class docstring)."""
        executor = self._executor()
        if not self.lockstep and executor is not None:
            executor.create_task(self._publish, reference, pose)
        else:
            self._publish(reference, pose)


class TickScheduler:
    """The plant node's ordering of commands and ground truth.

    Realtime: at each tick the plant uses the newest command that has arrived, as a robot does,
    even one whose event sits behind the timer's in the executor's queue (in one process,
    bringup): :meth:`take_waiting` hands every command waiting in the reader queue to the
    command callback first. The ground truth of a step is held, and published once the command
    for the joint state after it is in (or at the next tick), not between that joint state and
    its command. Lockstep: the ground truth goes out right after the joint state.

    Args:
        mode: 'lockstep' or 'realtime'.
        waiting: the commands (CDR bytes) waiting in the reader queue, taken out of it
            (:func:`reader`).
        command: the node's command callback.
        publish_truth: ``publish_truth(torques, wrench)``, each CDR bytes.
    """

    def __init__(self, mode: str, waiting: Callable[[], Iterable[bytes]],
                 command: Callable[[bytes], None],
                 publish_truth: Callable[[bytes, bytes], None]):
        self.realtime = mode == "realtime"
        self._waiting, self._command, self._publish = waiting, command, publish_truth
        self._truth: tuple[bytes, bytes] | None = None

    def take_waiting(self) -> None:
        """Hand every command waiting in the reader queue to the command callback now."""
        for data in self._waiting():
            self._command(data)

    def tick(self) -> None:
        """Realtime, at the tick, before the step: the commands waiting, then the ground truth
        still held (no command came for the last joint state)."""
        self.take_waiting()
        self.release_truth()

    def truth(self, truth: tuple[bytes, bytes] | None, final: bool) -> None:
        """The ground truth of the step just made (None: not published), sent at once in
        lockstep or when ``final`` (the run's last step), else held."""
        self._truth = truth
        if final or not self.realtime:
            self.release_truth()

    def release_truth(self) -> None:
        """Publish the ground truth held, if any."""
        truth, self._truth = self._truth, None
        if truth is not None:
            self._publish(*truth)
