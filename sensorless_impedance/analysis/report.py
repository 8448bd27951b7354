"""Offline analysis of a recording: estimate errors and delays, compliance during holds, figures.

:func:`analyze_bag` turns a :class:`~sensorless_impedance.core.series.Bag` (or a bag path) into a
JSON-serializable dict of metrics and, given an output folder, writes ``metrics.json`` and the
figures named in :data:`FIGURES`; :func:`format_table` renders the dict as plain text for a CLI.

Observers are found by their topics ``/<prefix>/external_joint_torques`` (any prefix but
``panda_sim``, which is the simulator's ground truth). Signs follow
:mod:`sensorless_impedance.core.conventions`: every torque is ``tau_ext``, the torque the
environment applies to the joints, and every wrench the one the environment applies at the TCP,
base frame.
Times in the result are seconds from the first sample of the reference series (``t0_ns``): the
ground-truth torques when present, else ``/joint_states``, else the first observer. ``null`` in the
JSON marks an undefined value (e.g. the nRMSE of a joint whose true torque is constant).
The bag of an experiment stopped by a reflex (its ``reflex`` metadata record) has no metrics:
:func:`analyze_bag` raises :class:`.core.reflex.Reflex` with its reason.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..core import metrics
from ..core.conventions import JOINT_NAMES, Topics
from ..core.series import Bag, JointStateSeries, WrenchSeries
from ..formats.bag import REFLEX_RECORD

#: Stiffness used when the bag's configuration has none: [N/m] x3, [Nm/rad] x3.
DEFAULT_STIFFNESS = (2000.0, 2000.0, 2000.0, 100.0, 100.0, 100.0)
WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
FIGURES = ("fig2_joint_torques.png", "fig3_wrench.png", "compliance.png", "errors.png")

_ESTIMATE_TOPIC = re.compile(r"^/([^/]+)/external_joint_torques$")
_TRUTH_PREFIX = "panda_sim"
_METADATA_NAME = "sensorless_impedance"
_PLOT_POINTS = 4000  # most samples drawn per line
_DPI = 120
_TRACE_MARGIN_S = 0.5  # pose trace drawn before the baseline and after the release [s]


# --------------------------------------------------------------------------------------------------
# Reading the bag
# --------------------------------------------------------------------------------------------------
def discover_observers(topics) -> list[str]:
    """Sorted prefixes of the ``/<prefix>/external_joint_torques`` topics, ground truth excluded."""
    prefixes = []
    for topic, series in topics.items():
        match = _ESTIMATE_TOPIC.match(topic)
        if match and match.group(1) != _TRUTH_PREFIX and isinstance(series, JointStateSeries):
            prefixes.append(match.group(1))
    return sorted(prefixes)


def analysed_topics(types) -> list[str]:
    """The topics of a bag (names, or topic -> type) that :func:`analyze_bag` reads: the ground
    truth, the joint states and every observer's estimate topics."""
    wanted = {Topics.TRUTH_TORQUES, Topics.TRUTH_WRENCH, Topics.JOINT_STATES}
    for topic in types:
        match = _ESTIMATE_TOPIC.match(topic)
        if match and match.group(1) != _TRUTH_PREFIX:
            wanted.update((topic, Topics.estimate_wrench(match.group(1))))
    return sorted(t for t in types if t in wanted)


def read_analysed_topics(path) -> Bag:
    """The bag at ``path`` with only :func:`analysed_topics` decoded (every topic is still
    listed in its ``types`` and ``counts``)."""
    from ..formats.bag import read_bag, topic_types

    return read_bag(path, topics=analysed_topics(topic_types(path)))


