"""Where the tasks of a study run: Ray, on this machine or on an existing cluster.

``sweep`` and ``tune`` share this set-up. :func:`ray_engine` starts a local Ray with ``workers``
CPUs, or connects to the cluster at ``address`` (else ``$RAY_ADDRESS``), and stops or leaves it
at the end; :func:`run_in_flight` keeps up to ``slots`` tasks running at once and hands each
result back to the driver as it finishes. Ray reuses its worker processes from one task to the
next, so a worker's imports are paid once, not per task. Nothing here is a scheduler of its
own: the tasks are Ray's, their placement and retries too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable, Iterator
from typing import Any

#: Retries of a task whose worker Ray lost (a killed process, a lost node).
MAX_RETRIES = 2


@dataclasses.dataclass(frozen=True)
class Engine:
    """A started engine.

    Attributes:
        slots: tasks in flight at once (``workers``, or the cluster's CPUs capped by it).
        where: 'local', or the cluster's address.
        nodes: Ray nodes alive at the start.
    """

    slots: int
    where: str
    nodes: int


def cluster_address(address: str | None) -> str | None:
    """The cluster to use: ``address``, else ``$RAY_ADDRESS``, else None (a local Ray)."""
    return address or os.environ.get("RAY_ADDRESS") or None


@contextlib.contextmanager
def ray_engine(workers: int | None = None, address: str | None = None) -> Iterator[Engine]:
    """Ray for the duration of the block.

    Without a cluster address (:func:`cluster_address`) a local Ray starts with ``workers``
    CPUs (default: all cores) and stops at the end; with one, the driver connects to that
    cluster, runs at most ``workers`` tasks at once (default: its CPUs), and disconnects at the
    end, leaving the cluster running.
    """
    import ray

    address = cluster_address(address)
    if address is None:
        slots = workers or os.cpu_count() or 1
        ray.init(address="local", num_cpus=slots, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
        where = "local"
    else:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
        slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        slots = min(slots, workers) if workers else slots
        where = address
    try:
        yield Engine(slots, where, sum(bool(n.get("Alive")) for n in ray.nodes()))
    finally:
        ray.shutdown()


def run_in_flight(task: Callable, jobs: Iterator[tuple[Any, tuple]], slots: int,
                  on_done: Callable[[Any, Any, BaseException | None], None], *,
                  ordered: bool = False) -> None:
    """Run ``task(*args)`` as a Ray task (one CPU) for each ``(tag, args)`` of ``jobs``, at most
    ``slots`` at once, and call ``on_done(tag, result, None)`` for each (``on_done(tag, None,
    error)`` for a task Ray lost after its retries or that raised: a
    ``ray.exceptions.RayError``). Needs a started engine (:func:`ray_engine`).

    ``jobs`` is drawn from one job at a time when a slot is free, after the ``on_done`` that
    freed it, so a generator may base its next job on the results so far. ``ordered=False``:
    ``on_done`` as each task finishes. ``ordered=True``: ``on_done`` in the jobs' order (a result
    waits for those before it, its slot counted as busy until then), so that job ``k + slots``
    is drawn right after the ``on_done`` of job ``k`` whatever order the tasks finish in: a
    driver that decides its next job from the results gets the same jobs on every run with the
    same ``slots``.
    """
    import ray

    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(task)
    jobs = iter(jobs)
    running: dict[Any, tuple[int, Any]] = {}  # ref -> (job number, tag)
    waiting: dict[int, tuple[Any, Any, BaseException | None]] = {}  # finished, not delivered
    submitted = delivered = 0
    exhausted = False

    def fill() -> None:
        nonlocal submitted, exhausted
        while not exhausted and len(running) + len(waiting) < slots:
            item = next(jobs, None)
            if item is None:
                exhausted = True
                return
            tag, args = item
            running[remote.remote(*args)] = (submitted, tag)
            submitted += 1

    fill()
    while running:
        done, _ = ray.wait(list(running), num_returns=1)
        for ref in done:
            number, tag = running.pop(ref)
            try:
                outcome = (tag, ray.get(ref), None)
            except ray.exceptions.RayError as e:
                outcome = (tag, None, e)
            if not ordered:
                on_done(*outcome)
                fill()
            else:
                waiting[number] = outcome
        while delivered in waiting:
            on_done(*waiting.pop(delivered))
            delivered += 1
            fill()
