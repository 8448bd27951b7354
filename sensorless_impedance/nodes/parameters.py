"""ROS parameters declared from the core's :class:`~sensorless_impedance.core.params.ParamSpec`.

:class:`ParameterSet` declares every spec of a node with a ``ParameterDescriptor`` (description
with unit, ``floating_point_range``/``integer_range`` for scalars, ``read_only``, the length and
element bounds of vectors and the choices of strings in ``additional_constraints``), reads the
values given by ``--params-file``/``-p`` or ``parameter_overrides``, and validates them.

Live changes (``ros2 param set``, a parameter client) pass through rclpy's own checks (type,
read-only, scalar ranges), then :meth:`ParameterSet._on_set`, which checks vector lengths and
element ranges, string choices and the node's cross-parameter rules. A refused change returns
``SetParametersResult(successful=False, reason=...)`` and nothing changes; an accepted one builds a
new immutable :class:`Settings` snapshot, which the node swaps in at its next cycle boundary with
:meth:`ParameterSet.take_pending` (never ``get_parameter()`` in the loop).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.node import Node

from sensorless_impedance.core.config_file import StringListSpec
from sensorless_impedance.core.params import SPECS, ParamSpec, make_config


@dataclass(frozen=True)
class Settings:
    """One immutable snapshot of a node's parameters.

    Attributes:
        core: the frozen core config of the node's group (e.g. ``ControllerConfig``), or None.
        node: the node-only values, name -> value (read-only mapping).
    """

    core: Any
    node: Mapping[str, Any]


def _ros_type(spec: ParamSpec) -> int:
    if isinstance(spec, StringListSpec):
        return ParameterType.PARAMETER_STRING_ARRAY
    kind = spec.kind
    if kind is tuple:
        return ParameterType.PARAMETER_DOUBLE_ARRAY
    if kind is bool:
        return ParameterType.PARAMETER_BOOL
    if kind is int:
        return ParameterType.PARAMETER_INTEGER
    if kind is str:
        return ParameterType.PARAMETER_STRING
    return ParameterType.PARAMETER_DOUBLE


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS descriptor of a spec (ranges are enforced by rclpy for scalars)."""
    d = ParameterDescriptor(name=spec.name, type=_ros_type(spec), description=spec.description,
                            read_only=spec.read_only)
    low = -math.inf if spec.low is None else float(spec.low)
    high = math.inf if spec.high is None else float(spec.high)
    constraints = []
    if d.type == ParameterType.PARAMETER_DOUBLE and (spec.low is not None or spec.high is not None):
        d.floating_point_range = [FloatingPointRange(from_value=low, to_value=high, step=0.0)]
    elif (d.type == ParameterType.PARAMETER_INTEGER and spec.low is not None
          and spec.high is not None):
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif d.type == ParameterType.PARAMETER_DOUBLE_ARRAY:
        if spec.length is not None:
            constraints.append(f"exactly {spec.length} values")
        if spec.low is not None or spec.high is not None:
            constraints.append(f"each in [{low:g}, {high:g}]")
    if spec.choices is not None:
        constraints.append("one of " + ", ".join(map(str, spec.choices)))
    d.additional_constraints = "; ".join(constraints)
    return d


def _ros_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


class ParameterSet:
    """A node's parameters: declared from specs, validated on change, read as snapshots.

    Args:
        node: the node to declare them on.
        specs: the specs, in declaration order (a core group's, then the node-only ones).
        group: the core parameter group ('controller', 'ekf', 'momentum', 'plant') whose specs
            are among ``specs``, turned into its frozen config; None for none.
        check: extra validation of a candidate snapshot (raise ValueError with the reason).

    Raises:
        ValueError: a value given at start-up (params file, ``-p``) is invalid; the message
            names the node and the parameter.

    Attributes:
        active: the snapshot in force.
    """

    def __init__(self, node: Node, specs: tuple[ParamSpec, ...], group: str | None = None,
                 check: Callable[[Settings], None] | None = None):
        self._node = node
        self._specs = {s.name: s for s in specs}
        self._group_names = frozenset(s.name for s in SPECS[group]) if group else frozenset()
        self._group = group
        self._check = check
        values = {}
        for spec in specs:
            if not node.has_parameter(spec.name):  # use_sim_time is rclpy's own
                node.declare_parameter(spec.name, _ros_value(spec.default), descriptor(spec))
            try:
                values[spec.name] = spec.validate(node.get_parameter(spec.name).value)
            except ValueError as e:
                raise ValueError(f"{node.get_fully_qualified_name()}: {e}") from None
        try:
            self.active = self._make(values)
        except ValueError as e:
            raise ValueError(f"{node.get_fully_qualified_name()}: {e}") from None
        self._values = values
        self._pending: Settings | None = None
        self._accepted_ns = 0
        node.add_on_set_parameters_callback(self._on_set)

    def _make(self, values: Mapping[str, Any]) -> Settings:
        core = None
        if self._group is not None:
            core = make_config(self._group, {k: v for k, v in values.items()
                                             if k in self._group_names})
        settings = Settings(core, MappingProxyType(
            {k: v for k, v in values.items() if k not in self._group_names}))
        if self._check is not None:
            self._check(settings)
        return settings

    def _on_set(self, parameters) -> SetParametersResult:
        values = dict(self._values)
        for p in parameters:
            spec = self._specs.get(p.name)
            if spec is None:
                continue  # rclpy's own (use_sim_time, ...)
            try:
                values[p.name] = spec.validate(p.value)
            except ValueError as e:
                return SetParametersResult(successful=False, reason=str(e))
        try:
            settings = self._make(values)
        except ValueError as e:
            return SetParametersResult(successful=False, reason=str(e))
        self._values = values
        self._pending = settings
        self._accepted_ns = self._node.get_clock().now().nanoseconds
        return SetParametersResult(successful=True)

    @property
    def pending_accepted_ns(self) -> int | None:
        """The node's clock [ns] when the pending snapshot was accepted (the stamp of the
        /parameter_events message announcing it), or None if nothing is pending."""
        return self._accepted_ns if self._pending is not None else None

    def take_due(self, stamp_ns: int) -> Settings | None:
        """:meth:`take_pending` for the sample stamped ``stamp_ns`` [ns]: a snapshot accepted
        while the node's clock read t applies from the first sample stamped after t (the stamp
        of the /parameter_events message announcing it, so every node knows the sample); off
        sim time, at once."""
        accepted = self.pending_accepted_ns
        if accepted is None or (stamp_ns <= accepted
                                and self._node.get_clock().ros_time_is_active):
            return None
        return self.take_pending()

    def take_pending(self) -> Settings | None:
        """The snapshot accepted since the last call (now :attr:`active`), or None. Call it once
        per cycle, at the cycle boundary."""
        settings = self._pending
        if settings is not None:
            self._pending = None
            self.active = settings
        return settings
