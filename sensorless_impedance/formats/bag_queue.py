"""A bag written by a thread of its own behind a bounded queue (no ROS import).

:class:`QueuedBagWriter` lets a producer that must never wait for the disk (a ROS executor's
subscription callbacks) hand serialized messages to a :class:`.bag.BagWriter`: :meth:`put`
only appends (topic, type, CDR bytes, log time) to a deque and returns; a writer thread takes
them off, cuts what a serializer left after the message's exact CDR length (Fast-CDR leaves
bytes after an empty sequence, which strict readers such as rosbags' reject;
:meth:`.interfaces.InstalledTypes.cdr_length`) and writes them.

When ``capacity`` messages are queued, a new message is dropped and counted per topic
(``dropped``). A message the bag could not take (malformed, or the write raised, e.g.
``OSError`` for a full disk) is counted in ``failed``, with the last reason per topic in
``last_errors``; the writer lives on. The writer shares the interpreter lock with the producer:
it works in slices of :data:`WRITER_SLICE_S` and sleeps :data:`WRITER_NAP_S` after each, so a
producer thread waits for at most a slice, not for Python's switch interval (5 ms).

Threads: :meth:`add_topic`, :meth:`put` and the ``received``/``dropped`` counters belong to one
producer thread; ``counts`` and ``failed`` are snapshots taken under the writer's lock.
"""

from __future__ import annotations

import collections
import threading
import time

from .bag import BagWriter, OfferedQos
from .interfaces import installed_types, type_hash

#: Longest the writer sleeps with messages queued [s].
WRITER_PERIOD_S = 0.01
#: Work the writer does while holding the interpreter lock before a nap [s].
WRITER_SLICE_S = 100e-6
#: The writer's nap after a slice, long enough for a waiting thread to take the lock [s]
#: (time.sleep(0) is not: the writer takes the lock back before the waiting thread wakes).
WRITER_NAP_S = 50e-6


