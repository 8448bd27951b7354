"""The impedance controller's low-rate outputs: its compliance status message and its
once-a-second report (:class:`.reporting.Reporter`) of what changed."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from sensorless_impedance.core.controller_pipeline import ControllerPipeline

from .reporting import Reporter


def compliance_status(name: str, pipeline: ControllerPipeline) -> DiagnosticStatus:
    """/impedance_controller/status: full compliance (OK) or why it is reduced near a
    singularity (WARN), with the wrench conditioner's smallest singular value and threshold."""
    cond = pipeline.controller.conditioner
    if pipeline.compliance_reduced:
        text, level = pipeline.compliance_status(), DiagnosticStatus.WARN
    else:
        text, level = "full compliance", DiagnosticStatus.OK
    return DiagnosticStatus(
        level=level, name=name, message=text,
        values=[KeyValue(key="sigma_min", value=f"{cond.sigma_min:.6g}"),
                KeyValue(key="wrench_sigma_threshold", value=f"{cond.sigma_threshold:g}")])


def controller_reporter(node) -> Reporter:
    """Once a second, for an ImpedanceControllerNode ``node``: the faults counted, refused joint
    states, the wrench fallback's end, the compliance status, a command topic nobody
    subscribes, wrench estimates of another node, and the stop reason, when they changed."""
    r, pipeline, gate = Reporter(node), node.pipeline, node.gate
    r.counter(pipeline.faults)
    r.watch(lambda: sum(gate.rejected.values()), lambda old, new: ("warning", gate.refusal()))
    r.watch(lambda: pipeline.wrench_gate.fallback, lambda old, new: None if new else (
        "info", "wrench estimate back: compliant again"))
    r.watch(lambda: pipeline.compliance_reduced, lambda old, new: (
        ("warning", pipeline.compliance_status()) if new else ("info", "full compliance")))
    published, unheard = node.published, node.unheard_commands
    r.watch(lambda: unheard(published[node.command_topic]), unheard.say)
    if node.wrench_guard is not None:
        r.watch(lambda: node.wrench_guard.refused, node.wrench_guard.say)
    r.watch(lambda: node.stop_reason, lambda old, new: (
        ("error", new) if new else ("info", "joint states are back: commanding again")))
    return r
