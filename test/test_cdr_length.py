"""formats.cdr.message_length: the exact CDR length of a message, found without decoding it."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.formats import cdr
from sensorless_impedance.formats.cdr import MsgType
from sensorless_impedance.core.conventions import JOINT_NAMES

NAMES = JOINT_NAMES
Q = np.linspace(-1.0, 1.0, 7)


def _ours():
    js = cdr.JointStateEncoder(NAMES)
    return [
        (MsgType.JOINT_STATE, js.encode(5, Q, Q, Q)),
        (MsgType.JOINT_STATE, js.encode(5, None, None, Q)),
        (MsgType.JOINT_STATE, js.encode(5, Q, None, None)),
        (MsgType.JOINT_STATE, cdr.JointStateEncoder([]).encode(5, None, None, None)),
        (MsgType.WRENCH_STAMPED, cdr.WrenchStampedEncoder("panda_link0").encode(5, Q[:3], Q[3:6])),
        (MsgType.POSE_STAMPED, cdr.PoseStampedEncoder("").encode(5, Q[:3], Q[3:])),
        (MsgType.FLOAT64_MULTI_ARRAY, cdr.Float64MultiArrayEncoder(21).encode(np.zeros(21))),
        (MsgType.FLOAT64_MULTI_ARRAY, cdr.Float64MultiArrayEncoder(0).encode(np.zeros(0))),
        (MsgType.CLOCK, cdr.encode_clock(5)),
    ]


@pytest.mark.parametrize("msg_type, data", _ours())
def test_length_of_exact_encodings_and_with_trailing_bytes(msg_type, data):
    assert cdr.message_length(msg_type, data) == len(data)
    assert cdr.message_length(msg_type, data + bytes(8)) == len(data)


def test_rclpy_trailing_bytes_are_found():
    serialization = pytest.importorskip("rclpy.serialization")
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    m = JointState()
    m.name = list(NAMES)
    m.effort = Q.tolist()
    data = serialization.serialize_message(m)
    n = cdr.message_length(MsgType.JOINT_STATE, data)
    assert n == len(cdr.JointStateEncoder(NAMES).encode(0, None, None, Q)) < len(data)
    np.testing.assert_array_equal(cdr.decode_joint_state(data[:n], strict=True).effort, Q)
    a = Float64MultiArray()
    a.layout.dim = [MultiArrayDimension(label="abc", size=2, stride=2)]
    a.data = [1.0, 2.0]
    data = serialization.serialize_message(a)
    n = cdr.message_length(MsgType.FLOAT64_MULTI_ARRAY, data)
    decoded = cdr.decode_float64_multi_array(data[:n], strict=True)
    assert decoded.dims == (("abc", 2, 2),) and list(decoded.data) == [1.0, 2.0]


def test_malformed_buffers_are_refused():
    data = cdr.JointStateEncoder(NAMES).encode(5, Q, Q, Q)
    with pytest.raises(ValueError, match="truncated|bad length"):
        cdr.message_length(MsgType.JOINT_STATE, data[:-8])
    with pytest.raises(ValueError, match="encapsulation"):
        cdr.message_length(MsgType.JOINT_STATE, b"\x01\x00\x00\x00" + data[4:])
    with pytest.raises(ValueError, match="unsupported"):
        cdr.message_length("std_msgs/msg/String", data)
