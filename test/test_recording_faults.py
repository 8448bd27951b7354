"""Recording under faults: a killed writer leaves a readable bag; a failed write is reported."""

from __future__ import annotations

import pytest
from rosgraph_utils import FaultyController, params_of, spin_until

from sensorless_impedance.core.conventions import DT, Topics
from sensorless_impedance.nodes.panda_sim import PandaSim

NS = int(round(DT * 1e9))

_KILLED_WRITER = """
import sys, time
from sensorless_impedance.formats.bag import BagWriter
from sensorless_impedance.formats.cdr import MsgType, encode_clock
bag = BagWriter(sys.argv[1], chunk_size=4096)
bag.add_topic("/clock", MsgType.CLOCK)
for k in range(5000):
    bag.write("/clock", encode_clock(k * 1000000), k * 1000000)
print("written", flush=True)
time.sleep(60)
"""


def test_bag_of_a_killed_writer_is_readable_up_to_the_last_chunk(tmp_path):
    import signal
    import subprocess
    import sys

    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    from rosbags.typesys import Stores, get_typestore

    jazzy = get_typestore(Stores.ROS2_JAZZY)  # an independent decoder

    def decode_clock(data: bytes) -> int:
        clock = jazzy.deserialize_cdr(data, "rosgraph_msgs/msg/Clock").clock
        return clock.sec * 1_000_000_000 + clock.nanosec

    bag = tmp_path / "bag"
    p = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(bag)],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "written"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    (path,) = bag.glob("*.mcap")
    stamps = []
    with open(path, "rb") as f:
        with pytest.raises(Exception) as truncated:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    stamps.append(decode_clock(bytes(record.data)))
    assert type(truncated.value).__name__ == "EndOfFile"  # no summary, no footer: cut short
    # Every complete chunk is read: the messages are a prefix of what was written, all but the
    # last chunk or two (in the writer's buffers when it was killed).
    assert len(stamps) >= 4500
    assert stamps == [k * 1000000 for k in range(len(stamps))]


def test_recorder_killed_leaves_a_bag_readable_up_to_the_last_chunk(ros_domain, tmp_path):
    """bringup with the recorder (4 KiB chunks) SIGKILLed mid-run: mcap's stream reader reads
    the joint states of every chunk that reached the disk, in order."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    from rosbags.typesys import Stores, get_typestore

    from sensorless_impedance.core.resources import config_dir

    jazzy = get_typestore(Stores.ROS2_JAZZY)  # an independent decoder

    exe = Path(sys.executable).parent / "bringup"
    if not exe.is_file():
        pytest.skip(f"{exe} is not installed")
    bag = tmp_path / "bag"
    p = subprocess.Popen([str(exe), "--no-momentum", "--record", str(bag), "--ros-args",
                          "--params-file", str(config_dir() / "panda.yaml"),
                          "-p", "panda_sim:scenario:=none", "-p", "recorder:chunk_size:=4096"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         env=os.environ.copy())
    try:
        deadline = time.monotonic() + 60.0
        path = bag / "bag_0.mcap"
        while not (path.exists() and path.stat().st_size > 300_000):
            assert p.poll() is None and time.monotonic() < deadline, "the bag does not grow"
            time.sleep(0.05)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    channels, stamps = {}, []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and channels[record.channel_id] == \
                        Topics.JOINT_STATES:
                    stamp = jazzy.deserialize_cdr(bytes(record.data),
                                                  "sensor_msgs/msg/JointState").header.stamp
                    stamps.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
        except Exception as e:
            assert type(e).__name__ == "EndOfFile", e
    assert len(stamps) > 100
    assert stamps == [k * NS for k in range(len(stamps))]


def test_recorder_reports_messages_it_could_not_write(ros_context, executor, nodes, tmp_path):
    from sensorless_impedance.nodes.recorder import Recorder

    sim = PandaSim(context=ros_context, parameter_overrides=params_of(
        scenario="none", duration=300 * DT, lockstep_observers=[""]))
    fake = FaultyController(ros_context, lambda k: [0.0] * 7)
    recorder = Recorder(context=ros_context, output=tmp_path / "bag",
                        parameter_overrides=params_of(topics=[Topics.JOINT_STATES]))
    write = recorder.bag.write
    calls = []

    def failing_write(topic, data, t_ns):
        calls.append(t_ns)
        if len(calls) % 10 == 0:
            raise OSError(28, "No space left on device")
        write(topic, data, t_ns)

    recorder.bag.write = failing_write
    nodes.add(sim, fake, recorder)
    assert spin_until(executor, lambda: sim.loop.done and len(calls) == 300, timeout_s=60.0)
    assert recorder.failed == {Topics.JOINT_STATES: 30}
    assert recorder.counts[Topics.JOINT_STATES] == 270
    recorder.close()
    assert "30 not recorded" in recorder.summary()
    assert "No space left on device" in recorder.writer.last_errors[Topics.JOINT_STATES]
