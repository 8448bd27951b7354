"""Speed of the 1 kHz loop, measured in one run: time per step of each component, the
experiment's real-time factor with recording, and the hand-written CDR codecs against rclpy's
serializer. Figures only; nothing here asserts a time."""

from __future__ import annotations

import tempfile
import time
import timeit
from pathlib import Path

import numpy as np


def _stats_us(ns: np.ndarray) -> dict:
    us = ns / 1e3
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99))}


def run_benchmark(seconds: float = 10.0, scenario: str = "paper") -> dict:
    from ..core.operator import ScriptedOperator, load_scenario
    from ..core.runner import ClosedLoop
    from ..formats.recording import BagStream, config_yaml_text
    from ..studies.experiment import build_settings

    sc = load_scenario(scenario)
    settings = build_settings(scenario=sc)
    n = int(round(seconds * 1000))
    op = ScriptedOperator(sc)
    loop = ClosedLoop(settings, lambda t: op.wrench(t).copy(), np.array(sc.initial_configuration))
    loop.timings = np.zeros((n, 5), dtype=np.int64)
    with tempfile.TemporaryDirectory() as tmp:
        # As the experiment does: the bag is written by a second process while the loop runs.
        t0 = time.perf_counter()
        stream = BagStream(Path(tmp) / "bag", loop.prefixes, config_yaml_text(settings))
        loop.run(n, on_block=stream.send)
        t_loop = time.perf_counter() - t0
        stream.close()
        t_total = time.perf_counter() - t0
    tm = loop.timings[1:]  # the first step initialises
    names = ("controller", "ekf", "momentum", "plant", "ekf_commanded")
    stats = {name: _stats_us(tm[:, i]) for i, name in enumerate(names)}
    return {
        "codecs": run_codec_benchmark(),
        "simulated_s": seconds,
        "ekf_step_us": stats["ekf"]["median"],
        "ekf_commanded_step_us": stats["ekf_commanded"]["median"],
        "momentum_step_us": stats["momentum"]["median"],
        "controller_step_us": stats["controller"]["median"],
        "plant_step_us": stats["plant"]["median"],
        "p99_us": {k: v["p99"] for k, v in stats.items()},
        "budget_share": {k: v["median"] / 1000.0 for k, v in stats.items()},
        "loop_step_us": t_loop / n * 1e6,
        "realtime_factor_loop": seconds / t_loop,
        "realtime_factor": seconds / t_total,
    }


def _per_message_us(fn, number: int) -> float:
    """Mean time of one call of ``fn`` [us], the best of three runs of ``number`` calls."""
    return 1e6 * min(timeit.repeat(fn, number=number, repeat=3)) / number


