"""The three ROS 2 message types of the project: names, .msg texts and RIHS01 type hashes.

The .msg texts (ROS 2 Kilted) make a bag's ``ros2msg`` schemas without a ROS installation; a unit
test checks them against the installed ``share/``.
"""

from __future__ import annotations

import re

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64 = "std_msgs/msg/Float64"
STRING = "std_msgs/msg/String"
ROS_DISTRO = "kilted"  # the distribution these texts and hashes are from (rosbag2's ROS_DISTRO)

# .msg texts of ROS 2 Kilted (share/<pkg>/msg/<Type>.msg), keyed by the full type name.
MSG_TEXTS = {
    JOINT_STATE: """\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
""",
    "std_msgs/msg/Header": """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
""",
    "builtin_interfaces/msg/Time": """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9).
uint32 nanosec
""",
    FLOAT64: """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

float64 data
""",
    STRING: """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

string data
""",
}
# RIHS01 type hashes (share/<pkg>/msg/<Type>.json, "type_hashes"), ROS 2 Kilted.
TYPE_HASHES = {
    JOINT_STATE: "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    FLOAT64: "RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a",
    STRING: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}

_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string"}


def _full_type(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def message_definition(type_name: str) -> str:
    """The ``ros2msg`` schema text of a type, built as rosbag2's LocalMessageDefinitionSource."""
    seen = set()

    def append(name: str, package: str) -> str:
        text = MSG_TEXTS[_full_type(name)]
        deps = set()
        for match in _MSG_FIELD_TYPE.finditer(text):
            dep = match.group(1)
            if dep in _PRIMITIVES:
                continue
            deps.add(dep if "/" in dep else f"{package}/{dep}")
        for dep in sorted(deps):
            if dep not in seen:
                seen.add(dep)
                text += "\n" + "=" * 80 + "\n" + f"MSG: {dep}\n" + append(dep, dep.split("/")[0])
        return text

    return append(type_name, type_name.split("/")[0])