def stiffness_from_metadata(metadata: dict) -> tuple[np.ndarray, str]:
    """The impedance stiffness (6,) of a run and where it came from.

    Reads ``controller.stiffness`` of the YAML text
    ``metadata["sensorless_impedance"]["config_yaml"]``; falls back to :data:`DEFAULT_STIFFNESS`
    when it is absent or not 6 positive numbers, and says why in the returned source string.
    """
    config = (metadata or {}).get(_METADATA_NAME, {}).get("config_yaml")
    if config is None:
        return np.array(DEFAULT_STIFFNESS), "default (bag metadata has no config_yaml)"
    try:
        config = yaml.safe_load(config) if isinstance(config, str) else config
    except yaml.YAMLError as exc:
        return np.array(DEFAULT_STIFFNESS), (
            f"default (config_yaml does not parse: {exc.__class__.__name__})"
        )
    value = config.get("controller", {}).get("stiffness") if isinstance(config, dict) else None
    if not isinstance(value, dict) and value is not None:
        try:
            stiffness = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            stiffness = np.empty(0)
        if stiffness.shape == (6,) and np.all(np.isfinite(stiffness)) and np.all(stiffness > 0):
            return stiffness, "config: controller.stiffness"
        return np.array(DEFAULT_STIFFNESS), (
            f"default (controller.stiffness is not 6 positive numbers: {value!r})"
        )
    return np.array(DEFAULT_STIFFNESS), "default (config has no controller.stiffness)"


def _urdf_order(names) -> list[str]:
    """Names in URDF joint order, names unknown to the URDF after them in their given order."""
    return [n for n in JOINT_NAMES if n in names] + [n for n in names if n not in JOINT_NAMES]


def _columns(series: JointStateSeries, names, field_name: str) -> np.ndarray:
    """(N, len(names)) columns of ``series.<field_name>`` picked by joint name."""
    index = [list(series.names).index(n) for n in names]
    return np.asarray(getattr(series, field_name), dtype=float)[:, index]


def _seconds(stamp_ns, t0_ns: int) -> np.ndarray:
    return (np.asarray(stamp_ns, dtype=np.int64) - t0_ns) * 1e-9


def _uniform(stamp_ns: np.ndarray, *signals: np.ndarray) -> tuple[float, list[np.ndarray], bool]:
    """Period [s] and the signals on a uniform grid (resampled linearly only where stamps have
    gaps)."""
    period_ns = int(np.median(np.diff(stamp_ns)))
    if np.all(np.diff(stamp_ns) == period_ns):
        return period_ns * 1e-9, list(signals), False
    grid = np.arange(stamp_ns[0], stamp_ns[-1] + 1, period_ns)
    resampled = [
        np.column_stack([np.interp(grid, stamp_ns, s[:, j]) for j in range(s.shape[1])])
        for s in signals
    ]
    return period_ns * 1e-9, resampled, True


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------
@dataclass
class _Analysis:
    """What the figures need besides the result dict."""

    t0_ns: int
    truth: JointStateSeries | None
    truth_wrench: WrenchSeries | None
    estimates: dict
    estimate_wrenches: dict
    joints: list
    holds: list = field(default_factory=list)
    compliance: list = field(default_factory=list)
    # per hold: (t [s], displacement along u [mm or mrad]) or None
    traces: list = field(default_factory=list)
    result: dict = field(default_factory=dict)


def _signed_max_abs(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite[np.argmax(np.abs(finite))]) if finite.size else math.nan


def _errors(truth: JointStateSeries, est: JointStateSeries, max_lag_s: float) -> dict:
    joints = [n for n in _urdf_order(truth.names) if n in est.names]
    out = {"missing_joints": [n for n in _urdf_order(truth.names) if n not in est.names]}
    stamp, y, x = _align_efforts(truth, est, joints)
    out["aligned_samples"] = int(stamp.size)
    if stamp.size < 3 or not joints:
        out["error"] = (
            "fewer than 3 header stamps (or no joint names) in common with the ground truth"
        )
        return out
    dt, (xu, yu), resampled = _uniform(stamp, x, y)
    if resampled:
        out["delay_resampled"] = True
    err, nerr, peak = metrics.rmse(x, y), metrics.nrmse(x, y), metrics.peak_error(x, y)
    delay = metrics.delay_ms(xu, yu, dt, max_lag_s)
    out["joints"] = {
        n: {"rmse": err[j], "nrmse": nerr[j], "delay_ms": delay[j], "peak": peak[j]}
        for j, n in enumerate(joints)
    }
    out["mean_rmse"] = float(np.mean(err))
    out["max_nrmse"] = float(np.nanmax(nerr)) if np.any(np.isfinite(nerr)) else math.nan
    out["max_delay_ms"] = _signed_max_abs(delay)
    return out


