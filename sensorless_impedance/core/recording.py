"""Write a closed-loop run (:class:`.runner.RunLog`) as a rosbag2 MCAP bag, with the topics of
the ROS graph (see :class:`.conventions.Topics`). Every message computed from joint-state
sample k carries that sample's stamp (simulated time), which is also its log time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .bag import CONFIG_KEY, CONFIG_RECORD, BagWriter
from .cdr import Float64MultiArrayEncoder, JointStateEncoder, MsgType, WrenchStampedEncoder
from .conventions import BASE_FRAME, JOINT_NAMES, Topics
from .runner import RunLog


def write_run_bag(log: RunLog, directory: str | Path, config_yaml: str = "",
                  compression: str = "zstd") -> dict[str, int]:
    """Write ``log`` to the bag directory; returns the message count per topic."""
    js = JointStateEncoder(JOINT_NAMES, "")
    wr = WrenchStampedEncoder(BASE_FRAME)
    arr7 = Float64MultiArrayEncoder(7)
    arr21 = Float64MultiArrayEncoder(21)
    meta = {CONFIG_RECORD: {CONFIG_KEY: config_yaml}} if config_yaml else None
    with BagWriter(directory, compression=compression, metadata=meta) as bag:
        bag.add_topic(Topics.JOINT_STATES, MsgType.JOINT_STATE)
        bag.add_topic(Topics.EFFORT_COMMAND, MsgType.FLOAT64_MULTI_ARRAY)
        bag.add_topic(Topics.REFERENCE, MsgType.FLOAT64_MULTI_ARRAY)
        bag.add_topic(Topics.TRUTH_TORQUES, MsgType.JOINT_STATE)
        bag.add_topic(Topics.TRUTH_WRENCH, MsgType.WRENCH_STAMPED)
        for prefix in log.estimates:
            bag.add_topic(Topics.estimate_torques(prefix), MsgType.JOINT_STATE)
            bag.add_topic(Topics.estimate_wrench(prefix), MsgType.WRENCH_STAMPED)
        est = [(Topics.estimate_torques(p), Topics.estimate_wrench(p), tau, w)
               for p, (tau, w) in log.estimates.items()]
        write = bag.write
        for i in range(log.n):
            t = int(log.stamp_ns[i])
            write(Topics.JOINT_STATES, js.encode(t, log.q[i], log.qd[i], log.effort[i]), t)
            write(Topics.EFFORT_COMMAND, arr7.encode(log.command[i]), t)
            write(Topics.REFERENCE, arr21.encode(log.reference[i]), t)
            write(Topics.TRUTH_TORQUES, js.encode(t, None, None, log.truth_tau[i]), t)
            tw = log.truth_wrench[i]
            write(Topics.TRUTH_WRENCH, wr.encode(t, tw[:3], tw[3:]), t)
            for topic_tau, topic_w, tau, w in est:
                write(topic_tau, js.encode(t, None, None, tau[i]), t)
                write(topic_w, wr.encode(t, w[i, :3], w[i, 3:]), t)
        counts = dict(bag.counts)
    return counts


def config_yaml_text(settings) -> str:
    """The run's configuration as YAML (read back by the analysis, e.g. controller.stiffness)."""
    import yaml

    from .params import to_dict

    data = {
        "controller": to_dict(settings.controller),
        "ekf": to_dict(settings.ekf),
        "momentum": to_dict(settings.momentum),
        "plant": to_dict(settings.plant),
        "wrench_source": settings.wrench_source,
        "momentum_sweep": list(settings.momentum_sweep),
    }

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, np.generic):
            return v.item()
        return v

    return yaml.safe_dump(plain(data), sort_keys=False)
