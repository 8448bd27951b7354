"""The simulated experiment: scenario -> closed loop -> bag -> metrics and figures (no ROS).

A run that a reflex stops (:class:`.core.reflex.Reflex`: the plant diverged, a joint beyond its
limits, a non-finite command) writes no metrics or figures: its bag holds the samples before the
reflex and a ``reflex`` metadata record (which ``analyze`` refuses), and ``reflex.json`` says
``"valid": false`` with the reason; :func:`run_experiment` then raises the Reflex.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

from ..core.config_file import load_params_file
from ..core.operator import ScriptedOperator, load_scenario
from ..core.params import make_config
from ..core.reference import driver_for
from ..core.reflex import Reflex
from ..core.resources import default_params_file
from ..core.robot_model import RobotModel
from ..core.runner import ClosedLoop, RunSettings
from ..core.series import Bag
from ..formats.bag import REFLEX_RECORD
from ..formats.recording import BagStream, config_yaml_text


def build_settings(params_file: str | Path | None = None, *, seed: int | None = None,
                   wrench_source: str = "ekf", scenario=None, calibration: str | None = None,
                   plant_overrides: dict | None = None) -> RunSettings:
    """RunSettings from a params file (default: the package's config/panda.yaml) and overrides.

    ``calibration`` (a path) sets every observer's ``calibration`` parameter; ``plant_overrides``
    are plant parameters applied last (e.g. the mismatch knobs).
    """
    path = Path(params_file) if params_file is not None else default_params_file()
    groups = load_params_file(path) if path is not None else {}
    if calibration is not None:
        for group in ("ekf", "ekf_commanded", "momentum"):
            groups[group] = {**groups.get(group, {}), "calibration": str(calibration)}
    plant_values = dict(groups.get("plant", {}))
    if seed is not None:
        plant_values["seed"] = int(seed)
    if scenario is not None and scenario.surface:
        plant_values["surface"] = True
        plant_values["surface_height"] = float(scenario.surface["height"])
    plant_values.update(plant_overrides or {})
    return RunSettings(
        controller=make_config("controller", groups.get("controller")),
        ekf=make_config("ekf", groups.get("ekf")),
        momentum=make_config("momentum", groups.get("momentum")),
        plant=make_config("plant", plant_values),
        wrench_source=wrench_source,
        ekf_commanded=make_config("ekf_commanded", groups.get("ekf_commanded")),
    )


def check_configuration(q) -> tuple[float, ...]:
    """q as 7 floats [rad] within the joint limits; ValueError naming what is wrong."""
    from ..core.conventions import JOINT_NAMES, Q_MAX, Q_MIN

    try:
        values = [float(v) for v in q]
    except (TypeError, ValueError):
        raise ValueError(f"initial configuration: expected 7 numbers [rad], got {q!r}") from None
    if len(values) != 7 or not all(np.isfinite(values)):
        raise ValueError(f"initial configuration: expected 7 finite joint positions [rad], "
                         f"got {values}")
    for i, v in enumerate(values):
        if not Q_MIN[i] <= v <= Q_MAX[i]:
            raise ValueError(f"initial configuration: {JOINT_NAMES[i]} at {v} rad is outside "
                             f"its limits [{Q_MIN[i]}, {Q_MAX[i]}]")
    return tuple(values)


def regular_configuration(q) -> bool:
    """Whether q is in the regular workspace (:class:`.core.stability.WorkspaceSampler`)."""
    from ..core.stability import WorkspaceSampler

    return WorkspaceSampler().regular(np.asarray(q, dtype=float))


def _clear_previous(out: Path) -> None:
    """Remove what a previous experiment wrote to ``out`` (its bag, metrics, reflex record and
    figures), so that nothing of it is read as this run's result."""
    from ..analysis.report import FIGURES

    bag = out / "bag"
    if bag.is_dir() and (bag / "metadata.yaml").is_file():
        shutil.rmtree(bag)
    elif bag.exists():
        raise FileExistsError(f"{bag} exists and is not a bag written by this tool; remove it")
    for name in ("metrics.json", "reflex.json", "report.html", *FIGURES):
        (out / name).unlink(missing_ok=True)


def _rendered_estimate(log, settings: RunSettings):
    """(N, 6) the wrench estimate the render draws: the closing observer's (the EKF's when the
    truth or nothing closes the loop), or None when no observer has a wrench."""
    from ..core.conventions import OBSERVER_PREFIX

    wrenches = {p: w for p, (_, w) in log.estimates.items() if w is not None}
    prefix = OBSERVER_PREFIX.get(settings.wrench_source, OBSERVER_PREFIX["ekf"])
    return wrenches.get(prefix, next(iter(wrenches.values()), None))


def run_experiment(scenario: str = "paper", *, duration: float | None = None, seed: int = 0,
                   out_dir: str | Path = "results", params_file: str | Path | None = None,
                   wrench_source: str = "ekf", progress: bool = True,
                   calibration: str | Path | None = None, plant_overrides: dict | None = None,
                   render_dir: str | Path | None = None, settings: RunSettings | None = None,
                   initial_configuration=None, records: bool = True) -> dict:
    """Run the closed loop on a scenario, write DIR/bag, DIR/metrics.json, the figures and
    DIR/report.html (:mod:`..analysis.report_html`).

    ``records=False`` writes nothing (``out_dir`` is unused): no bag, metrics.json, figures,
    report or reflex.json. The metrics are computed from the run's samples in memory
    (:func:`run_bag`): the same numbers as from its bag, ``run.messages`` included, and an
    empty ``files``. A study's trials run this way.

    ``calibration``: a calibration file for every observer; ``plant_overrides``: plant
    parameters (mismatch knobs); ``settings``: use these instead of building them from the
    params file (then params_file, wrench_source, calibration and plant_overrides are unused);
    ``render_dir``: also render PNG frames and a GIF of the run there (:mod:`.render`);
    ``initial_configuration``: (7,) [rad] to start from instead of the scenario's (any
    configuration within the joint limits; ``metrics["run"]["regular_workspace"]`` says whether
    it is in the regular workspace of :mod:`.core.stability`, where the loop has its margin).
    Scenarios with a surface get ``metrics["interaction"]`` (:mod:`..analysis.interaction`).

    Returns the metrics dict, with ``run`` timing figures added.

    Raises:
        Reflex: a reflex stopped the run; DIR/bag holds the samples before it (marked with a
            ``reflex`` record) and DIR/reflex.json the reason; no metrics.json or figures.
    """
    from ..analysis.report import analyze_bag

    sc = load_scenario(scenario)
    if initial_configuration is not None:
        sc = dataclasses.replace(sc, initial_configuration=check_configuration(
            initial_configuration))
    if settings is None:
        settings = build_settings(params_file, seed=seed, wrench_source=wrench_source,
                                  scenario=sc, calibration=calibration,
                                  plant_overrides=plant_overrides)
    duration = sc.duration if duration is None else float(duration)
    if not duration > 0.0:
        raise ValueError(f"duration must be positive [s], got {duration}")
    n_steps = int(round(duration / 1e-3))
    out = Path(out_dir)
    if records:
        out.mkdir(parents=True, exist_ok=True)
        _clear_previous(out)

    operator = ScriptedOperator(sc, settings.plant.max_applied_force,
                                settings.plant.max_applied_torque)
    reference = driver_for(sc, RobotModel(armature=settings.controller.armature))
    loop = ClosedLoop(settings, lambda t: operator.wrench(t).copy(),
                      np.array(sc.initial_configuration), reference=reference)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, unit="step", unit_scale=True, desc=f"{sc.name} ({duration:g} s)")
    t0 = time.perf_counter()
    stream = BagStream(out / "bag", loop.prefixes, config_yaml_text(settings)) if records else None
    try:
        log = loop.run(n_steps, progress=bar.update if bar is not None else None,
                       on_block=stream.send if stream is not None else None)
    except Reflex as reflex:
        if stream is None:
            raise
        stream.add_metadata(REFLEX_RECORD, reflex.record())
        counts = stream.close()
        (out / "reflex.json").write_text(json.dumps({
            "valid": False,
            "reflex": {"reason": reflex.reason, "sample": reflex.sample, "t": reflex.t,
                       "message": str(reflex)},
            "run": {"scenario": sc.name, "duration_s": duration, "seed": seed,
                    "wrench_source": settings.wrench_source, "samples": reflex.log.n,
                    "messages": sum(counts.values())},
        }, indent=2))
        raise
    finally:
        if bar is not None:
            bar.close()
    t_loop = time.perf_counter() - t0
    if stream is not None:
        counts = stream.close()
        bag = out / "bag"
    else:
        bag = run_bag(log, config_yaml_text(settings))
        counts = bag.counts
    t_total = time.perf_counter() - t0
    metrics = analyze_bag(bag, out_dir=out if records else None)
    if not records:
        metrics["files"] = []
    if sc.surface is not None and sc.equilibrium_moves is not None:
        from ..analysis.interaction import interaction_metrics

        metrics["interaction"] = interaction_metrics(bag, sc)
    if render_dir is not None:
        from ..core.render import render_run

        metrics["render"] = render_run(settings.plant, log.stamp_ns, log.q_true, render_dir,
                                       applied=log.truth_wrench,
                                       estimated=_rendered_estimate(log, settings),
                                       stiffness=settings.controller.stiffness)
    metrics["run"] = {
        "scenario": sc.name,
        "initial_configuration": [float(v) for v in sc.initial_configuration],
        "regular_workspace": regular_configuration(sc.initial_configuration),
        "duration_s": duration,
        "seed": seed,
        "wrench_source": settings.wrench_source,
        "loop_wall_s": t_loop,
        "loop_and_recording_wall_s": t_total,
        "realtime_factor": duration / t_total,
        "messages": sum(counts.values()),
        "rate_limited_steps": loop.plant.n_rate_limited,
        "torque_limited_steps": loop.plant.n_torque_limited,
    }
    if not records:
        return metrics
    _write_report(out, metrics, settings, sc.name, reproduce_command(
        scenario, duration=duration, seed=seed, out_dir=out, params_file=params_file,
        wrench_source=settings.wrench_source, calibration=calibration, render_dir=render_dir,
        initial_configuration=initial_configuration), render_dir)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def run_bag(log, config_yaml: str = "") -> Bag:
    """A run's recording (:class:`.core.runner.RunLog`) as :func:`..formats.bag.read_bag` reads
    back the bag :func:`..formats.recording.write_run_bag` writes of it, without writing it: the
    same topics, series, types, counts and configuration record. JointState fields a topic does
    not carry are NaN, as the reader gives them."""
    from ..core.conventions import BASE_FRAME, JOINT_NAMES, Topics
    from ..core.series import ArraySeries, JointStateSeries, WrenchSeries
    from ..formats.bag import CONFIG_KEY, CONFIG_RECORD
    from ..formats.cdr import MsgType

    n = log.n
    stamp = np.asarray(log.stamp_ns[:n], dtype=np.int64)
    empty = np.full((n, len(JOINT_NAMES)), np.nan)

    def joints(position, velocity, effort) -> JointStateSeries:
        return JointStateSeries(stamp, stamp, tuple(JOINT_NAMES), position, velocity, effort)

    def wrench(w) -> WrenchSeries:
        return WrenchSeries(stamp, stamp, BASE_FRAME, w[:n, :3].copy(), w[:n, 3:].copy())

    entries = [
        (Topics.JOINT_STATES, MsgType.JOINT_STATE, joints(log.q[:n], log.qd[:n], log.effort[:n])),
        (Topics.EFFORT_COMMAND, MsgType.FLOAT64_MULTI_ARRAY, ArraySeries(stamp, log.command[:n])),
        (Topics.REFERENCE, MsgType.FLOAT64_MULTI_ARRAY, ArraySeries(stamp, log.reference[:n])),
        (Topics.TRUTH_TORQUES, MsgType.JOINT_STATE, joints(empty, empty, log.truth_tau[:n])),
        (Topics.TRUTH_WRENCH, MsgType.WRENCH_STAMPED, wrench(log.truth_wrench)),
    ]
    for prefix, (tau, w) in log.estimates.items():
        entries.append((Topics.estimate_torques(prefix), MsgType.JOINT_STATE,
                        joints(empty, empty, tau[:n])))
        if w is not None:
            entries.append((Topics.estimate_wrench(prefix), MsgType.WRENCH_STAMPED, wrench(w)))
    bag = Bag(metadata={CONFIG_RECORD: {CONFIG_KEY: config_yaml}} if config_yaml else {})
    for topic, msg_type, series in entries:
        bag.topics[topic] = series
        bag.types[topic] = msg_type
        bag.counts[topic] = n
    return bag