class QueuedBagWriter:
    """``bag`` written by a writer thread from a queue of at most ``capacity`` messages.

    Args:
        bag: the open bag (written by the writer thread only from now on).
        capacity: most messages queued and not yet written [messages], >= 1.
        name: the writer thread's name.

    Attributes:
        bag: the :class:`BagWriter`; the writer thread looks up ``bag.write`` at each message.
        thread: the writer thread.
        last_errors: the last reason a message of a topic was not written, per topic.
    """

    def __init__(self, bag: BagWriter, capacity: int, name: str = "bag_writer") -> None:
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be a positive int [messages], got {capacity!r}")
        self.bag = bag
        self.capacity = capacity
        self._types = installed_types()
        # (topic, type, bytes, log time [ns]); deque appends and pops are atomic.
        self._queue: collections.deque[tuple[str, str, bytes, int]] = collections.deque()
        # Topics to add to the bag before any of their messages (the bag is not thread-safe).
        self._new_topics: collections.deque[tuple] = collections.deque()
        self._received: dict[str, int] = {}  # producer thread only
        self._dropped: dict[str, int] = {}  # producer thread only
        self._queued = 0  # messages appended (producer thread only)
        self._lock = threading.Condition()  # held by the writer while it writes a slice
        self._failed: dict[str, int] = {}
        self._done = 0  # messages taken off the queue and handled
        self.last_errors: dict[str, str] = {}
        self._closing = False
        self._wake = threading.Event()
        self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self.thread.start()

    # -- producer thread ----------------------------------------------------------------------

    def add_topic(self, topic: str, msg_type: str, qos: OfferedQos | None = None) -> None:
        """Record ``topic``: its channel is added by the writer before its first message.

        Raises:
            ValueError: the definition or type hash of ``msg_type`` is not installed (then
                neither its schema nor the exact length of its messages is known).
        """
        type_hash(msg_type)
        self._types.msgdef(msg_type)
        self._new_topics.append((topic, msg_type, qos))
        self._received.setdefault(topic, 0)
        self._dropped.setdefault(topic, 0)
        self._wake.set()

    def put(self, topic: str, msg_type: str, data: bytes, t_ns: int) -> bool:
        """Queue one message of an added topic, logged at ``t_ns`` [ns]; O(1), never waits.

        Returns:
            False if it was dropped (the queue is full) or the writer is closing.
        """
        if self._closing:
            return False
        self._received[topic] += 1
        if len(self._queue) >= self.capacity:
            self._dropped[topic] += 1
            return False
        self._queue.append((topic, msg_type, data, t_ns))
        self._queued += 1
        return True

    def wake(self) -> None:
        """Let the writer start now rather than at its next period."""
        self._wake.set()

    # -- state --------------------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic (waits for the message being written)."""
        with self._lock:
            return self.bag.counts

    @property
    def failed(self) -> dict[str, int]:
        """Messages not written per topic (malformed, or the write failed)."""
        with self._lock:
            return dict(self._failed)

    def failed_now(self) -> dict[str, int]:
        """``failed`` without the writer's lock (which a stalled write holds)."""
        return dict(self._failed)

    @property
    def dropped(self) -> dict[str, int]:
        """Messages not queued per topic because the queue was full."""
        return dict(self._dropped)

    @property
    def received(self) -> dict[str, int]:
        """Messages handed to :meth:`put` per topic (queued or dropped)."""
        return dict(self._received)

    @property
    def pending(self) -> int:
        """Messages queued and not yet written."""
        return self._queued - self._done

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every message queued so far is written (or failed).

        Args:
            timeout: longest wait [s]; None waits as long as it takes.

        Returns:
            True if they all are, False if the timeout passed first.
        """
        target = self._queued
        deadline = None if timeout is None else time.monotonic() + timeout
        self._wake.set()
        if not self._lock.acquire(timeout=-1 if timeout is None else timeout):
            return False  # a write is stalled
        try:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            return self._lock.wait_for(lambda: self._done >= target, remaining)
        finally:
            self._lock.release()

    def summary(self) -> str:
        """One line: the bag, messages written, and any dropped or not written, per topic."""
        dropped = {t: n for t, n in self._dropped.items() if n}
        failed = self.failed
        return (f"{self.bag.directory}: {sum(self.counts.values())} messages"
                + (f", {sum(dropped.values())} dropped (queue full) {dropped}" if dropped else "")
                + (f", {sum(failed.values())} not recorded {failed}" if failed else ""))

    def close(self) -> None:
        """Write every message queued, then close the bag (idempotent)."""
        if self.bag.closed:
            return
        self._closing = True
        self._wake.set()
        self.thread.join()  # drains the queue
        self._drain()  # what a producer in another thread may have queued meanwhile
        with self._lock:
            self.bag.close()

    # -- writer thread ------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            self._wake.wait(WRITER_PERIOD_S)
            self._wake.clear()
            stopping = self._closing
            self._drain()
            if stopping:
                return

    def _drain(self) -> None:
        """Write until the queue is empty, in slices of ~WRITER_SLICE_S with a nap after each."""
        queue, new_topics, lock = self._queue, self._new_topics, self._lock
        clock, write = time.perf_counter, self._write
        while queue or new_topics:
            with lock:
                t_end = clock() + WRITER_SLICE_S
                while True:
                    while new_topics:  # before any message of the topic, which comes later
                        topic, msg_type, qos = new_topics.popleft()
                        try:
                            self.bag.add_topic(topic, msg_type, qos=qos)
                        except ValueError as e:
                            self.last_errors[topic] = f"topic not added: {e}"
                    if not queue:
                        break
                    write(*queue.popleft())
                    self._done += 1
                    if clock() >= t_end:
                        break
                lock.notify_all()
            if queue:
                time.sleep(WRITER_NAP_S)

    def _write(self, topic: str, msg_type: str, data: bytes, t_ns: int) -> None:
        try:
            n = self._types.cdr_length(msg_type, data)
        except (ValueError, TypeError) as e:
            self._fail(topic, f"malformed message: {e}")
            return
        if n != len(data):
            data = data[:n]
        # Whatever the write raises (OSError: disk full, I/O error), the message is counted and
        # the writer lives on: a dead writer would leave the queue to fill up unseen.
        try:
            self.bag.write(topic, data, t_ns)
        except Exception as e:
            self._fail(topic, f"write failed: {e!r}")

    def _fail(self, topic: str, reason: str) -> None:
        self._failed[topic] = self._failed.get(topic, 0) + 1
        self.last_errors[topic] = reason