def run_codec_benchmark(number: int = 20_000) -> dict:
    """Time per message [us] of what a node does to send or take each 1 kHz message: with
    rclpy (build the message object and ``serialize_message``; ``deserialize_message`` and
    read the fields into arrays) and with the hand-written codec of ``formats.cdr`` (``encode``;
    ``decode``), measured back to back, and their ratio. Both decode rclpy's bytes (what any
    other publisher sends, its padding uninitialised). Empty if rclpy is not installed.

    Args:
        number: messages per measurement.

    Returns:
        {type name: {"encode": {"rclpy_us", "codec_us", "ratio"}, "decode": {...}}}; a type
        without a hand-written decoder (PoseStamped, Clock) has no "decode".
    """
    try:
        from geometry_msgs.msg import PoseStamped, WrenchStamped
        from rclpy.serialization import deserialize_message, serialize_message
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
    except ImportError:
        return {}
    from ..core.conventions import BASE_FRAME, JOINT_NAMES
    from ..formats import cdr

    rng = np.random.default_rng(0)
    q, qd, tau = rng.standard_normal((3, len(JOINT_NAMES)))
    h, pose = rng.standard_normal(6), rng.standard_normal(7)
    stamp = 1_234_567_890_123
    sec, nanosec = divmod(stamp, 1_000_000_000)
    names = list(JOINT_NAMES)

    def joint_state():
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec
        m.name, m.position, m.velocity, m.effort = names, q.tolist(), qd.tolist(), tau.tolist()
        return serialize_message(m)

    def wrench():
        m = WrenchStamped()
        m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec
        m.header.frame_id = BASE_FRAME
        f, t = m.wrench.force, m.wrench.torque
        f.x, f.y, f.z, t.x, t.y, t.z = h.tolist()
        return serialize_message(m)

    def array():
        return serialize_message(Float64MultiArray(data=tau.tolist()))

    def pose_stamped():
        m = PoseStamped()
        m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec
        m.header.frame_id = BASE_FRAME
        p, o = m.pose.position, m.pose.orientation
        p.x, p.y, p.z, o.x, o.y, o.z, o.w = pose.tolist()
        return serialize_message(m)

    def clock():
        m = Clock()
        m.clock.sec, m.clock.nanosec = sec, nanosec
        return serialize_message(m)

    def read_joint_state(data):
        m = deserialize_message(data, JointState)
        return (m.header.stamp, tuple(m.name), np.asarray(m.position), np.asarray(m.velocity),
                np.asarray(m.effort))

    def read_wrench(data):
        m = deserialize_message(data, WrenchStamped)
        f, t = m.wrench.force, m.wrench.torque
        return m.header.stamp, m.header.frame_id, np.array([f.x, f.y, f.z, t.x, t.y, t.z])

    def read_array(data):
        return np.asarray(deserialize_message(data, Float64MultiArray).data)

    js_enc, w_enc = cdr.JointStateEncoder(JOINT_NAMES), cdr.WrenchStampedEncoder(BASE_FRAME)
    a_enc, p_enc = cdr.Float64MultiArrayEncoder(len(tau)), cdr.PoseStampedEncoder(BASE_FRAME)
    js_dec, w_dec = cdr.JointStateDecoder(JOINT_NAMES), cdr.WrenchStampedDecoder(BASE_FRAME)
    a_dec = cdr.Float64MultiArrayDecoder(len(tau))
    cases = {
        "JointState": (joint_state, lambda: js_enc.encode(stamp, q, qd, tau),
                       read_joint_state, js_dec.decode),
        "WrenchStamped": (wrench, lambda: w_enc.encode(stamp, h[:3], h[3:]),
                          read_wrench, w_dec.decode),
        "Float64MultiArray": (array, lambda: a_enc.encode(tau), read_array, a_dec.decode),
        "PoseStamped": (pose_stamped, lambda: p_enc.encode(stamp, pose[:3], pose[3:]),
                        None, None),
        "Clock": (clock, lambda: cdr.encode_clock(stamp), None, None),
    }
    out = {}
    for name, (ros_encode, encode, ros_decode, decode) in cases.items():
        theirs, ours = _per_message_us(ros_encode, number), _per_message_us(encode, number)
        out[name] = {"encode": {"rclpy_us": theirs, "codec_us": ours, "ratio": theirs / ours}}
        if decode is not None:
            data = ros_encode()  # what rclpy (Fast-CDR) sends: its padding uninitialised
            theirs = _per_message_us(lambda f=ros_decode, d=data: f(d), number)
            ours = _per_message_us(lambda f=decode, d=data: f(d), number)
            out[name]["decode"] = {"rclpy_us": theirs, "codec_us": ours, "ratio": theirs / ours}
    return out


def format_codec_benchmark(codecs: dict) -> str:
    """The codec table: per type and direction, rclpy's and the codec's time and their ratio."""
    lines = [(f"{'message':18s} {'':6s} {'rclpy [us]':>10s} {'codec [us]':>10s} "
              f"{'rclpy/codec':>11s}")]
    for name, result in codecs.items():
        for way, r in result.items():
            lines.append(f"{name:18s} {way:6s} {r['rclpy_us']:10.2f} {r['codec_us']:10.2f} "
                         f"{r['ratio']:11.1f}")
    return "\n".join(lines)


def format_benchmark(r: dict) -> str:
    lines = [f"{'component':12s} {'median [us]':>12s} {'p99 [us]':>10s} {'of 1 ms':>8s}"]
    for name, key in (("ekf", "ekf_step_us"), ("ekf_commanded", "ekf_commanded_step_us"),
                      ("momentum", "momentum_step_us"),
                      ("controller", "controller_step_us"), ("plant", "plant_step_us")):
        lines.append(f"{name:12s} {r[key]:12.1f} {r['p99_us'][name]:10.1f} "
                     f"{100 * r['budget_share'][name]:7.1f}%")
    lines.append(f"whole loop step {r['loop_step_us']:.1f} us (all observers, logging)")
    lines.append(f"real-time factor {r['realtime_factor_loop']:.2f} until the loop ends, "
                 f"{r['realtime_factor']:.2f} until the bag is closed ({r['simulated_s']:g} s "
                 f"simulated; the bag is written by a second process during the loop)")
    if r.get("codecs"):
        lines += ["", ("1 kHz messages: rclpy (message object + serialize_message / "
                       "deserialize_message + reading the fields) against the hand-written codec"),
                  format_codec_benchmark(r["codecs"])]
    return "\n".join(lines)
