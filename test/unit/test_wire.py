"""The hot topics' wire codec (``wire.cdr.JointStateWire``) against rclpy's serialization."""

import numpy as np
import pytest

from deltasync_ros.wire.cdr import JointStateWire, stamp_ns


def test_wire_encoding_is_rclpy_serialization():
    """Our JointState bytes deserialize with rclpy, and we read rclpy's (padding aside)."""
    serialization = pytest.importorskip("rclpy.serialization")
    deserialize_message, serialize_message = (serialization.deserialize_message,
                                              serialization.serialize_message)
    JointState = pytest.importorskip("sensor_msgs.msg").JointState

    rng = np.random.default_rng(0)
    for _trial in range(300):
        names = [f"n{j}" * int(rng.integers(1, 4)) for j in range(int(rng.integers(1, 9)))]
        k = int(rng.integers(0, 10 ** int(rng.integers(1, 8))))
        stamp = stamp_ns(k * 0.01)
        values = rng.standard_normal(len(names)) * 10.0 ** rng.integers(-300, 300)
        wire = JointStateWire(names)
        data = wire.encode(k, stamp, values)
        msg = deserialize_message(data, JointState)
        assert msg.header.frame_id == f"k={k}" and list(msg.name) == names
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp, 10**9)
        assert np.array_equal(np.array(msg.position), values)
        assert np.array_equal(wire.take_step(data, k, stamp), values)
        assert wire.take_step(data, k + 1, stamp) is None
        frame, got_stamp, got = wire.decode(serialize_message(msg))
        assert (frame, got_stamp) == (f"k={k}", stamp) and np.array_equal(got, values)
        hello = deserialize_message(wire.hello(), JointState)
        assert hello.header.frame_id == "hello" and list(hello.name) == names
        assert wire.decode(wire.hello())[2] is None


def test_velocity_wire_is_rclpy_serialization():
    """hold first: the velocity field carries the derivatives, readable both ways by rclpy."""
    serialization = pytest.importorskip("rclpy.serialization")
    deserialize_message, serialize_message = (serialization.deserialize_message,
                                              serialization.serialize_message)
    JointState = pytest.importorskip("sensor_msgs.msg").JointState
    from deltasync_ros.wire.cdr import WireError, encode_joint_state

    rng = np.random.default_rng(1)
    for _trial in range(200):
        names = [f"y{j}" * int(rng.integers(1, 4)) for j in range(int(rng.integers(1, 9)))]
        k = int(rng.integers(0, 10 ** int(rng.integers(1, 8))))
        stamp = stamp_ns(k * 0.01)
        values, rates = rng.standard_normal((2, len(names))) * 10.0 ** rng.integers(-30, 30)
        wire = JointStateWire(names, velocity=True)
        data = wire.encode(k, stamp, values, rates)
        assert data == encode_joint_state(stamp, names, values, f"k={k}", velocity=rates)
        msg = deserialize_message(data, JointState)
        assert np.array_equal(np.array(msg.position), values)
        assert np.array_equal(np.array(msg.velocity), rates) and len(msg.effort) == 0
        both = np.concatenate([values, rates])
        assert np.array_equal(wire.take_step(data, k, stamp), both)
        assert wire.take_step(data, k + 1, stamp) is None
        frame, got_stamp, got = wire.decode(serialize_message(msg))
        assert (frame, got_stamp) == (f"k={k}", stamp) and np.array_equal(got, both)
        assert wire.decode(wire.hello())[2] is None
    # a sample without velocities on a topic that carries them is refused, and vice versa
    plain = JointStateWire(["y1", "y2"]).encode(3, stamp_ns(0.03), [1.0, 2.0])
    wire = JointStateWire(["y1", "y2"], velocity=True)
    assert wire.take_step(plain, 3, stamp_ns(0.03)) is None
    with pytest.raises(WireError, match="0 velocities, expected 2"):
        wire.decode(plain)
    with pytest.raises(WireError, match="velocity"):
        wire.encode(3, stamp_ns(0.03), [1.0, 2.0])
    with pytest.raises(WireError, match="velocity"):
        JointStateWire(["y1"]).encode(3, stamp_ns(0.03), [1.0], [0.5])
