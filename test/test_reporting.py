"""A node's low-rate fault report (nodes.reporting.Reporter) through its rclpy logger."""

from __future__ import annotations

import pytest

pytest.importorskip("rclpy")

from rcl_interfaces.msg import Log
from rclpy.node import Node
from rosgraph_utils import spin_until

from sensorless_impedance.core.controller_pipeline import FaultCounter
from sensorless_impedance.nodes.reporting import Reporter


def test_the_report_logs_each_change_once_at_its_severity(ros_context, executor, nodes):
    """Counts and watched states at every severity, changing between reports, through one
    logger: rclpy refuses a call site whose severity changes, so a wrong report raises."""
    node = Node("reporting_probe", context=ros_context)
    logs = []
    node.create_subscription(Log, "/rosout", logs.append, 100)
    nodes.add(node)
    reporter = Reporter(node, period_s=3600.0)  # reported by hand below
    faults, reflexes, state = FaultCounter(), FaultCounter(), {"stop": ""}
    reporter.counter(faults)
    reporter.counter(reflexes, "error")
    duties = []
    reporter.every_report(lambda: duties.append(1))  # a node's low-rate duty rides the report
    reporter.watch(lambda: state["stop"], lambda old, new: (
        ("error", f"stopped: {new}") if new else ("info", "running again")))
    reporter.report()  # nothing changed: nothing said
    faults.count("wrench_force_limited", "above 150 N")
    faults.count("wrench_force_limited", "above 150 N")
    reflexes.count("reflex", "joint_velocity_violation")
    state["stop"] = "no joint state"
    reporter.report()
    state["stop"] = ""
    faults.count("config_refused", "no margin")
    reporter.report()
    reporter.report()  # nothing new
    assert len(duties) == 4  # once per report, whether or not anything is said
    expected = [(Log.WARN, "wrench_force_limited: 2 new (2 so far), last: above 150 N"),
                (Log.ERROR, "reflex: 1 new (1 so far), last: joint_velocity_violation"),
                (Log.ERROR, "stopped: no joint state"),
                (Log.WARN, "config_refused: 1 new (1 so far), last: no margin"),
                (Log.INFO, "running again")]
    assert spin_until(executor, lambda: len([m for m in logs if m.name == "reporting_probe"])
                      >= len(expected), timeout_s=10.0)
    got = [(m.level, m.msg) for m in logs if m.name == "reporting_probe"]
    assert got == [(ord(level) if isinstance(level, bytes) else level, text)
                   for level, text in expected]