def _align_efforts(truth: JointStateSeries, est: JointStateSeries, joints) -> tuple:
    """``(stamp_ns, truth_effort, est_effort)`` of the common header stamps, columns ordered as
    ``joints``."""
    return metrics.align_by_stamp(
        truth.stamp_ns,
        _columns(truth, joints, "effort"),
        est.stamp_ns,
        _columns(est, joints, "effort"),
    )


def _wrench_errors(truth: WrenchSeries, est: WrenchSeries) -> dict | None:
    _, y, x = metrics.align_by_stamp(truth.stamp_ns, truth.wrench, est.stamp_ns, est.wrench)
    if x.shape[0] == 0:
        return None
    return dict(zip(WRENCH_AXES, metrics.rmse(x, y), strict=True))


def _statistics(columns: np.ndarray, names) -> dict:
    stats = metrics.estimate_statistics(columns)
    return {n: {key: stats[key][j] for key in ("rms", "mean", "peak")} for j, n in enumerate(names)}


def _default_fk():
    from ..core.robot_model import RobotModel

    return RobotModel().forward_kinematics


def _compliance(an: _Analysis, bag: Bag, fk, stiffness, settle_s, baseline_s, notes) -> None:
    """Fill ``an.compliance`` and ``an.traces`` from the measured joint positions."""
    js = bag.topics.get(Topics.JOINT_STATES)
    missing = [n for n in JOINT_NAMES if not isinstance(js, JointStateSeries) or n not in js.names]
    if missing:
        notes.append(f"compliance not measured: {Topics.JOINT_STATES} missing or lacks {missing}")
        empty = np.empty(0)
        an.compliance = metrics.compliance_during_holds(
            empty, np.empty((0, 3)), np.empty((0, 3, 3)), an.holds, stiffness, settle_s, baseline_s
        )
        an.traces = [None] * len(an.holds)
        return
    t = _seconds(js.stamp_ns, an.t0_ns)
    needed = np.zeros(t.shape, dtype=bool)
    for h in an.holds:  # forward kinematics only where a hold needs it
        first = (h.t_onset if h.t_onset is not None else h.t_start) - baseline_s - _TRACE_MARGIN_S
        last = (h.t_release if h.t_release is not None else h.t_end) + _TRACE_MARGIN_S
        needed |= (t >= first) & (t <= last)
    index = np.flatnonzero(needed)
    q = _columns(js, JOINT_NAMES, "position")[index]
    fk = fk if fk is not None else _default_fk()
    p = np.empty((index.size, 3))
    R = np.empty((index.size, 3, 3))
    for k, qk in enumerate(q):
        p[k], R[k] = fk(qk)
    t = t[index]
    an.compliance = metrics.compliance_during_holds(
        t, p, R, an.holds, stiffness, settle_s, baseline_s
    )

    for h, c in zip(an.holds, an.compliance, strict=True):
        first = c["baseline_window"][0] if np.isfinite(c["baseline_window"][0]) else h.t_start
        last = (h.t_release if h.t_release is not None else h.t_end) + _TRACE_MARGIN_S
        window = np.flatnonzero((t >= first - _TRACE_MARGIN_S) & (t <= last))
        if not np.all(np.isfinite(c["p_base"])) or window.size == 0:
            an.traces.append(None)
            continue
        window = window[:: max(1, math.ceil(window.size / _PLOT_POINTS))]
        u = c["direction"]
        if h.kind == "twist":
            along = [metrics.so3_log(R[k] @ c["R_base"].T) @ u[3:] for k in window]
        else:
            along = (p[window] - c["p_base"]) @ u[:3]
        an.traces.append((t[window], 1e3 * np.asarray(along)))


def _hold_entry(index: int, hold: metrics.Hold, comp: dict) -> dict:
    entry = {"index": index, "kind": hold.kind, "t_release": hold.t_release}
    for key in (
        "t_start", "t_end", "t_onset", "wrench", "expected", "actual", "direction",
        "expected_along", "actual_along", "ratio", "error_pct", "ratio_translation",
        "ratio_rotation", "baseline_window", "settled_window", "samples_baseline",
        "samples_settled", "note",
    ):  # fmt: skip
        entry[key] = comp[key]
    return entry


