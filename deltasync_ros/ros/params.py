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


def parse_groups(text: str, n_agents: int, where: str) -> list:
    """The agents of each agent process: "1,2,3;4,5" or "1-3;4,5" -> [[1, 2, 3], [4, 5]];
    "" -> one each.

    The groups must partition 1..N: they name the batched topics (``topics.group_prefix``)."""
    if not text.strip():
        return [[i] for i in range(1, n_agents + 1)]
    groups = []
    try:
        for part in text.split(";"):
            ids = []
            for item in part.split(","):
                first, dash, last = item.strip().partition("-")
                ids.extend(range(int(first), int(last) + 1) if dash else [int(first)])
            groups.append(sorted(ids))
    except ValueError:
        raise ParameterError(f"{where}: groups: expected ids like 1,2;3-5, found "
                             f"{_shorten(text)!r}") from None
    flat = sorted(i for g in groups for i in g)
    if flat != list(range(1, n_agents + 1)):
        raise ParameterError(f"{where}: groups: expected a partition of 1..{n_agents}, found "
                             f"{_shorten(text)!r}")
    return groups


def parse_host_agents(text: str, n_agents: int, where: str) -> list:
    """The ``host_agents`` parameter of a run across hosts: the agents of this process's host,
    "1-50" or "1,2,5-9" -> [1, 2, 5, 6, 7, 8, 9] (sorted, distinct, in 1..N); "" -> []."""
    if not text.strip():
        return []
    try:
        ids = []
        for item in text.split(","):
            first, dash, last = item.strip().partition("-")
            ids.extend(range(int(first), int(last) + 1) if dash else [int(first)])
    except ValueError:
        raise ParameterError(f"{where}: host_agents: expected ids like 1-50, found "
                             f"{_shorten(text)!r}") from None
    if len(set(ids)) != len(ids) or not all(1 <= i <= n_agents for i in ids):
        raise ParameterError(f"{where}: host_agents: expected distinct ids in 1..{n_agents}, "
                             f"found {_shorten(text)!r}")
    return sorted(ids)


def format_groups(groups) -> str:
    """The ``groups`` parameter of a layout, runs of ids as a-b: [[1, 2, 3], [4, 5]] -> "1-3;4-5".
    """
    parts = []
    for group in groups:
        ids, runs, start = sorted(group), [], None
        for prev, cur in zip(ids, ids[1:] + [None], strict=True):
            start = prev if start is None else start
            if cur is None or cur != prev + 1:
                runs.append(str(start) if start == prev else f"{start}-{prev}")
                start = None
        parts.append(",".join(runs))
    return ";".join(parts)


def _shorten(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[:limit] + "..."
