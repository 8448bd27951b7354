"""The 1 kHz hot path's pieces: the fast CDR decoders (each equal to the general decoder on what
it accepts, and falling back to it on anything else), the diagnostics encoder with a layout,
the compiled quaternion and SPD kernels against their NumPy forms, the log throttle and the
logger that skips rclpy's frame inspection."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core import kernels
from sensorless_impedance.formats import cdr
from sensorless_impedance.core.conventions import BASE_FRAME, JOINT_NAMES
from sensorless_impedance.core.rotations import exp_so3, quaternion_xyzw_from_matrix
from sensorless_impedance.core.safety import JointStateGate, is_spd

RNG = np.random.default_rng(7)


def _same_joint_state(a: cdr.JointStateMsg, b: cdr.JointStateMsg) -> None:
    assert a.stamp_ns == b.stamp_ns and a.frame_id == b.frame_id and a.names == b.names
    for x, y in zip(a[3:], b[3:]):
        np.testing.assert_array_equal(x, y)


def test_joint_state_decoder_fast_path_equals_the_general_decoder():
    dec = cdr.JointStateDecoder(JOINT_NAMES)
    q, qd, tau = RNG.standard_normal((3, 7))
    data = cdr.JointStateEncoder(JOINT_NAMES).encode(-1_700_000_001, q, qd, tau)
    fast = dec.decode(data)
    _same_joint_state(fast, cdr.decode_joint_state(data))
    assert fast.names is dec.names  # the fast path: the gate's name check is an identity test
    # bytes after the message (as a subscriber may get them) change nothing
    _same_joint_state(dec.decode(data + bytes(4)), fast)


@pytest.mark.parametrize("case", ["reordered", "frame", "no_effort", "rclpy"])
def test_joint_state_decoder_reads_every_layout_as_the_general_decoder(case):
    dec = cdr.JointStateDecoder(JOINT_NAMES)
    q, qd, tau = RNG.standard_normal((3, 7))
    if case == "reordered":
        data = cdr.JointStateEncoder(JOINT_NAMES[::-1]).encode(5, q, qd, tau)
    elif case == "frame":
        data = cdr.JointStateEncoder(JOINT_NAMES, "elsewhere").encode(5, q, qd, tau)
    elif case == "no_effort":
        data = cdr.JointStateEncoder(JOINT_NAMES).encode(5, q, qd, None)
    else:  # what a plain rclpy publisher of a JointState message sends
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import JointState

        m = JointState(name=list(JOINT_NAMES), position=q.tolist(), velocity=qd.tolist(),
                       effort=tau.tolist())
        m.header.stamp.nanosec = 5
        data = serialize_message(m)
    got = dec.decode(data)
    _same_joint_state(got, cdr.decode_joint_state(data, strict=False))
    assert got.stamp_ns == 5


def test_malformed_joint_state_is_refused_by_the_gate_with_the_decoder_reason():
    dec = cdr.JointStateDecoder(JOINT_NAMES)
    gate = JointStateGate()
    good = cdr.JointStateEncoder(JOINT_NAMES).encode(1, *RNG.standard_normal((3, 7)))
    assert gate.check_message(dec, good[:40]) is None
    assert gate.rejected["malformed"] == 1 and "truncated" in gate.last_reason
    q, qd, tau = gate.check_message(dec, good)
    assert q.flags.writeable and q.base is None  # a copy, not a view into the message bytes


def test_wrench_and_array_decoders_fast_path_and_fallback():
    h = RNG.standard_normal(6)
    wd = cdr.WrenchStampedDecoder(BASE_FRAME)
    data = cdr.WrenchStampedEncoder(BASE_FRAME).encode(42, h[:3], h[3:])
    m = wd.decode(data)
    assert m.stamp_ns == 42 and m.frame_id == BASE_FRAME
    np.testing.assert_array_equal(np.concatenate((m.force, m.torque)), h)
    other = cdr.WrenchStampedEncoder("tool").encode(43, h[:3], h[3:])
    assert wd.decode(other).frame_id == "tool"  # general decoder: the caller sees the frame
    with pytest.raises(ValueError):
        wd.decode(data[:20])

    ad = cdr.Float64MultiArrayDecoder(7)
    np.testing.assert_array_equal(ad.decode(cdr.Float64MultiArrayEncoder(7).encode(h[:6].tolist()
                                                                                   + [1.0])),
                                  np.append(h, 1.0))
    assert ad.decode(cdr.Float64MultiArrayEncoder(3).encode(h[:3])).size == 3  # caller checks
    with pytest.raises(ValueError):
        ad.decode(b"\x00\x01\x00\x00\x05")
    assert cdr.header_stamp(data) == 42
    with pytest.raises(ValueError):
        cdr.header_stamp(b"\x00\x01")


def test_float64_multi_array_encoder_with_a_layout_reads_in_rclpy():
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    dims = (("innovation_norm_qd,innovation_norm_q,nis", 3, 3),)
    data = cdr.Float64MultiArrayEncoder(3, dims).encode([1.0, 2.0, 3.5])
    msg = deserialize_message(data, Float64MultiArray)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == list(dims)
    assert list(msg.data) == [1.0, 2.0, 3.5]
    decoded = cdr.decode_float64_multi_array(data)  # strict: exactly the CDR bytes
    assert decoded.dims == dims


def test_quaternion_kernel_equals_the_numpy_formula_on_every_branch():
    out = np.zeros(4)
    rotations = [exp_so3(RNG.standard_normal(3) * s) for s in (0.1, 1.0, 3.0) for _ in range(30)]
    rotations += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                  np.diag([-1.0, -1.0, 1.0])]  # trace -1: each diagonal branch
    for R in rotations:
        np.testing.assert_allclose(kernels.quaternion_xyzw(R, out),
                                   quaternion_xyzw_from_matrix(R), atol=1e-15)


def test_spd_kernel_agrees_with_numpy_cholesky():
    A = RNG.standard_normal((28, 28))
    P = A @ A.T + 1e-3 * np.eye(28)
    assert is_spd(P)
    assert not is_spd(-P)
    bad = P.copy()
    bad[3, 5] += 1e-3 * np.abs(P).max()  # not symmetric
    assert not is_spd(bad)
    singular = P.copy()
    singular[:, 0] = singular[0, :] = 0.0
    assert not is_spd(singular)
    nan = P.copy()
    nan[1, 1] = np.nan
    assert not is_spd(nan)
    assert not is_spd(np.ones((2, 3)))


def test_throttle_lets_one_call_through_per_period():
    from sensorless_impedance.nodes.runtime import Throttle

    t = Throttle(60.0)
    assert t() and not t() and not t()
    assert Throttle(0.0)() and Throttle(0.0)()


def test_fast_logger_writes_through_rcutils_with_the_callers_location(capfd, ros_context):
    import rclpy
    from rclpy.logging import LoggingSeverity

    from sensorless_impedance.nodes.runtime import FastLogger

    node = rclpy.create_node("fast_logger_probe", context=ros_context)
    try:
        log = FastLogger(node.get_logger())
        log.warning("tau_ext estimate refused: not finite")
        log.debug("not shown at the default level")
        node.get_logger().set_level(LoggingSeverity.ERROR)
        log.warning("suppressed below ERROR")
        log.error("shown at ERROR")
    finally:
        node.destroy_node()
    err = capfd.readouterr().err
    assert "[WARN]" in err and "[fast_logger_probe]: tau_ext estimate refused: not finite" in err
    assert "not shown" not in err and "suppressed" not in err
    assert "[ERROR]" in err and "shown at ERROR" in err
