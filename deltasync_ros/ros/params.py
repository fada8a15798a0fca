"""Node parameters and options shared by the runtime nodes: declared typed, validated once."""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from deltasync_ros.errors import InputError


class ParameterError(InputError):
    """A node parameter that is missing, of the wrong type or out of range."""


def node_options() -> dict:
    """Node options of the runtime nodes: no parameter, logger or type services, no rosout.

    Each service is two more DDS endpoints per node to discover; with a hundred nodes that is
    most of the discovery traffic, and nothing here needs them.
    """
    return {"start_parameter_services": False, "enable_rosout": False,
            "parameter_overrides": [Parameter("start_type_description_service", value=False)]}


def check_overrides(node: Node, declared) -> None:
    """Refuse parameters given to the node that it does not declare (typos)."""
    allowed = set(declared) | {"use_sim_time", "start_type_description_service"}
    unknown = sorted(set(node._parameter_overrides) - allowed)
    if unknown:
        raise ParameterError(f"{node.get_name()}: unknown parameter {unknown[0]!r}; expected one "
                             f"of {', '.join(sorted(declared))}")


def declare(node: Node, name: str, kind: int, default=None):
    """Declare a typed parameter; arrays default to empty (ROS cannot type an empty [])."""
    descriptor = ParameterDescriptor(type=kind)
    if default is None:
        descriptor.dynamic_typing = True
        node.declare_parameter(name, None, descriptor)
    else:
        node.declare_parameter(name, default, descriptor)
    return node.get_parameter(name).value
