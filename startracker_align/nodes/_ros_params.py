"""Declaring and reading ROS 2 parameters from the core's parameter tables (internal).

The core describes its parameters once (:class:`startracker_align.core.parameters.ParameterSpec`:
name, Python kind, default, description, unit, range, choices, read-only); the nodes declare
their ROS parameters from those tables and hand the overrides and later changes, as plain Python
values, to the core's one check (``AlignmentConfig.from_params``, ``TrackerSpec.from_params``).

Typing. Strings, integers and string lists are statically typed (``ros2 param set`` of another
type is refused by rclpy). Floating-point parameters and float lists are declared with
``dynamic_typing=True`` so that integer literals are accepted where a number is meant
(``-p rate_hz:=20``, ``initial_bound_arcmin: 30`` or ``[0, 0, 0, 1]`` in a YAML file); their
values are converted to ``float`` here and checked by the core's validator, which refuses
anything that is not a number. The descriptor still carries the ``floating_point_range``
(enforced by rclpy for double values, shown by ``ros2 param describe``), except for a parameter
whose default is NaN (rclpy's range check would refuse the default itself).
"""

from __future__ import annotations

import array
from collections.abc import Mapping, Sequence
import math
import sys
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from startracker_align.core.parameters import ROS_PARAMETERS, ParameterSpec

#: Integer ranges must fit rcl_interfaces' int64.
_INT64_MAX = 2**63 - 1


def _static_type(spec: ParameterSpec) -> Parameter.Type:
    if spec.kind is str:
        return Parameter.Type.STRING
    if spec.kind is int:
        return Parameter.Type.INTEGER
    if spec.kind is bool:
        return Parameter.Type.BOOL
    if spec.kind is list:
        return Parameter.Type.STRING_ARRAY
    raise TypeError(f'parameter {spec.name!r}: no static ROS type for kind {spec.kind!r}')


def parameter_descriptor(spec: ParameterSpec, extra_constraints: str = '') -> ParameterDescriptor:
    """``ParameterDescriptor`` for ``spec``: description with unit, range, constraints,
    read-only flag (``spec.read_only``: a change needs a restart)."""
    descriptor = ParameterDescriptor(description=spec.full_description,
                                     read_only=spec.read_only)
    if spec.low is not None and spec.high is not None:
        if spec.kind is float and not _is_nan(spec.default):
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high),
                                   step=0.0)]
        elif spec.kind is int:
            descriptor.integer_range = [IntegerRange(
                from_value=int(max(spec.low, -_INT64_MAX)),
                to_value=int(min(spec.high, _INT64_MAX)), step=1)]
    descriptor.additional_constraints = '; '.join(
        c for c in (spec.constraints_text(), extra_constraints) if c)
    if spec.is_float:
        descriptor.dynamic_typing = True
    return descriptor


def _is_nan(value: Any) -> bool:
    return isinstance(value, float) and math.isnan(value)


def declare_spec(node: Node, name: str, spec: ParameterSpec, extra_constraints: str = '') -> None:
    """Declare parameter ``name`` (``spec.name`` or ``<tracker>.<spec.name>``) on ``node``.

    An empty-list default of a float list is declared unset (dynamic typing; ``None`` when
    read), since an empty ROS array has no element type.

    Raises:
        rclpy.exceptions.InvalidParameterValueException: an override outside the range.
        rclpy.exceptions.InvalidParameterTypeException: an override of another static type.
    """
    descriptor = parameter_descriptor(spec, extra_constraints)
    default = spec.ros_default()
    if descriptor.dynamic_typing:
        if isinstance(default, list):
            default = [float(v) for v in default] if default else None
        node.declare_parameter(name, default, descriptor)
    elif spec.kind is list and not default:
        node.declare_parameter(name, _static_type(spec), descriptor)
    else:
        node.declare_parameter(name, default, descriptor)


def take_overrides(node: Node) -> dict[str, Any]:
    """The parameter overrides of ``node`` as plain values, for the core's one check.

    ``node`` must have been built with ``automatically_declare_parameters_from_overrides=True``
    (rclpy's public way to see every override: params files, ``-p``, ``parameter_overrides=``,
    also the names no table knows). Every override but rclpy's own (``use_sim_time``, ...) is
    undeclared again, so that the node declares it from its table with a descriptor (the
    override still applies) or refuses it; rclpy declares ``qos_overrides.*`` itself when the
    topic is created.
    """
    names = node.list_parameters([], 0).names
    values = {}
    for name in names:
        values[name] = python_value(node.get_parameter(name).value, False)
        if name not in ROS_PARAMETERS:
            node.undeclare_parameter(name)
    return values


def wants_help(args: Sequence[str] | None) -> bool:
    """``-h`` / ``--help`` among the node's own arguments (before ``--ros-args``); ``None``:
    ``sys.argv``."""
    argv = list(sys.argv[1:] if args is None else args)
    if '--ros-args' in argv:
        argv = argv[:argv.index('--ros-args')]
    return '-h' in argv or '--help' in argv


def python_value(value: Any, float_kind: bool) -> Any:
    """A parameter value as the core's validators take it.

    ``array.array`` and tuples become lists; for float kinds, integers (not bools) become
    floats, element-wise for lists. Anything else is passed through for the validator to judge.
    """
    if isinstance(value, (array.array, tuple)):
        value = list(value)
    if not float_kind:
        return value
    if type(value) is int:
        return float(value)
    if isinstance(value, list):
        return [float(v) if type(v) is int else v for v in value]
    return value


def read_parameter(node: Node, name: str, float_kind: bool) -> Any:
    """Current value of declared parameter ``name`` (``None`` when unset)."""
    try:
        value = node.get_parameter(name).value
    except ParameterUninitializedException:
        return None
    return python_value(value, float_kind)


def merged_values(current: Mapping[str, Any], changes: Sequence[Parameter],
                  float_kinds: Mapping[str, bool]) -> tuple[dict[str, Any], list[str]]:
    """``current`` with the ``changes`` that concern its keys applied.

    Returns ``(merged, unset)``: the merged dict (``None`` values dropped) and the names the
    changes try to unset (``Parameter.Type.NOT_SET``), which a caller refuses.
    """
    merged = dict(current)
    unset = []
    for p in changes:
        if p.name not in float_kinds:
            continue
        if p.type_ == Parameter.Type.NOT_SET:
            unset.append(p.name)
            continue
        merged[p.name] = python_value(p.value, float_kinds[p.name])
    return {k: v for k, v in merged.items() if v is not None}, unset


__all__ = [
    'declare_spec',
    'merged_values',
    'parameter_descriptor',
    'python_value',
    'read_parameter',
    'take_overrides',
    'wants_help',
]
