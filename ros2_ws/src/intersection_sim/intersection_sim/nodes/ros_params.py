"""Parameter descriptors shared by the nodes (rcl_interfaces only, no rclpy)."""

from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor


def describe(text: str, lo: float | None = None, hi: float | None = None,
             integer: bool = False) -> ParameterDescriptor:
    """Return a descriptor with ``text`` and, when both bounds are given, their range."""
    d = ParameterDescriptor(description=text)
    if lo is not None and hi is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi)]
    return d
