"""Fixtures of the ROS graph tests: each test gets its own ROS_DOMAIN_ID (unique on this machine,
held with a lock file), discovery confined to localhost, its own rclpy Context and executor."""

from __future__ import annotations

import fcntl
import tempfile
from pathlib import Path

import pytest

#: Domain ids handed out (0 and the top of the range are left to people at work).
DOMAIN_IDS = range(30, 100)


@pytest.fixture
def ros_domain(monkeypatch):
    """A ROS_DOMAIN_ID no other test (of any process on this machine) is using meanwhile."""
    folder = Path(tempfile.gettempdir()) / "sensorless_impedance_ros_domains"
    folder.mkdir(exist_ok=True)
    for domain in DOMAIN_IDS:
        lock = open(folder / f"{domain}.lock", "w")  # noqa: SIM115 (held for the test)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        try:
            yield domain
        finally:
            lock.close()
        return
    pytest.fail(f"no free ROS domain id in {DOMAIN_IDS}")


@pytest.fixture
def ros_context(ros_domain):
    rclpy = pytest.importorskip("rclpy")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    yield context
    context.try_shutdown()


@pytest.fixture
def executor(ros_context):
    from sensorless_impedance.nodes.runtime import make_executor

    ex = make_executor(ros_context)
    yield ex
    ex.shutdown()


@pytest.fixture
def nodes(ros_context, executor):
    """Add nodes with ``nodes.add(node)``; all are destroyed after the test."""

    class _Nodes(list):
        def add(self, *new):
            for node in new:
                self.append(node)
                executor.add_node(node)
            return new[0] if len(new) == 1 else new

    created = _Nodes()
    yield created
    for node in reversed(created):
        executor.remove_node(node)
        node.destroy_node()
