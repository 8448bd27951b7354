"""Observers on recorded data: replay a bag's /joint_states through an observer.

    sensorless-impedance observe BAG --observer NAME [--calibration FILE] --out BAG2

Any bag in this package's format qualifies, a simulated run or a real robot's log converted to
it: ``/joint_states`` with q [rad], qd [rad/s] and effort = the torque applied to the joints
over the period before the sample [Nm] (:mod:`..core.conventions`, docs/recording.md).
Observers:

- ``ekf_commanded_torque`` (:mod:`.core.ekf_commanded`): needs only the joint states;
- ``momentum`` (:mod:`.core.momentum_observer`): the same, with the gain ``k_o``;
- ``ekf`` (the paper's, :mod:`.core.ekf`): also needs ``/impedance_controller/reference``
  (its input) and the controller's PID gains (from the bag's run configuration, else the
  defaults); with a calibration also the controller's compensation switches.

The observer's parameters come from the bag's run configuration (metadata record
``sensorless_impedance``) where it has them, else from the params file (default
config/panda.yaml); ``calibration`` overrides theirs. The output bag holds the input topics
and the ground truth copied message for message (when present), and the estimate under the
observer's topic prefix (:data:`.core.conventions.OBSERVER_PREFIX`), each estimate stamped with
its joint-state sample's header stamp and log time, so ``analyze`` and ``calibrate`` work on it.

A replay reads only the observer's input topics (:func:`input_topics`, decoded in bulk by
:func:`.formats.bag.read_bag`) and runs the observer through the core's pipeline over the whole
recording (:meth:`.core.observer_pipeline.ObserverPipeline.run`, the numbers of one
``step`` a sample); the copied topics are moved as undecoded bytes
(:func:`.formats.bag.raw_messages`).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from ..core.config_file import YAML_LOADER
from ..core.conventions import BASE_FRAME, JOINT_NAMES, Topics
from ..core.observer_pipeline import ObserverPipeline
from ..core.observers import OBSERVERS as REGISTRY
from ..core.observers import REFERENCE, make_observer, observer_entry
from ..core.params import make_config
from ..core.series import ArraySeries, JointStateSeries
from ..formats.bag import CONFIG_KEY, CONFIG_RECORD, BagWriter, raw_messages, read_bag
from ..formats.cdr import JointStateEncoder, MsgType, WrenchStampedEncoder
from ..formats.interfaces import is_installed

OBSERVERS = tuple(REGISTRY)
#: Topics copied from the input bag when present (inputs and ground truth).
COPIED_TOPICS = (Topics.JOINT_STATES, Topics.EFFORT_COMMAND, Topics.REFERENCE,
                 Topics.CURRENT_POSE, Topics.EQUILIBRIUM_POSE, Topics.TRUTH_TORQUES,
                 Topics.TRUTH_WRENCH, Topics.CLOCK)


def run_config(metadata: dict) -> dict:
    """The run configuration stored in a bag (``{}`` when absent or unreadable)."""
    text = (metadata or {}).get(CONFIG_RECORD, {}).get(CONFIG_KEY)
    if not text:
        return {}
    try:
        data = yaml.load(text, Loader=YAML_LOADER)
    except yaml.YAMLError:
        return {}
    return data if isinstance(data, dict) else {}


def joint_arrays(js: JointStateSeries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, qd, effort) (N, 7) in URDF joint order; ValueError naming what is missing."""
    missing = [n for n in JOINT_NAMES if n not in js.names]
    if missing:
        raise ValueError(f"{Topics.JOINT_STATES} lacks joints {missing} (has {list(js.names)})")
    index = [list(js.names).index(n) for n in JOINT_NAMES]
    out = []
    for field, unit in (("position", "q"), ("velocity", "qd"), ("effort", "effort")):
        a = np.asarray(getattr(js, field), dtype=float)[:, index]
        if not np.all(np.isfinite(a)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0])
            raise ValueError(f"{Topics.JOINT_STATES}: {unit} is missing or not finite at message "
                             f"{bad} (the observers need q, qd and effort in every message)")
        out.append(a)
    return out[0], out[1], out[2]


