"""Write a closed-loop run (:class:`.runner.RunLog`) as a rosbag2 MCAP bag, with the topics of
the ROS graph (see :class:`.conventions.Topics`). Every message computed from joint-state
sample k carries that sample's stamp (simulated time), which is also its log time.

:class:`BagStream` writes the bag in a second process while the loop runs, fed block by block,
so that encoding and writing use a second core instead of delaying the loop.
"""

from __future__ import annotations

import pickle
import struct
import subprocess
import sys
from dataclasses import fields
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..core.conventions import BASE_FRAME, JOINT_NAMES, Topics
from .bag import CONFIG_KEY, CONFIG_RECORD, BagWriter
from .cdr import Float64MultiArrayEncoder, JointStateEncoder, MsgType, WrenchStampedEncoder

_LEN = struct.Struct("<Q")


class RunBagWriter:
    """A bag with the run topics; ``write_rows(rows)`` appends a block of samples.

    Args:
        directory: the bag directory (created; refused if not empty).
        prefixes: observer prefix -> whether its wrench topic is written.
        config_yaml: the run's configuration, stored as an MCAP metadata record.
    """

    def __init__(self, directory: str | Path, prefixes: dict, config_yaml: str = "",
                 compression: str = "zstd"):
        self._js = JointStateEncoder(JOINT_NAMES, "")
        self._wr = WrenchStampedEncoder(BASE_FRAME)
        self._arr7 = Float64MultiArrayEncoder(7)
        self._arr21 = Float64MultiArrayEncoder(21)
        meta = {CONFIG_RECORD: {CONFIG_KEY: config_yaml}} if config_yaml else None
        self.bag = BagWriter(directory, compression=compression, metadata=meta)
        b = self.bag
        b.add_topic(Topics.JOINT_STATES, MsgType.JOINT_STATE)
        b.add_topic(Topics.EFFORT_COMMAND, MsgType.FLOAT64_MULTI_ARRAY)
        b.add_topic(Topics.REFERENCE, MsgType.FLOAT64_MULTI_ARRAY)
        b.add_topic(Topics.TRUTH_TORQUES, MsgType.JOINT_STATE)
        b.add_topic(Topics.TRUTH_WRENCH, MsgType.WRENCH_STAMPED)
        self.prefixes = dict(prefixes)
        for prefix, has_wrench in self.prefixes.items():
            b.add_topic(Topics.estimate_torques(prefix), MsgType.JOINT_STATE)
            if has_wrench:
                b.add_topic(Topics.estimate_wrench(prefix), MsgType.WRENCH_STAMPED)

    def write_rows(self, rows) -> None:
        """Append the samples of ``rows`` (a RunLog or its block)."""
        write, js, wr = self.bag.write, self._js, self._wr
        arr7, arr21 = self._arr7, self._arr21
        est = [(Topics.estimate_torques(p), Topics.estimate_wrench(p), tau, w)
               for p, (tau, w) in rows.estimates.items()]
        for i in range(rows.n):
            t = int(rows.stamp_ns[i])
            write(Topics.JOINT_STATES, js.encode(t, rows.q[i], rows.qd[i], rows.effort[i]), t)
            write(Topics.EFFORT_COMMAND, arr7.encode(rows.command[i]), t)
            write(Topics.REFERENCE, arr21.encode(rows.reference[i]), t)
            write(Topics.TRUTH_TORQUES, js.encode(t, None, None, rows.truth_tau[i]), t)
            tw = rows.truth_wrench[i]
            write(Topics.TRUTH_WRENCH, wr.encode(t, tw[:3], tw[3:]), t)
            for topic_tau, topic_w, tau, w in est:
                write(topic_tau, js.encode(t, None, None, tau[i]), t)
                if w is not None:
                    write(topic_w, wr.encode(t, w[i, :3], w[i, 3:]), t)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (e.g. the reflex that stopped the run)."""
        self.bag.add_metadata(name, data)

    def close(self) -> dict[str, int]:
        self.bag.close()
        return dict(self.bag.counts)


def write_run_bag(log, directory: str | Path, config_yaml: str = "",
                  compression: str = "zstd") -> dict[str, int]:
    """Write a whole RunLog to a bag directory; returns the message count per topic."""
    prefixes = {p: w is not None for p, (_, w) in log.estimates.items()}
    writer = RunBagWriter(directory, prefixes, config_yaml, compression)
    try:
        writer.write_rows(log)
    finally:
        counts = writer.close()
    return counts


def _read_exact(stream, n: int) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise EOFError("the parent closed the stream mid-message")
    return data


def stream_main() -> int:
    """Child process of :class:`BagStream`: read the set-up and the blocks from stdin
    (length-prefixed pickles; a ``("metadata", name, data)`` tuple is a metadata record), write
    them, and print the counts as one pickle on stdout."""
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    writer = None
    try:
        while True:
            (size,) = _LEN.unpack(_read_exact(stdin, _LEN.size))
            item = pickle.loads(_read_exact(stdin, size))
            if item is None:
                break
            if writer is None:
                writer = RunBagWriter(*item)
            elif isinstance(item, tuple) and item[0] == "metadata":
                writer.add_metadata(*item[1:])
            else:
                writer.write_rows(item)
        result = ("ok", writer.close() if writer is not None else {})
    except BaseException as e:  # reported to the parent, which raises it
        result = ("error", f"{type(e).__name__}: {e}")
    stdout.write(pickle.dumps(result))
    stdout.flush()
    return 0 if result[0] == "ok" else 1


class BagStream:
    """Writes a run's bag in a separate process; ``send(rows)`` per block, ``close()`` at the end.

    The writer is a child Python process (``python -m sensorless_impedance.formats.recording``)
    fed through a pipe, so the loop only pays for pickling a block; no multiprocessing
    start-method or ``__main__`` guard is involved.
    """

    def __init__(self, directory: str | Path, prefixes: dict, config_yaml: str = "",
                 compression: str = "zstd"):
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "sensorless_impedance.formats.recording"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._send((str(directory), dict(prefixes), config_yaml, compression))

    def _send(self, item) -> None:
        data = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._proc.stdin.write(_LEN.pack(len(data)))
            self._proc.stdin.write(data)
        except BrokenPipeError:
            self.close()  # raises the child's error
            raise

    def send(self, rows) -> None:
        """Queue a block of rows (a RunLog block) for writing. It travels as a plain namespace
        of arrays, so the writer process imports no simulation code."""
        self._send(SimpleNamespace(**{f.name: getattr(rows, f.name) for f in fields(rows)}))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Queue an MCAP metadata record (string keys and values) for the bag."""
        self._send(("metadata", name, dict(data)))

    def close(self) -> dict[str, int]:
        """Wait for the writer; returns the counts per topic or raises what went wrong."""
        try:
            self._send_end()
        finally:
            out, _ = self._proc.communicate()
        try:
            status, payload = pickle.loads(out)
        except Exception:
            raise RuntimeError(f"bag writer process died (exit code {self._proc.returncode})") \
                from None
        if status != "ok":
            raise RuntimeError(f"bag writer process failed: {payload}")
        return payload

    def _send_end(self) -> None:
        if self._proc.stdin.closed:
            return
        try:
            data = pickle.dumps(None)
            self._proc.stdin.write(_LEN.pack(len(data)) + data)
            self._proc.stdin.flush()
        except BrokenPipeError:
            pass


def config_yaml_text(settings) -> str:
    """The run's configuration as YAML (read back by the analysis, e.g. controller.stiffness)."""
    import yaml

    from ..core.params import to_dict

    data = {
        "controller": to_dict(settings.controller),
        "ekf": to_dict(settings.ekf),
        "ekf_commanded": to_dict(settings.ekf_commanded),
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


if __name__ == "__main__":
    sys.exit(stream_main())