def reproduce_command(scenario, *, duration: float, seed: int, out_dir, params_file=None,
                      wrench_source: str = "ekf", calibration=None, render_dir=None,
                      initial_configuration=None) -> list[str]:
    """The ``sensorless-impedance experiment`` command line of a run with these arguments
    (plant overrides and settings given from Python are not options of it: the report's
    configuration section holds them)."""
    command = ["sensorless-impedance", "experiment", "--scenario", str(scenario),
               "--duration", f"{duration:g}", "--seed", str(seed), "--out", str(out_dir),
               "--wrench-source", wrench_source]
    for option, value in (("--params-file", params_file), ("--calibration", calibration),
                          ("--render", render_dir)):
        if value is not None:
            command += [option, str(value)]
    if initial_configuration is not None:
        command += ["--q", ",".join(f"{float(v):.17g}" for v in initial_configuration)]
    return command


def _write_report(out: Path, metrics: dict, settings: RunSettings, name: str,
                  command: list[str], render_dir) -> None:
    from ..analysis.report_html import write_report_html

    gif = metrics.get("render", {}).get("gif") if render_dir is not None else None
    path = write_report_html(out, metrics, title=f"sensorless_impedance experiment: {name}",
                             command=command, config_text=config_yaml_text(settings),
                             animation=gif)
    metrics.setdefault("files", []).append(str(path))