def _period(stamp_ns: np.ndarray) -> float:
    if stamp_ns.size < 2:
        raise ValueError(f"{Topics.JOINT_STATES}: need at least 2 samples, got {stamp_ns.size}")
    d = np.diff(stamp_ns)
    if np.any(d <= 0):
        raise ValueError(f"{Topics.JOINT_STATES}: header stamps are not strictly increasing")
    return float(np.median(d)) * 1e-9


def _joint_state_input(bag, what: str):
    """(series, q, qd, effort (N, 7), stamp_ns (N,), median period [s]) of a bag's /joint_states;
    ValueError naming the topic if it is missing, empty or not increasing."""
    js = bag.topics.get(Topics.JOINT_STATES)
    if not isinstance(js, JointStateSeries) or len(js.stamp_ns) == 0:
        raise ValueError(f"bag: no {Topics.JOINT_STATES} (sensor_msgs/JointState) {what}")
    q, qd, effort = joint_arrays(js)
    stamp = np.asarray(js.stamp_ns, dtype=np.int64)
    return js, q, qd, effort, stamp, _period(stamp)


def _observer_config(group: str, config: dict, params: dict, calibration: str | None):
    """The observer's config: the bag's values where present, else the params file's."""
    values = dict(params.get(group, {}))
    stored = config.get(group)
    if isinstance(stored, dict):
        values.update({k: (tuple(v) if isinstance(v, list) else v) for k, v in stored.items()})
    if calibration is not None:
        values["calibration"] = str(calibration)
    return make_config(group, values, where=f"{group} (bag configuration / params file)")


def replay_arrays(bag):
    """(series, q, qd, effort (N, 7), stamp_ns (N,), median period [s]) of a bag's joint states
    (:func:`joint_arrays`); ValueError naming what is missing."""
    return _joint_state_input(bag, "to replay")


def observer_values(bag, group: str, params_file: str | Path | None = None,
                    calibration: str | None = None) -> dict:
    """The configured values of ``group`` (an observer group or 'controller') for a replay of
    ``bag``: the bag's run configuration where it has them, else the params file's (default
    config/panda.yaml), validated; vectors as tuples."""
    from ..core.config_file import load_params_file
    from ..core.params import to_dict
    from ..core.resources import default_params_file

    config = run_config(bag.metadata)
    path = Path(params_file) if params_file is not None else default_params_file()
    params = load_params_file(path) if path is not None else {}
    if group == "controller":
        return to_dict(make_config("controller", _stored(config.get("controller"),
                                                         params.get("controller"))))
    return to_dict(_observer_config(group, config, params, calibration))


def estimate(bag, observer: str, *, calibration: str | None = None,
             params_file: str | Path | None = None, k_o: float | None = None) -> dict:
    """Run ``observer`` over a bag's joint states.

    Args:
        bag: a :class:`.core.series.Bag` or a path.
        observer: one of :data:`OBSERVERS`.
        calibration: calibration file for the observer's model (overrides the bag's).
        params_file: parameters where the bag has no run configuration (default config/panda.yaml).
        k_o: momentum observer gain [1/s] (all joints), instead of the configured one.

    Returns:
        ``{"prefix", "stamp_ns" (N,), "log_time_ns" (N,), "tau" (N, 7) [Nm], "wrench" (N, 6),
        "dt" [s], "notes": [str]}``.
    """
    from ..core.config_file import load_params_file
    from ..core.resources import default_params_file

    entry = observer_entry(observer)  # ValueError naming the choices
    if isinstance(bag, (str, Path)):
        bag = read_inputs(bag, observer)
    js, q, qd, effort, stamp, dt = _joint_state_input(bag, "to replay")
    notes = []
    jitter = np.abs(np.diff(stamp) * 1e-9 - dt).max()
    if jitter > 0.05 * dt:
        notes.append(f"sample period varies by up to {jitter * 1e3:.3f} ms around {dt * 1e3:.3f} "
                     f"ms; the observer assumes a constant period")
    config = run_config(bag.metadata)
    path = Path(params_file) if params_file is not None else default_params_file()
    params = load_params_file(path) if path is not None else {}
    if not config:
        notes.append("bag has no run configuration: observer parameters from "
                     f"{path if path is not None else 'the defaults'}")
    cfg = _observer_config(entry.group, config, params, calibration)
    prefix = entry.prefix
    if k_o is not None and hasattr(cfg, "k_o"):  # an observer with a gain k_o [1/s]
        cfg = replace(cfg, k_o=np.full(7, float(k_o)))
        prefix = f"{prefix}_ko{k_o:g}"
    u = ctrl = None
    if entry.input == REFERENCE:
        u = references(bag, js, observer)
        ctrl = make_config("controller",
                           _stored(config.get("controller"), params.get("controller")))
    pipeline = ObserverPipeline(make_observer(observer, cfg, dt, controller=ctrl))
    tau, wrench = pipeline.run(q, qd, effort, u)
    if pipeline.faults:
        notes.append(f"observer faults {pipeline.faults.summary()}")
    return {"prefix": prefix, "stamp_ns": stamp, "log_time_ns": np.asarray(js.log_time_ns),
            "tau": tau, "wrench": wrench, "dt": dt, "notes": notes}


