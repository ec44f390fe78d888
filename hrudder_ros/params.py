"""Declared, described, validated parameters for the nodes.

Each node lists its parameters as rows (:func:`Param` builds one: the
:class:`hrudder_core.online.config.Parameter` that the online configuration
declares its fields with); :func:`declare_all` declares them read-only with a ``ParameterDescriptor`` (description, range)
and returns their values, raising ``ValueError`` with the reason when a given
value is out of range or not one of the allowed choices (rclpy checks ranges
at declaration; choices and cross-checks are ours).  Read-only, because the
node is built from them once: changing ``capacity`` under a live memory would
need a policy the spec does not give.
"""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from hrudder_core.online.config import Parameter


def Param(  # noqa: N802 (reads as the table row it builds)
    name: str, default: Any, description: str, low: float | None = None, high: float | None = None,
    choices: tuple[str, ...] = (),
) -> Parameter:
    """A node parameter: the same :class:`Parameter` row the online configuration declares its fields with."""
    return Parameter(name, type(default), default, description, low, high, tuple(choices))


def descriptor(p: Parameter) -> ParameterDescriptor:
    """The read-only ROS descriptor of ``p``: description, allowed choices, integer or float range."""
    d = ParameterDescriptor(name=p.name, description=p.description, read_only=True)
    if p.choices:
        d.additional_constraints = f"one of: {', '.join(p.choices)}"
    if p.low is not None:
        if isinstance(p.default, bool) or not isinstance(p.default, (int, float)):
            raise TypeError(f"parameter {p.name}: a range needs a numeric default")
        if isinstance(p.default, int):
            d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(p.low), to_value=float(p.high))]
    return d


def declare_all(node: Node, params: list[Parameter]) -> dict[str, Any]:
    """Declare ``params`` on ``node``; ``{name: value}``.  Raises ``ValueError`` naming the bad value."""
    values = {}
    for p in params:
        try:
            value = node.declare_parameter(p.name, p.default, descriptor(p)).value
        except (InvalidParameterValueException, InvalidParameterTypeException) as err:
            raise ValueError(f"parameter {p.name}: {err}") from None
        if p.choices and value not in p.choices:
            raise ValueError(f"parameter {p.name}={value!r}: must be one of {', '.join(p.choices)}")
        values[p.name] = value
    return values
