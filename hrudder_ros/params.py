"""Declared, described, validated parameters for the nodes.

Each node lists its parameters as :class:`Param` rows; :func:`declare_all`
declares them read-only with a ``ParameterDescriptor`` (description, range)
and returns their values, raising ``ValueError`` with the reason when a given
value is out of range or not one of the allowed choices (rclpy checks ranges
at declaration; choices and cross-checks are ours).  Read-only, because the
node is built from them once: changing ``capacity`` under a live memory would
need a policy the spec does not give.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=True)
        if self.choices:
            d.additional_constraints = f"one of: {', '.join(self.choices)}"
        if self.low is not None:
            if isinstance(self.default, bool) or not isinstance(self.default, (int, float)):
                raise TypeError(f"parameter {self.name}: a range needs a numeric default")
            if isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
            else:
                d.floating_point_range = [FloatingPointRange(from_value=float(self.low), to_value=float(self.high))]
        return d


def declare_all(node: Node, params: list[Param]) -> dict[str, Any]:
    """Declare ``params`` on ``node``; ``{name: value}``.  Raises ``ValueError`` naming the bad value."""
    values = {}
    for p in params:
        try:
            value = node.declare_parameter(p.name, p.default, p.descriptor()).value
        except (InvalidParameterValueException, InvalidParameterTypeException) as err:
            raise ValueError(f"parameter {p.name}: {err}") from None
        if p.choices and value not in p.choices:
            raise ValueError(f"parameter {p.name}={value!r}: must be one of {', '.join(p.choices)}")
        values[p.name] = value
    return values