def input_topics(observer: str) -> tuple[str, ...]:
    """The topics ``observer`` replays: the joint states, and the reference for the observers
    whose input it is."""
    entry = observer_entry(observer)
    return (Topics.JOINT_STATES, *((Topics.REFERENCE,) if entry.input == REFERENCE else ()))


def read_inputs(path: str | Path, observer: str):
    """The bag at ``path`` with only :func:`input_topics` decoded (those it has; the others are
    listed in its ``types``), plus the ground truth's torques if present (for the tuner)."""
    from ..formats.bag import topic_types

    types = topic_types(path)
    wanted = [t for t in (*input_topics(observer), Topics.TRUTH_TORQUES) if t in types]
    return read_bag(path, topics=wanted)


def references(bag, js: JointStateSeries, observer: str) -> np.ndarray:
    """The reference (N, 21) logged with each joint-state sample; ValueError if there is none."""
    ref = bag.topics.get(Topics.REFERENCE)
    if not isinstance(ref, ArraySeries) or ref.data.shape[1:] != (21,):
        raise ValueError(f"observer {observer!r} needs {Topics.REFERENCE} "
                         f"(qd_d, q_d, int q_d: 21 values per sample), which this bag lacks; "
                         f"use one of {[n for n, e in REGISTRY.items() if e.input != REFERENCE]}")
    where = {int(t): i for i, t in enumerate(ref.log_time_ns)}
    rows = [where.get(int(t)) for t in js.log_time_ns]
    if any(r is None for r in rows):
        missing = sum(r is None for r in rows)
        raise ValueError(f"{Topics.REFERENCE}: {missing} joint-state samples have no reference "
                         f"with the same log time")
    return ref.data[np.array(rows)]


def _stored(stored, fallback) -> dict:
    values = dict(fallback or {})
    if isinstance(stored, dict):
        values.update({k: (tuple(v) if isinstance(v, list) else v) for k, v in stored.items()})
    return values


