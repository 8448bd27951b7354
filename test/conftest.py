"""Fixtures of the ROS graph tests: each test gets its own ROS_DOMAIN_ID (unique on this machine,
held with a lock file), discovery confined to localhost, its own rclpy Context and executor.

Under CI (environment variable ``CI`` set to anything but '', '0' or 'false') a skipped test or
module is a failure that gives the skip's reason: a broken install (no rclpy, no console scripts,
no OpenGL for the render) cannot pass as skips. Outside CI a skip stays a skip with its reason.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

import pytest

#: True where skips count as failures.
UNDER_CI = os.environ.get("CI", "").strip().lower() not in ("", "0", "false")


def _fail_skip(report) -> None:
    """Turn a skipped report into a failed one that says why (CI only)."""
    if UNDER_CI and report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under CI, which counts as a failure: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_skip(outcome.get_result())


#: Domain ids handed out (0 and the top of the range are left to people at work).
DOMAIN_IDS = range(30, 100)


@pytest.fixture
def ros_domain(monkeypatch):
    """A ROS_DOMAIN_ID no other test (of any process on this machine) is using meanwhile."""
    folder = Path(tempfile.gettempdir()) / "sensorless_impedance_ros_domains"
    folder.mkdir(exist_ok=True)
    for domain in DOMAIN_IDS:
        lock = open(folder / f"{domain}.lock", "w")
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
    import rclpy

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