def _jsonable(value):
    """Plain Python types for ``json``: numpy to float/int/list, non-finite floats to ``None``."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def analyze_bag(
    bag,
    out_dir=None,
    fk=None,
    *,
    settle_s: float = 1.0,
    baseline_s: float = 0.5,
    max_lag_s: float = 0.2,
    min_hold_s: float = 1.5,
    hold_tol=metrics.HOLD_TOL,
) -> dict:
    """Metrics of every observer of a recording, and the compliance during the operator's holds.

    Args:
        bag: a :class:`~sensorless_impedance.core.series.Bag`, or a path read with
            :func:`sensorless_impedance.formats.bag.read_bag`.
        out_dir: if given, folder (created) for ``metrics.json`` and the PNG figures of
            :data:`FIGURES`.
        fk: ``fk(q (7,) [rad]) -> (p (3,) [m], R (3, 3))``, the TCP pose in the base frame; default
            ``RobotModel().forward_kinematics`` (built only if a hold needs it).
        settle_s, baseline_s: windows of :func:`metrics.compliance_during_holds` [s].
        max_lag_s: lag range of :func:`metrics.delay_ms` [s].
        min_hold_s, hold_tol: of :func:`metrics.detect_holds` (``hold_tol`` = (force [N],
            torque [Nm])).

    Returns:
        ``{"ground_truth": bool, "t0_ns", "duration_s", "samples", "observers": {prefix: ...},
        "holds": [...], "stiffness": [6], "stiffness_source": str, "notes": [str],
        "files": [...]}``.
        With ground truth each observer has ``"joints": {name: {"rmse" [Nm], "nrmse", "delay_ms",
        "peak" [Nm]}}``, ``"mean_rmse"`` [Nm] (over joints), ``"max_nrmse"`` (over joints with a
        defined nRMSE), ``"max_delay_ms"`` (the delay of largest magnitude, signed),
        ``"wrench_rmse": {"fx".."fz" [N], "tx".."tz" [Nm]}`` (``None`` without wrench topics),
        ``"aligned_samples"`` and ``"missing_joints"``. Without ground truth each has
        ``"joints": {name: {"rms", "mean", "peak"}}`` [Nm] and ``"wrench": {axis: {...}}``.
        Each hold is a dict of :func:`metrics.compliance_during_holds` (arrays as lists).

    Raises:
        Reflex: the bag is of a run that a reflex stopped (written by the experiment with a
            ``reflex`` metadata record): its samples end where the run diverged.
    """
    if isinstance(bag, (str, os.PathLike)):
        bag = read_analysed_topics(bag)
    if not isinstance(bag, Bag):
        raise ValueError(f"bag: expected a series.Bag or a path, got {type(bag).__name__}")
    if REFLEX_RECORD in bag.metadata:  # the experiment stopped early: no metrics to give
        from ..core.reflex import Reflex

        raise Reflex.from_record(bag.metadata[REFLEX_RECORD])
    topics = bag.topics
    truth = topics.get(Topics.TRUTH_TORQUES)
    truth = truth if isinstance(truth, JointStateSeries) and len(truth.stamp_ns) else None
    truth_wrench = topics.get(Topics.TRUTH_WRENCH)
    truth_wrench = (
        truth_wrench
        if isinstance(truth_wrench, WrenchSeries) and len(truth_wrench.stamp_ns)
        else None
    )
    prefixes = discover_observers(topics)
    estimates = {p: topics[Topics.estimate_torques(p)] for p in prefixes}
    estimate_wrenches = {
        p: topics[Topics.estimate_wrench(p)]
        for p in prefixes
        if isinstance(topics.get(Topics.estimate_wrench(p)), WrenchSeries)
    }

    joint_states = topics.get(Topics.JOINT_STATES)
    candidates = [truth, joint_states, *estimates.values()]
    reference = next(
        (s for s in candidates if isinstance(s, JointStateSeries) and len(s.stamp_ns)), None
    )
    if reference is None:
        raise ValueError(
            "bag: no ground-truth torques, joint states or observer estimates to analyse"
        )
    stamps = np.asarray(reference.stamp_ns, dtype=np.int64)
    t0 = int(stamps.min())
    notes: list[str] = []
    if truth is None:
        notes.append(f"no ground truth ({Topics.TRUTH_TORQUES}): statistics of the estimates only")
    if not prefixes:
        notes.append("no observer topics /<prefix>/external_joint_torques")

    if truth is not None:
        joints = _urdf_order(truth.names)
    else:
        joints = _urdf_order(
            list(dict.fromkeys(n for est in estimates.values() for n in est.names))
        )
    an = _Analysis(t0, truth, truth_wrench, estimates, estimate_wrenches, joints)

    observers = {}
    for prefix, est in estimates.items():
        if len(est.stamp_ns) == 0:
            entry = {"error": "no samples"}
        elif truth is not None:
            entry = _errors(truth, est, max_lag_s)
            entry["wrench_rmse"] = (
                _wrench_errors(truth_wrench, estimate_wrenches[prefix])
                if truth_wrench is not None and prefix in estimate_wrenches
                else None
            )
        else:
            names = _urdf_order(est.names)
            entry = {
                "samples": len(est.stamp_ns),
                "joints": _statistics(_columns(est, names, "effort"), names),
            }
            if prefix in estimate_wrenches:
                w_stats = metrics.estimate_statistics(estimate_wrenches[prefix].wrench)
                entry["wrench"] = {
                    a: {k: w_stats[k][i] for k in w_stats} for i, a in enumerate(WRENCH_AXES)
                }
        observers[prefix] = entry

    stiffness, stiffness_source = stiffness_from_metadata(bag.metadata)
    if truth_wrench is not None:
        an.holds = metrics.detect_holds(
            _seconds(truth_wrench.stamp_ns, t0),
            truth_wrench.wrench,
            min_duration=min_hold_s,
            tol=hold_tol,
        )
        if an.holds:
            _compliance(an, bag, fk, stiffness, settle_s, baseline_s, notes)
    else:
        notes.append(f"no {Topics.TRUTH_WRENCH}: holds and compliance not evaluated")

    an.result = _jsonable(
        {
            "ground_truth": truth is not None,
            "t0_ns": t0,
            "duration_s": (int(stamps.max()) - t0) * 1e-9,
            "samples": int(stamps.size),
            "observers": observers,
            "holds": [
                _hold_entry(i + 1, h, c)
                for i, (h, c) in enumerate(zip(an.holds, an.compliance, strict=True))
            ],
            "stiffness": stiffness,
            "stiffness_source": stiffness_source,
            "notes": notes,
        }
    )
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        files = [str(out_dir / name) for name in ("metrics.json", *FIGURES)]
        an.result["files"] = files
        _write_figures(an, out_dir)
        with open(out_dir / "metrics.json", "w", encoding="utf-8") as f:
            json.dump(an.result, f, indent=2)
    return an.result


# --------------------------------------------------------------------------------------------------
# Figures (object-oriented matplotlib on the Agg canvas: no pyplot state, no display)
# --------------------------------------------------------------------------------------------------
def _wrench_label(wrench, kind: str) -> str:
    """The loaded axes of a hold's wrench, e.g. ``fz=-10 N``: the force (push), the torque (twist)
    or both (mixed), components above 1 % of that part's largest."""
    w = np.asarray(wrench, dtype=float)
    parts = []
    for part, unit, shown in (
        (range(0, 3), "N", kind != "twist"),
        (range(3, 6), "Nm", kind != "push"),
    ):
        largest = max(abs(w[i]) for i in part)
        if shown:
            parts += [
                f"{WRENCH_AXES[i]}={w[i]:+.3g} {unit}" for i in part if abs(w[i]) > 0.01 * largest
            ]
    return " ".join(parts)