def observe_bag(bag_path: str | Path, observer: str, out: str | Path, *,
                calibration: str | None = None, params_file: str | Path | None = None,
                k_o: float | None = None) -> dict:
    """Replay ``bag_path`` through ``observer`` and write the bag ``out`` (see the module
    docstring). Returns ``{"prefix", "samples", "counts": {topic: n}, "notes": [...]}``."""
    bag_path = Path(bag_path)
    bag = read_inputs(bag_path, observer)
    result = estimate(bag, observer, calibration=calibration, params_file=params_file, k_o=k_o)
    prefix = result["prefix"]
    out = Path(out)
    metadata = {}
    stored = bag.metadata.get(CONFIG_RECORD, {})
    record = {k: v for k, v in stored.items() if isinstance(v, str)}
    record["observe"] = yaml.safe_dump({"source_bag": str(bag_path), "observer": observer,
                                        "calibration": calibration or "",
                                        "prefix": prefix}, sort_keys=False)
    metadata[CONFIG_RECORD] = record
    present = [t for t in COPIED_TOPICS if t in bag.types]
    raw = raw_messages(bag_path, present)
    notes = list(result["notes"])
    with BagWriter(out, metadata=metadata) as writer:
        types = {}
        for topic in present:
            msg_type = bag.types[topic]
            if not is_installed(msg_type):
                notes.append(f"{topic} ({msg_type}) not copied: its definition is not installed")
                continue
            writer.add_topic(topic, msg_type)
            types[topic] = msg_type
        t_tau, t_w = Topics.estimate_torques(prefix), Topics.estimate_wrench(prefix)
        writer.add_topic(t_tau, MsgType.JOINT_STATE)
        writer.add_topic(t_w, MsgType.WRENCH_STAMPED)
        js_enc = JointStateEncoder(JOINT_NAMES, "")
        w_enc = WrenchStampedEncoder(BASE_FRAME)
        estimates = [(int(result["log_time_ns"][k]), k) for k in range(len(result["stamp_ns"]))]
        # Merge the copied messages and the estimates in log-time order.
        i = 0
        for log_time, k in estimates:
            while i < len(raw) and raw[i][1] <= log_time:
                topic, lt, pt, data = raw[i]
                if topic in types:
                    writer.write(topic, data, lt, pt)
                i += 1
            stamp = int(result["stamp_ns"][k])
            writer.write(t_tau, js_enc.encode(stamp, None, None, result["tau"][k]), log_time)
            w = result["wrench"][k]
            writer.write(t_w, w_enc.encode(stamp, w[:3], w[3:]), log_time)
        for topic, lt, pt, data in raw[i:]:
            if topic in types:
                writer.write(topic, data, lt, pt)
    counts = writer.counts
    return {"prefix": prefix, "samples": len(result["stamp_ns"]), "counts": counts,
            "dt_ms": result["dt"] * 1e3, "notes": notes,
            "rms": [float(math.sqrt(v)) for v in np.mean(result["tau"] ** 2, axis=0)]}


# --------------------------------------------------------------------------------------------------
# Calibration from a free-motion bag
# --------------------------------------------------------------------------------------------------
#: Largest |ground-truth tau_ext| [Nm] tolerated in a "free-motion" recording before warning.
CONTACT_WARN_NM = 0.5


def calibrate_bag(bag_path: str | Path, out: str | Path, *, level: str = "auto",
                  armature=None, cutoff_hz: float = 10.0, params_file: str | Path | None = None):
    """Fit a calibration (:mod:`.core.identification`) on a free-motion bag and save it.

    The nominal model's armature is the bag's configured observer armature (``momentum``
    section of its run configuration, else the params file), unless ``armature`` is given.
    Returns the :class:`.core.identification.CalibrationResult` (its ``notes`` say what was
    assumed).
    """
    from ..core.calibration import save_calibration
    from ..core.config_file import load_params_file
    from ..core.identification import calibrate, prepare
    from ..core.resources import default_params_file

    bag = read_bag(bag_path)
    _, q, qd, effort, stamp, _ = _joint_state_input(bag, "to calibrate from")
    notes = []
    truth = bag.topics.get(Topics.TRUTH_TORQUES)
    if isinstance(truth, JointStateSeries) and len(truth.stamp_ns):
        peak = float(np.nanmax(np.abs(truth.effort)))
        if peak > CONTACT_WARN_NM:
            notes.append(f"the ground truth has |tau_ext| up to {peak:.2f} Nm: this is not a "
                         f"free-motion recording, the fit absorbs those torques")
    if armature is None:
        config = run_config(bag.metadata)
        stored = config.get("momentum", {}) if isinstance(config.get("momentum"), dict) else {}
        if "armature" in stored:
            armature = stored["armature"]
        else:
            path = Path(params_file) if params_file is not None else default_params_file()
            params = load_params_file(path) if path is not None else {}
            armature = make_config("momentum", params.get("momentum")).armature
    data = prepare((stamp - stamp[0]) * 1e-9, q, qd, effort, cutoff_hz=cutoff_hz)
    result = calibrate(data, level=level, armature=armature)
    result.notes = notes + result.notes
    fit = dict(result.calibration.fit)
    fit["source_bag"] = str(bag_path)
    fit["cutoff_hz"] = cutoff_hz
    result.calibration = replace(result.calibration, fit=fit)
    save_calibration(result.calibration, out)
    return result
