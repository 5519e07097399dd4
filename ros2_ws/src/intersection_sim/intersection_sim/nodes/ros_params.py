"""Parameter declarations shared by the nodes: descriptors, and numbers given as ints."""

from __future__ import annotations

import math
from typing import Any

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


def number_problem(name: str, value: Any, lo: float, hi: float) -> str:
    """Why ``value`` is not a number in ``[lo, hi]`` for parameter ``name`` ('' if it is)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(
            float(value)):
        return f'parameter {name}: {value!r} is not a number (allowed: {lo:g} to {hi:g})'
    if not lo <= float(value) <= hi:
        return f'parameter {name}: {value!r} is outside the allowed range {lo:g} to {hi:g}'
    return ''


def declare_number(node: Any, name: str, default: float, text: str, lo: float,
                   hi: float) -> float:
    """Declare a float parameter that also takes an integer (``-p rate_hz:=20``).

    rclpy refuses an integer for a parameter declared with a float default; this one is
    dynamically typed and checked here instead: a number in ``[lo, hi]``, returned as float.

    Raises:
        ValueError: the value is not a number in range (the message names the parameter,
            the value and the range).
    """
    descriptor = ParameterDescriptor(description=f'{text} ({lo:g} to {hi:g})',
                                     dynamic_typing=True)
    value = node.declare_parameter(name, float(default), descriptor).value
    problem = number_problem(name, value, lo, hi)
    if problem:
        raise ValueError(problem)
    return float(value)
