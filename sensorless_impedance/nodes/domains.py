"""ROS_DOMAIN_IDs held by one process at a time on this machine (no rclpy import): the graphs
that tests and benchmarks start side by side never share a domain."""

from __future__ import annotations

import contextlib
import fcntl
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path


@contextlib.contextmanager
def held_domain_id(candidates: Iterable[int]) -> Iterator[int]:
    """The first ROS_DOMAIN_ID of ``candidates`` that no other process on this machine holds,
    held (an exclusive lock file in the temporary directory) until the block ends: graphs
    started side by side (tests, benchmarks) never share a domain.

    Raises:
        RuntimeError: every candidate is held.
    """
    folder = Path(tempfile.gettempdir()) / "sensorless_impedance_ros_domains"
    folder.mkdir(exist_ok=True)
    candidates = list(candidates)
    for domain in candidates:
        lock = open(folder / f"{domain}.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        try:
            yield domain
        finally:
            lock.close()
        return
    raise RuntimeError(f"no free ROS domain id in {candidates[0]}..{candidates[-1]}")
