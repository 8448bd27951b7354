"""Fixtures of the ROS graph tests: each test gets its own ROS_DOMAIN_ID (unique on this machine,
held with a lock file), discovery confined to localhost, its own rclpy Context and executor.

Under CI (environment variable ``CI`` set to anything but '', '0' or 'false') a skipped test or
module is a failure that gives the skip's reason: a broken install (no rclpy, no console scripts,
no OpenGL for the render) cannot pass as skips. Outside CI a skip stays a skip with its reason.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from sensorless_impedance.nodes.domains import held_domain_id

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
    with held_domain_id(DOMAIN_IDS) as domain:
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        yield domain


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


@pytest.fixture
def rclpy_ser():
    """rclpy's own (de)serialisation: the oracle of the hand-written codecs."""
    from rclpy import serialization

    return serialization


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(42)


@pytest.fixture
def encoders():
    """The hand-written encoders of the 1 kHz messages (formats/cdr.py)."""
    from sensorless_impedance.core.conventions import BASE_FRAME, JOINT_NAMES
    from sensorless_impedance.formats import cdr

    return {
        "js": cdr.JointStateEncoder(JOINT_NAMES),
        "wrench": cdr.WrenchStampedEncoder(BASE_FRAME),
        "array": cdr.Float64MultiArrayEncoder(7),
        "pose": cdr.PoseStampedEncoder(BASE_FRAME),
    }