def new_figure(figsize):
    """A matplotlib Figure of ``figsize`` (width, height) [inch] on the Agg canvas, constrained
    layout: no pyplot state, no display needed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _decimated(t: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    step = max(1, math.ceil(len(t) / _PLOT_POINTS))
    return t[::step], x[::step]


def _observer_styles(an: _Analysis) -> dict:
    """A colour per observer (in name order) and a drawing order putting the most accurate on
    top."""
    observers = an.result.get("observers", {})
    rank = sorted(an.estimates, key=lambda p: -(observers.get(p, {}).get("mean_rmse") or 0.0))
    return {p: {"color": f"C{i % 10}", "lw": 0.9, "alpha": 0.85, "zorder": 2 + rank.index(p)}
            for i, p in enumerate(an.estimates)}


def _plotted(an: _Analysis) -> list[str]:
    """Observers drawn in the time-series figures: the K_O sweep of the momentum observer
    (prefixes ``momentum_observer_ko<K>``) only appears in the error chart and the tables."""
    main = [p for p in an.estimates if not re.fullmatch(r"momentum_observer_ko[0-9.e+-]+", p)]
    return main or list(an.estimates)


# zorder 1: under the estimates
_TRUTH_STYLE = {"color": "black", "lw": 2.4, "alpha": 0.55, "label": "ground truth", "zorder": 1}


def _message_panel(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", wrap=True, transform=ax.transAxes)
    ax.set_axis_off()


def _plot_joint_torques(an: _Analysis, path: Path) -> None:
    n = max(1, len(an.joints))
    rows = math.ceil((n + 1) / 2)
    fig = new_figure((12, 2.4 * rows))
    axes = fig.subplots(rows, 2, sharex=True, squeeze=False).ravel()
    styles = _observer_styles(an)
    for j, name in enumerate(an.joints):
        ax = axes[j]
        if an.truth is not None:
            ax.plot(
                *_decimated(
                    _seconds(an.truth.stamp_ns, an.t0_ns),
                    _columns(an.truth, [name], "effort")[:, 0],
                ),
                **_TRUTH_STYLE,
            )
        for prefix in _plotted(an):
            est = an.estimates[prefix]
            if name in est.names:
                t, x = _decimated(
                    _seconds(est.stamp_ns, an.t0_ns), _columns(est, [name], "effort")[:, 0]
                )
                ax.plot(t, x, label=prefix, **styles[prefix])
        ax.set_title(name)
        ax.set_ylabel(r"$\tau_{ext}$ [Nm]")
        ax.grid(True, alpha=0.3)
    for ax in axes[len(an.joints) :]:
        ax.set_axis_off()
    for ax in axes[max(0, len(an.joints) - 2) : len(an.joints)]:
        ax.set_xlabel("time [s]")
        ax.tick_params(labelbottom=True)
    if an.joints:
        handles, labels = axes[0].get_legend_handles_labels()
        axes[len(an.joints)].legend(handles, labels, loc="center", fontsize="large", title="signal")
    fig.suptitle(
        "External joint torques: ground truth vs estimates (torque the environment applies)"
    )
    fig.savefig(path)


def _plot_wrench(an: _Analysis, path: Path) -> None:
    fig = new_figure((12, 8))
    axes = fig.subplots(3, 2, sharex=True)
    styles = _observer_styles(an)
    units = ["N"] * 3 + ["Nm"] * 3
    for i, axis_name in enumerate(WRENCH_AXES):
        ax = axes[i % 3, i // 3]
        if an.truth_wrench is not None:
            ax.plot(
                *_decimated(
                    _seconds(an.truth_wrench.stamp_ns, an.t0_ns), an.truth_wrench.wrench[:, i]
                ),
                **_TRUTH_STYLE,
            )
        for prefix, est in an.estimate_wrenches.items():
            ax.plot(
                *_decimated(_seconds(est.stamp_ns, an.t0_ns), est.wrench[:, i]),
                label=prefix,
                **styles[prefix],
            )
        ax.set_title(axis_name)
        ax.set_ylabel(f"{axis_name} [{units[i]}]")
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(loc="best", fontsize="small")
    else:
        _message_panel(axes[0, 0], "no wrench topics in this recording")
    fig.suptitle("External wrench at the TCP, base frame: ground truth vs estimates")
    fig.savefig(path)


def _plot_compliance(an: _Analysis, path: Path) -> None:
    n = len(an.holds)
    cols = min(3, max(1, n))
    rows = max(1, math.ceil(n / cols))
    fig = new_figure((max(8.0, 4.5 * cols), 3.2 * rows + 0.6))
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    if n == 0:
        reason = (
            "no holds detected in the ground-truth wrench"
            if an.truth_wrench is not None
            else f"no ground-truth wrench ({Topics.TRUTH_WRENCH}): no holds"
        )
        _message_panel(axes[0], reason)
    for k, (hold, comp) in enumerate(zip(an.holds, an.compliance, strict=True)):
        ax = axes[k]
        trace = an.traces[k] if k < len(an.traces) else None
        twist = hold.kind == "twist"
        unit = "mrad" if twist else "mm"
        ratio = comp["ratio"]
        ratio_text = f"ratio {ratio:.3f}" if np.isfinite(ratio) else "ratio n/a"
        ax.set_title(
            f"hold {k + 1}: {hold.kind} {_wrench_label(hold.wrench, hold.kind)}\n{ratio_text}",
            fontsize="medium",
        )
        if trace is None:
            _message_panel(ax, comp["note"] or "no pose samples")
            continue
        ax.plot(
            trace[0], trace[1], color="C0", lw=1.2, label="TCP displacement (measured q, FK)"
        )
        expected = 1e3 * comp["expected_along"] if np.isfinite(comp["expected_along"]) else None
        if expected is not None:
            ax.axhline(
                expected, color="C3", ls="--", lw=1.2, label="expected: F/K (push), tau/K (twist)"
            )
        ax.axvspan(*comp["settled_window"], color="C2", alpha=0.15, label="settled window")
        if np.all(np.isfinite(comp["baseline_window"])):
            ax.axvspan(*comp["baseline_window"], color="0.5", alpha=0.2, label="baseline window")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(
            f"{'rotation' if twist else 'displacement'} along the "
            f"{'torque' if twist else 'force'} [{unit}]"
        )
        ax.grid(True, alpha=0.3)
    for ax in axes[max(1, n) :]:
        ax.set_axis_off()
    # The grid may have more axes than holds (the spare ones are switched off): pair only the
    # axes that show a hold with its trace.
    drawn = [ax for ax, trace in zip(axes, an.traces, strict=False) if trace is not None]
    if drawn:
        fig.legend(
            *drawn[0].get_legend_handles_labels(),
            loc="outside lower center",
            ncols=4,
            fontsize="small",
        )
    fig.suptitle("Compliance during holds: measured TCP displacement vs the stiffness law")
    fig.savefig(path)


def _plot_errors(an: _Analysis, path: Path) -> None:
    observers = an.result["observers"]
    prefixes = [p for p in observers if "joints" in observers[p]]
    truth = an.result["ground_truth"]
    fig = new_figure((13, 4.2) if truth else (8, 4.2))
    axes = fig.subplots(
        1, 3 if truth else 1, squeeze=False, width_ratios=[2.2, 1, 1] if truth else None
    )[0]
    width = 0.8 / max(1, len(prefixes))
    key = "rmse" if truth else "rms"
    panels = [(axes[0], an.joints, lambda p, n: observers[p]["joints"].get(n, {}).get(key), "[Nm]")]
    if truth:
        panels.append((
            axes[1],
            list(WRENCH_AXES[:3]),
            lambda p, a: (observers[p].get("wrench_rmse") or {}).get(a),
            "[N]",
        ))
        panels.append((
            axes[2],
            list(WRENCH_AXES[3:]),
            lambda p, a: (observers[p].get("wrench_rmse") or {}).get(a),
            "[Nm]",
        ))
    for ax, labels, value, unit in panels:
        x = np.arange(len(labels))
        for i, prefix in enumerate(prefixes):
            heights = [value(prefix, label) for label in labels]
            heights = [np.nan if h is None else h for h in heights]
            ax.bar(
                x + (i - (len(prefixes) - 1) / 2) * width,
                heights,
                width,
                label=prefix,
                color=f"C{i % 10}",
            )
        ax.set_xticks(x, [label.replace("panda_", "") for label in labels])
        ax.set_ylabel(f"{'RMSE' if truth else 'RMS of the estimate'} {unit}")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_title("joint torques" if truth else "joint torque estimates (no ground truth)")
    if truth:
        axes[1].set_title("wrench: force")
        axes[2].set_title("wrench: torque")
    if prefixes:
        axes[0].legend(loc="best", fontsize="small")
    fig.suptitle("Estimation error per observer" if truth else "Size of the estimates per observer")
    fig.savefig(path)


def _write_figures(an: _Analysis, out_dir: Path) -> None:
    _plot_joint_torques(an, out_dir / FIGURES[0])
    _plot_wrench(an, out_dir / FIGURES[1])
    _plot_compliance(an, out_dir / FIGURES[2])
    _plot_errors(an, out_dir / FIGURES[3])


# --------------------------------------------------------------------------------------------------
# Text
# --------------------------------------------------------------------------------------------------
def _num(value, fmt: str, width: int) -> str:
    return ("-" if value is None else format(value, fmt)).rjust(width)


def format_table(result: dict) -> str:
    """Plain-text tables of a result of :func:`analyze_bag`: per observer, then the holds."""
    lines = [
        f"recording: {_num(result.get('duration_s'), '.2f', 0)} s, "
        f"{result.get('samples')} samples, "
        f"ground truth: {'yes' if result.get('ground_truth') else 'no'}"
    ]
    for prefix, obs in result.get("observers", {}).items():
        lines.append("")
        if "error" in obs:
            lines.append(f"{prefix}: {obs['error']}")
            continue
        if result.get("ground_truth"):
            lines.append(
                f"{prefix}  ({obs.get('aligned_samples')} samples aligned with the ground truth)"
            )
            lines.append(
                f"  {'joint':<14}{'RMSE [Nm]':>11}{'nRMSE':>9}{'delay [ms]':>12}{'peak [Nm]':>11}"
            )
            for name, m in obs["joints"].items():
                lines.append(
                    f"  {name:<14}{_num(m['rmse'], '.4f', 11)}{_num(m['nrmse'], '.3f', 9)}"
                    f"{_num(m['delay_ms'], '.1f', 12)}{_num(m['peak'], '.3f', 11)}"
                )
            lines.append(
                f"  mean RMSE {_num(obs.get('mean_rmse'), '.4f', 0)} Nm, "
                f"max nRMSE {_num(obs.get('max_nrmse'), '.3f', 0)}, "
                f"max delay {_num(obs.get('max_delay_ms'), '.1f', 0)} ms"
            )
            if obs.get("missing_joints"):
                lines.append(f"  joints without an estimate: {', '.join(obs['missing_joints'])}")
            wrench = obs.get("wrench_rmse")
            if wrench:
                parts = [
                    f"{a} {_num(wrench.get(a), '.3f', 0)} {'N' if a.startswith('f') else 'Nm'}"
                    for a in WRENCH_AXES
                ]
                lines.append("  wrench RMSE: " + ", ".join(parts))
            else:
                lines.append("  wrench RMSE: - (no wrench estimate or no ground-truth wrench)")
        else:
            lines.append(f"{prefix}  (no ground truth: statistics of the estimate)")
            lines.append(f"  {'joint':<14}{'RMS [Nm]':>11}{'mean [Nm]':>11}{'peak [Nm]':>11}")
            for name, m in obs["joints"].items():
                lines.append(
                    f"  {name:<14}{_num(m['rms'], '.4f', 11)}{_num(m['mean'], '.4f', 11)}"
                    f"{_num(m['peak'], '.3f', 11)}"
                )
    holds = result.get("holds", [])
    lines.append("")
    stiffness = ", ".join(f"{k:g}" for k in result.get("stiffness", []))
    lines.append(
        f"holds: {len(holds)}   stiffness [{stiffness}] ({result.get('stiffness_source')})"
    )
    if holds:
        lines.append(
            f"  {'#':>2} {'kind':<6}{'start [s]':>10}{'end [s]':>9}  {'wrench':<26}"
            f"{'expected':>13}{'actual':>13}{'ratio':>8}{'error [%]':>11}"
        )
        for h in holds:
            twist = h["kind"] == "twist"
            scale, unit = 1e3, ("mrad" if twist else "mm")
            exp = None if h["expected_along"] is None else h["expected_along"] * scale
            act = None if h["actual_along"] is None else h["actual_along"] * scale
            lines.append(
                f"  {h['index']:>2} {h['kind']:<6}{h['t_start']:>10.2f}{h['t_end']:>9.2f}  "
                f"{_wrench_label(h['wrench'], h['kind']):<26}"
                f"{_num(exp, '.3f', 8)} {unit:<4}{_num(act, '.3f', 8)} {unit:<4}"
                f"{_num(h['ratio'], '.3f', 8)}{_num(h['error_pct'], '+.1f', 11)}"
                + (f"   ({h['note']})" if h.get("note") else "")
            )
            if h["kind"] == "mixed":
                lines.append(
                    f"     translation ratio {_num(h['ratio_translation'], '.3f', 0)}, "
                    f"rotation ratio {_num(h['ratio_rotation'], '.3f', 0)}"
                )
    for note in result.get("notes", []):
        lines.append(f"note: {note}")
    return "\n".join(lines)
