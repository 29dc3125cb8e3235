"""Node glue every safeplan node shares (imports rclpy): parameters with ranges, /diagnostics messages."""
from __future__ import annotations

import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from std_msgs.msg import Header

INT64_MIN, INT64_MAX = -2**63, 2**63 - 1
DIAGNOSTICS_TOPIC = "/diagnostics"  # absolute: ROS tools (rqt_robot_monitor, aggregators) read this one
DIAGNOSTICS_DEPTH = 10


def describe(default, description: str, read_only: bool = False, limits=None, constraints: str = "") -> ParameterDescriptor:
    """A descriptor; ``limits`` (low, high), None for no bound, becomes an integer_range or a
    floating_point_range by the default's type (both closed: an open end is ``constraints``' and the
    node's validation's to state and refuse)."""
    descriptor = ParameterDescriptor(description=description, read_only=read_only, additional_constraints=constraints)
    if limits is not None:
        low, high = limits
        if isinstance(default, float):
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=-math.inf if low is None else float(low), to_value=math.inf if high is None else float(high))]
        else:
            descriptor.integer_range = [IntegerRange(
                from_value=INT64_MIN if low is None else int(low), to_value=INT64_MAX if high is None else int(high))]
    return descriptor


def declare(node, name: str, default, description: str, read_only: bool = False, limits=None, constraints: str = ""):
    """``node.declare_parameter`` with ``describe``'s descriptor. An override rclpy refuses (outside
    the range, wrong type) is a ValueError naming the parameter, so start-up fails with one line."""
    try:
        return node.declare_parameter(name, default, describe(default, description, read_only, limits, constraints))
    except (InvalidParameterValueException, InvalidParameterTypeException) as error:
        raise ValueError(str(error)) from None  # one line that names the parameter


def hardware_id(node) -> str:
    """The ``hardware_id`` parameter, or the node's namespace ('robot0'), or 'safeplan' at the root."""
    return node.get_parameter("hardware_id").value or node.get_namespace().strip("/") or "safeplan"


def diagnostic_array(node, name: str, warn: bool, message: str, values: dict) -> DiagnosticArray:
    """One DiagnosticStatus (OK or WARN) stamped with the node's clock; ``values`` become string key-values."""
    status = DiagnosticStatus(level=DiagnosticStatus.WARN if warn else DiagnosticStatus.OK, name=name,
                              message=message, hardware_id=hardware_id(node),
                              values=[KeyValue(key=key, value=str(value)) for key, value in values.items()])
    return DiagnosticArray(header=Header(stamp=node.get_clock().now().to_msg()), status=[status])
