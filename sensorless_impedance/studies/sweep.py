"""Closed-loop sweeps: each combination of a grid of parameters x seeds, one experiment, on Ray.

A SPEC (YAML) names the study::

    scenario: push_hold          # a scenario name (config/scenarios) or a YAML file
    duration: 6.0                # [s], optional (default: the scenario's)
    seeds: [0, 1, 2]             # measurement-noise seeds (panda_sim.seed)
    params_file: panda.yaml      # optional, relative to the SPEC's folder (default: the package's)
    wrench_source: ekf           # optional: what closes the impedance loop (core/runner.py)
    objective: observers.ekf_observer.mean_rmse  # optional: the column the progress bar minimises
    grid:                        # section.name as in config/panda.yaml -> values
      impedance_controller.k_pc: [2.0, 5.0, 10.0]
      ekf_observer.process_noise_tau_ext: [3.0e-4, 8.0e-4]   # a number: every entry of a vector

Every combination x seed is one trial (:class:`Trial`): the closed loop of
:func:`.experiment.run_experiment` (its bag and figures in a temporary folder), after the check the
impedance controller applies to a gain change (:func:`.core.controller_pipeline
.check_impedance_stability` and :func:`.core.stability.check_loop` at the scenario's initial
configuration). A trial's row holds its parameters, its seed and every number of the experiment's
``metrics.json`` (keys joined with '.', list entries numbered), except the wall-clock figures of
``run`` (``loop_wall_s``, ``loop_and_recording_wall_s``, ``realtime_factor``), which the journal
keeps: the same seed and parameters give the same row. A trial that fails (gains refused, a reflex,
any error of the run) is a row with ``status`` 'failed' and its ``error``.

Trials run as Ray tasks (one CPU each): on a local Ray started for the study with ``workers`` CPUs,
or on an existing cluster (``address``, or the ``RAY_ADDRESS`` environment variable). Each
finished trial is appended to ``DIR/journal.jsonl`` (one JSON line, flushed and fsync'd, keyed by a
hash of the study's scenario, duration, wrench source, params file contents, the trial's
parameters and seed); a rerun skips the trials the journal holds. ``DIR/trials.csv`` (one row a
trial, in the grid's order, seeds innermost) and the figures ``DIR/figures/<parameter>.png`` are
written from the journal at the end.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import yaml

from ..core.config_file import NODE_GROUPS, NODE_ONLY_PARAMS, load_params_file
from ..core.params import SPECS
from .engine import ray_engine, run_in_flight

#: The journal and the table in a study's folder.
JOURNAL = "journal.jsonl"
TABLE = "trials.csv"
FIGURES_DIR = "figures"
#: The table's leading columns; the trial's parameters follow, then the metrics.
LEADING_COLUMNS = ("index", "trial", "seed", "status", "error")
#: Wall-clock figures of ``metrics["run"]``: in the journal, not in the table (not reproducible).
WALL_CLOCK_KEYS = ("loop_wall_s", "loop_and_recording_wall_s", "realtime_factor")
#: The SPEC's keys.
SPEC_KEYS = ("scenario", "duration", "seeds", "params_file", "wrench_source", "objective", "grid")
DEFAULT_OBJECTIVE = "observers.ekf_observer.mean_rmse"
#: Plant parameters a grid may not hold: the seed is the study's ``seeds``.
_NOT_SWEPT = {("panda_sim", "seed"): "the seed is given by the SPEC's 'seeds', not the grid"}


class SpecError(ValueError):
    """A bad SPEC; the message is ``FILE:LINE: KEY: problem``."""


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated SPEC.

    Attributes:
        path: the SPEC file.
        scenario: scenario name or file (resolved by :func:`.core.operator.load_scenario`).
        duration: simulated time of each trial [s], or None for the scenario's.
        seeds: measurement-noise seeds.
        params_file: the base parameters (None: the package's config/panda.yaml).
        wrench_source: what closes the impedance loop (:data:`.core.runner.WRENCH_SOURCES`).
        objective: the table column the progress bar reports the smallest value of.
        grid: parameter path ``section.name`` -> the values as given, each checked by its
            ParamSpec (vectors as tuples; a number given for a vector stays a number and sets
            every entry, :func:`param_value`).
    """

    path: Path
    scenario: str
    duration: float | None
    seeds: tuple[int, ...]
    params_file: Path | None
    wrench_source: str
    objective: str
    grid: dict[str, tuple]

    def study_fingerprint(self) -> str:
        """Hash of what every trial shares: scenario, duration, wrench source, base parameters."""
        from ..core.resources import scenario_path

        params_text = self.params_file.read_text() if self.params_file is not None else ""
        data = {"scenario": Path(scenario_path(self.scenario)).read_text(),
                "duration": self.duration, "wrench_source": self.wrench_source,
                "params_file": params_text}
        return hashlib.sha256(_canonical(data).encode()).hexdigest()

    def trials(self) -> list[Trial]:
        """Every combination of the grid (first key outermost) x seed (innermost)."""
        fingerprint = self.study_fingerprint()
        names = list(self.grid)
        out = []
        for values in itertools.product(*(self.grid[n] for n in names)):
            params = dict(zip(names, values, strict=True))
            for seed in self.seeds:
                key = hashlib.sha256(_canonical(
                    {"study": fingerprint, "params": params, "seed": seed}).encode()).hexdigest()
                out.append(Trial(len(out), key, seed, params))
        return out


@dataclasses.dataclass(frozen=True)
class Trial:
    """One closed-loop run: its position in the study, the journal key, seed and parameters."""

    index: int
    key: str
    seed: int
    params: dict[str, Any]


def _canonical(data) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), default=list)


# --------------------------------------------------------------------------------------------------
# The SPEC
# --------------------------------------------------------------------------------------------------
def _line(node: yaml.Node) -> int:
    return node.start_mark.line + 1


def _spec_of(path: str) -> tuple[str, str, Any]:
    """(node, group, ParamSpec) of a parameter path ``section.name``; ValueError otherwise."""
    section, dot, name = path.partition(".")
    if not dot or not section or not name:
        raise ValueError("expected a parameter path 'section.name' as in config/panda.yaml "
                         f"(e.g. impedance_controller.stiffness), got {path!r}")
    if section not in NODE_ONLY_PARAMS:
        raise ValueError(f"unknown section {section!r} (known: {sorted(NODE_GROUPS)})")
    group = NODE_GROUPS.get(section)
    node_only = {s.name for s in NODE_ONLY_PARAMS[section]}
    if name in node_only or group is None:
        raise ValueError(f"{path} is a parameter of the {section} node only, which the ROS-free "
                         "closed loop does not use (sweepable: the core groups' parameters)")
    specs = {s.name: s for s in SPECS[group]}
    if name not in specs:
        raise ValueError(f"unknown parameter {name!r} of {section} (known: {sorted(specs)})")
    if (section, name) in _NOT_SWEPT:
        raise ValueError(f"{path}: {_NOT_SWEPT[section, name]}")
    return section, group, specs[name]


def param_value(spec, value):
    """A grid entry as its ParamSpec checks and holds it: a number given for a vector sets every
    entry. Raises ValueError naming the parameter."""
    if spec.kind is tuple and isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * spec.length
    return spec.validate(value)


def _grid_value(spec, value):
    """A grid entry checked (:func:`param_value`), kept as given: a number stays a float."""
    checked = param_value(spec, value)
    if spec.kind is tuple and not isinstance(value, (list, tuple)):
        return float(value)
    return checked


def load_spec(path: str | os.PathLike) -> SweepSpec:
    """Read and check a SPEC (see the module's docstring); nothing runs.

    Raises:
        FileNotFoundError: the SPEC does not exist.
        SpecError: ``FILE:LINE: KEY: problem`` for an unknown key or parameter path, a value out
            of its ParamSpec's range, an empty grid or value list, an unknown scenario, a bad
            params file or seed.
    """
    from ..core.operator import load_scenario
    from ..core.runner import WRENCH_SOURCES

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sweep SPEC {path} does not exist")
    text = path.read_text(encoding="utf-8")
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise SpecError(f"{where}: not valid YAML: {getattr(e, 'problem', e)}") from None

    def fail(node: yaml.Node | None, key: str, problem: str):
        line = f":{_line(node)}" if node is not None else ""
        raise SpecError(f"{path}{line}: {key}: {problem}")

    def value_of(node: yaml.Node):
        return yaml.SafeLoader(yaml.serialize(node)).get_single_data()

    if not isinstance(root, yaml.MappingNode):
        fail(root, "SPEC", "expected a mapping with " + ", ".join(SPEC_KEYS))
    entries: dict[str, tuple[yaml.Node, yaml.Node]] = {}
    for k, v in root.value:
        if not isinstance(k, yaml.ScalarNode) or k.value not in SPEC_KEYS:
            fail(k, str(getattr(k, "value", k)), f"unknown key (known: {list(SPEC_KEYS)})")
        if k.value in entries:
            fail(k, k.value, "given twice")
        entries[k.value] = (k, v)
    for required in ("scenario", "seeds", "grid"):
        if required not in entries:
            fail(root, required, "missing")

    k, v = entries["scenario"]
    scenario = value_of(v)
    if not isinstance(scenario, str) or not scenario:
        fail(v, "scenario", f"expected a scenario name or file, got {scenario!r}")
    scenario_file = Path(scenario)
    if not scenario_file.is_absolute() and (path.parent / scenario_file).is_file():
        scenario = str(path.parent / scenario_file)
    try:
        load_scenario(scenario)
    except (ValueError, FileNotFoundError) as e:
        fail(v, "scenario", str(e))

    duration = None
    if "duration" in entries:
        k, v = entries["duration"]
        duration = value_of(v)
        if (isinstance(duration, bool) or not isinstance(duration, (int, float))
                or not math.isfinite(duration) or duration <= 0):
            fail(v, "duration", f"expected a positive number of seconds, got {duration!r}")
        duration = float(duration)

    k, v = entries["seeds"]
    seed_spec = next(s for s in SPECS["plant"] if s.name == "seed")
    if not isinstance(v, yaml.SequenceNode) or not v.value:
        fail(v, "seeds", "expected a non-empty list of integers")
    seeds = []
    for i, item in enumerate(v.value):
        try:
            seed = seed_spec.validate(value_of(item))
        except ValueError as e:
            fail(item, f"seeds[{i}]", str(e))
        if seed in seeds:
            fail(item, f"seeds[{i}]", f"seed {seed} is given twice")
        seeds.append(seed)

    params_file = None
    if "params_file" in entries:
        k, v = entries["params_file"]
        name = value_of(v)
        if not isinstance(name, str) or not name:
            fail(v, "params_file", f"expected a path, got {name!r}")
        params_file = Path(name) if Path(name).is_absolute() else path.parent / name
        try:
            load_params_file(params_file)
        except (ValueError, FileNotFoundError) as e:
            fail(v, "params_file", str(e))

    wrench_source = "ekf"
    if "wrench_source" in entries:
        k, v = entries["wrench_source"]
        wrench_source = value_of(v)
        if wrench_source not in WRENCH_SOURCES:
            fail(v, "wrench_source", f"{wrench_source!r} is not one of {list(WRENCH_SOURCES)}")

    objective = DEFAULT_OBJECTIVE
    if "objective" in entries:
        k, v = entries["objective"]
        objective = value_of(v)
        if not isinstance(objective, str) or not objective:
            fail(v, "objective", f"expected a column name of the table, got {objective!r}")

    k, v = entries["grid"]
    if not isinstance(v, yaml.MappingNode) or not v.value:
        fail(v if isinstance(v, yaml.MappingNode) else k, "grid",
             "expected a non-empty mapping of parameter paths (section.name) to lists of values")
    grid: dict[str, tuple] = {}
    for pk, pv in v.value:
        name = pk.value if isinstance(pk, yaml.ScalarNode) else None
        key = f"grid.{name}"
        if name in grid:
            fail(pk, key, "given twice")
        try:
            _, _, spec = _spec_of(str(name))
        except ValueError as e:
            fail(pk, key, str(e))
        if not isinstance(pv, yaml.SequenceNode) or not pv.value:
            fail(pv, key, "expected a non-empty list of values")
        values = []
        for i, item in enumerate(pv.value):
            try:
                value = _grid_value(spec, value_of(item))
            except ValueError as e:
                fail(item, f"{key}[{i}]", str(e))
            if value in values:
                fail(item, f"{key}[{i}]", f"{value!r} is given twice")
            values.append(value)
        grid[name] = tuple(values)
    return SweepSpec(path, scenario, duration, tuple(seeds), params_file, wrench_source,
                     objective, grid)


# --------------------------------------------------------------------------------------------------
# One trial
# --------------------------------------------------------------------------------------------------
def flatten_metrics(metrics: dict) -> dict[str, Any]:
    """``metrics.json`` as columns: nested keys joined with '.', list entries numbered, a list of
    strings joined with '; '; without ``files`` and the wall-clock keys of ``run``."""
    out: dict[str, Any] = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, (list, tuple)):
            if value and all(isinstance(v, str) for v in value):
                out[prefix] = "; ".join(value)
            elif not value:
                out[prefix] = ""
            else:
                for i, v in enumerate(value):
                    walk(f"{prefix}.{i}", v)
        else:
            out[prefix] = value

    trimmed = {k: v for k, v in metrics.items() if k != "files"}
    if isinstance(trimmed.get("run"), dict):
        trimmed["run"] = {k: v for k, v in trimmed["run"].items() if k not in WALL_CLOCK_KEYS}
    walk("", trimmed)
    return out


def study_fields(spec: SweepSpec) -> dict:
    """What every trial of the study shares, built once by the driver and sent with each
    trial: the scenario, duration, wrench source, and ``settings``, the RunSettings of the
    params file for the scenario (the params file is read here, not once per trial)."""
    from ..core.operator import load_scenario
    from .experiment import build_settings

    params_file = None if spec.params_file is None else str(spec.params_file)
    settings = build_settings(params_file, wrench_source=spec.wrench_source,
                              scenario=load_scenario(spec.scenario))
    return {"scenario": spec.scenario, "duration": spec.duration, "params_file": params_file,
            "wrench_source": spec.wrench_source, "settings": settings}


def trial_settings(spec_fields: dict, trial: Trial):
    """(scenario, RunSettings) of a trial: the study's settings (:func:`study_fields`), the
    seed, then the grid's values."""
    from ..core.operator import load_scenario
    from ..core.params import make_config

    scenario = load_scenario(spec_fields["scenario"])
    base = spec_fields["settings"]
    settings = dataclasses.replace(base, plant=make_config("plant", {"seed": int(trial.seed)},
                                                           base=base.plant))
    by_group: dict[str, dict[str, Any]] = {}
    for path, value in trial.params.items():
        _, group, spec = _spec_of(path)
        by_group.setdefault(group, {})[spec.name] = param_value(spec, value)
    replaced = {group: make_config(group, values, base=getattr(settings, group))
                for group, values in by_group.items()}
    return scenario, dataclasses.replace(settings, **replaced)


def check_trial_gains(settings, q0) -> str | None:
    """Why the impedance controller would refuse these gains at q0 (7,) [rad], or None: the
    impedance update and each joint's PID, then the linearised loop's delay margin."""
    from ..core.controller_pipeline import check_impedance_stability
    from ..core.robot_model import RobotModel
    from ..core.runner import LOOP_OBSERVER
    from ..core.stability import LoopGains, check_loop

    try:
        check_impedance_stability(settings.controller)
    except ValueError as e:
        return str(e)
    gains = LoopGains(controller=settings.controller, ekf=settings.ekf,
                      ekf_commanded=settings.ekf_commanded, momentum=settings.momentum,
                      observer=LOOP_OBSERVER[settings.wrench_source])
    return check_loop(q0, gains, RobotModel(armature=settings.controller.armature))


def run_trial(spec_fields: dict, trial: Trial) -> dict:
    """One trial, never raising for the trial's own failure: the journal record
    ``{"key", "index", "seed", "params", "status" ('ok' | 'failed'), "error", "metrics" (flat),
    "wall": {the run's wall-clock figures, "trial_s"}}``."""
    from ..core.reflex import Reflex
    from .experiment import run_experiment

    t0 = time.perf_counter()
    record = {"key": trial.key, "index": trial.index, "seed": trial.seed,
              "params": {k: list(v) if isinstance(v, tuple) else v
                         for k, v in trial.params.items()},
              "status": "failed", "error": None, "metrics": {}, "wall": {}}
    try:
        scenario, settings = trial_settings(spec_fields, trial)
        reason = check_trial_gains(settings, scenario.initial_configuration)
        if reason is not None:
            record["error"] = f"gains refused: {reason}"
        else:
            metrics = run_experiment(spec_fields["scenario"], duration=spec_fields["duration"],
                                     seed=trial.seed, settings=settings, progress=False,
                                     records=False)
            record["metrics"] = flatten_metrics(metrics)
            record["wall"] = {k: metrics["run"][k] for k in WALL_CLOCK_KEYS}
            record["status"] = "ok"
    except Reflex as reflex:
        record["error"] = f"reflex: {reflex}"
    except Exception as e:  # a trial's failure is its row, not the study's end
        record["error"] = f"{type(e).__name__}: {e}"
    record["wall"]["trial_s"] = time.perf_counter() - t0
    return record


# --------------------------------------------------------------------------------------------------
# The journal and the table
# --------------------------------------------------------------------------------------------------
class Journal:
    """``DIR/journal.jsonl``: one JSON record a finished trial, each appended, flushed and
    fsync'd as it arrives. A last line cut short by a kill is dropped when the journal is
    opened."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.records: dict[str, dict] = {}
        if self.path.is_file():
            data = self.path.read_bytes()
            end = data.rfind(b"\n") + 1
            if end < len(data):  # a line cut short: drop it before appending
                with open(self.path, "r+b") as f:
                    f.truncate(end)
                    f.flush()
                    os.fsync(f.fileno())
            for line in data[:end].splitlines():
                if line.strip():
                    record = json.loads(line)
                    self.records[record["key"]] = record
        self._file = open(self.path, "a", encoding="utf-8")

    def append(self, record: dict) -> None:
        self._file.write(json.dumps(record, allow_nan=True) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        self.records[record["key"]] = record

    def close(self) -> None:
        self._file.close()


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return json.dumps(list(value))
    return str(value)


def table_rows(spec: SweepSpec, trials: list[Trial], records: dict[str, dict]
               ) -> tuple[list[str], list[dict]]:
    """(columns, rows) of the trials that have a record, in the trials' order."""
    rows = []
    metric_columns: dict[str, None] = {}
    for trial in trials:
        record = records.get(trial.key)
        if record is None:
            continue
        row = {"index": trial.index, "trial": trial.key[:12], "seed": trial.seed,
               "status": record["status"], "error": record["error"] or "",
               **{name: trial.params[name] for name in spec.grid}}
        for column, value in record["metrics"].items():
            metric_columns.setdefault(column, None)
            row[column] = value
        rows.append(row)
    return [*LEADING_COLUMNS, *spec.grid, *metric_columns], rows


def write_table(path: Path, columns: list[str], rows: list[dict]) -> None:
    """The table as CSV (floats in full precision, empty cells for no value)."""
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row.get(c)) for c in columns])
    tmp.replace(path)


def read_table(path: str | os.PathLike) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of a table written by :func:`write_table`, as text."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = list(csv.reader(f))
    return reader[0], reader[1:]


def _number(value) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


#: The metrics drawn against each swept parameter, as (title, column pattern): ``*`` is the
#: observer's prefix or the hold's number, one line each. The table holds every number.
FIGURE_METRICS = (
    ("mean RMSE over joints [Nm]", "observers.*.mean_rmse"),
    ("largest nRMSE over joints [-]", "observers.*.max_nrmse"),
    ("delay of largest magnitude [ms]", "observers.*.max_delay_ms"),
    ("compliance error of each hold [%]", "holds.*.error_pct"),
)


def _series(columns: list[str], pattern: str) -> dict[str, str]:
    """label -> column of the columns matching ``head.*.tail`` (one path segment for ``*``)."""
    head, _, tail = pattern.partition("*")
    out = {}
    for c in columns:
        if c.startswith(head) and c.endswith(tail) and len(c) > len(head) + len(tail):
            middle = c[len(head):len(c) - len(tail)]
            if "." not in middle:
                out[middle] = c
    return out


def _axis_position(values: tuple, value) -> int:
    return values.index(tuple(value) if isinstance(value, list) else value)


def write_figures(out_dir: Path, spec: SweepSpec, columns: list[str], rows: list[dict]
                  ) -> list[Path]:
    """``figures/<parameter>.png`` for each swept parameter: a panel for each metric of
    :data:`FIGURE_METRICS` and the SPEC's objective, a line for each observer (or hold) through
    the mean over the finished trials at each of the parameter's values (the grid's order on the
    x axis), each trial a dot."""
    from ..analysis.report import new_figure

    ok = [r for r in rows if r["status"] == "ok"]
    panels = [(title, _series(columns, pattern)) for title, pattern in FIGURE_METRICS]
    if not any(spec.objective in cols.values() for _, cols in panels):
        panels.append((spec.objective, {spec.objective.rpartition(".")[2]: spec.objective}))
    panels = [(t, cols) for t, cols in panels if cols]
    folder = out_dir / FIGURES_DIR
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for param, values in spec.grid.items():
        labels = []
        for i, v in enumerate(values):
            text = _cell(v)
            labels.append(text if len(text) <= 12 else f"#{i}")
        fig = new_figure((4.0 * max(1, len(panels)), 3.4))
        axes = fig.subplots(1, max(1, len(panels)), squeeze=False)[0]
        for ax, (title, cols) in zip(axes, panels, strict=False):
            for label, column in cols.items():
                points = [(_axis_position(values, r[param]), _number(r.get(column))) for r in ok]
                points = [(x, y) for x, y in points if y is not None]
                if not points:
                    continue
                xs, ys = zip(*points, strict=True)
                (line,) = ax.plot([], [], "-", lw=1.5, label=label)
                ax.plot(xs, ys, "o", ms=3, alpha=0.5, color=line.get_color())
                means = sorted({x: [y for xx, y in points if xx == x] for x in xs}.items())
                line.set_data([m[0] for m in means], [sum(m[1]) / len(m[1]) for m in means])
            ax.set_xticks(range(len(values)), labels, fontsize=7)
            ax.set_xlim(-0.5, len(values) - 0.5)
            ax.set_xlabel(param, fontsize=8)
            ax.set_title(title, fontsize=9)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=6)
        if not ok:
            axes[0].set_title("no finished trial")
        target = folder / f"{param}.png"
        fig.savefig(target)
        written.append(target)
    return written


# --------------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------------
class _Best:
    """The smallest value of the objective among the finished trials, kept as they arrive
    (the progress bar's "best so far")."""

    def __init__(self, records: Iterable[dict], objective: str):
        self.objective = objective
        self.value: float | None = None
        for r in records:
            self.add(r)

    def add(self, record: dict) -> None:
        v = _number(record["metrics"].get(self.objective)) if record["status"] == "ok" else None
        if v is not None and (self.value is None or v < self.value):
            self.value = v

    def text(self) -> str:
        return "n/a" if self.value is None else f"{self.value:.4g}"


def run_sweep(spec: SweepSpec, out_dir: str | os.PathLike, *, workers: int | None = None,
              address: str | None = None, progress: bool = True,
              on_record: Callable[[dict], None] | None = None) -> dict:
    """Run every trial of ``spec`` the journal in ``out_dir`` does not hold yet, then write the
    table and the figures from the journal.

    ``workers``: CPUs of a local Ray (default: all cores); with ``address`` (or ``RAY_ADDRESS``)
    the trials go to that cluster, at most ``workers`` of them at once (default: its CPUs).

    Returns ``{"trials", "completed", "failed", "skipped", "ran", "workers", "address",
    "nodes", "wall_s", "engine_start_s", "trials_per_hour", "table", "figures"}``:
    ``completed`` and ``failed`` count the table's rows ('ok' and 'failed'); ``skipped`` the
    trials the journal already held; ``workers`` the trials run at once; ``address`` where
    they ran ('local', the cluster's address, or 'none' when nothing was left to run);
    ``nodes`` the Ray nodes alive at the start; ``wall_s`` [s] this call, from its start to
    the table written, the engine's start (``engine_start_s`` [s]) included;
    ``trials_per_hour`` is ``ran`` over ``wall_s``; ``figures`` the figures written.
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trials = spec.trials()
    journal = Journal(out / JOURNAL)
    todo = [t for t in trials if t.key not in journal.records]
    spec_fields = study_fields(spec) if todo else {}
    lost: dict[str, dict] = {}
    cpus, where, nodes = (workers or os.cpu_count() or 1), "none", 0
    engine_start_s = 0.0
    bar = None
    short = spec.objective.rpartition(".")[2]
    best = _Best(journal.records.values(), spec.objective)

    def finished(trial: Trial, record: dict | None, error: BaseException | None) -> None:
        if error is not None:  # the engine lost it: a row of this run, not journaled
            record = {"key": trial.key, "index": trial.index, "seed": trial.seed,
                      "params": trial.params, "status": "failed",
                      "error": f"lost by the engine (rerun to retry): "
                               f"{type(error).__name__}: {error}", "metrics": {}, "wall": {}}
            lost[trial.key] = record
        else:
            journal.append(record)
            best.add(record)
        if on_record is not None:
            on_record(record)
        if bar is not None:
            bar.set_postfix_str(f"best {short} {best.text()}", refresh=False)
            bar.update(1)

    try:
        if todo:
            with ray_engine(workers, address) as engine:
                cpus, where, nodes = engine.slots, engine.where, engine.nodes
                engine_start_s = time.perf_counter() - t_start
                if progress:
                    from tqdm import tqdm

                    bar = tqdm(total=len(trials), initial=len(trials) - len(todo),
                               unit="trial", desc=f"sweep {spec.path.name}")
                    bar.set_postfix_str(f"best {short} {best.text()}")
                run_in_flight(run_trial, ((t, (spec_fields, t)) for t in todo), cpus, finished)
    finally:
        if bar is not None:
            bar.close()
        journal.close()
    records = {**journal.records, **lost}
    columns, rows = table_rows(spec, trials, records)
    write_table(out / TABLE, columns, rows)
    figures = write_figures(out, spec, columns, rows)
    wall_s = time.perf_counter() - t_start
    ran = len(todo)
    return {
        "trials": len(trials),
        "completed": sum(r["status"] == "ok" for r in rows),
        "failed": sum(r["status"] != "ok" for r in rows),
        "skipped": len(trials) - ran,
        "ran": ran,
        "workers": cpus,
        "address": where,
        "nodes": nodes,
        "wall_s": wall_s,
        "engine_start_s": engine_start_s,
        "trials_per_hour": ran / wall_s * 3600.0 if wall_s > 0 else 0.0,
        "table": str(out / TABLE),
        "figures": len(figures),
    }


def format_summary(summary: dict) -> str:
    return (f"{summary['trials']} trials: {summary['completed']} completed, {summary['failed']} "
            f"failed ({summary['skipped']} from the journal, {summary['ran']} run on "
            f"{summary['workers']} workers, {summary['address']}) in {summary['wall_s']:.1f} s "
            f"({summary['trials_per_hour']:.0f} trials/hour); table {summary['table']}, "
            f"{summary['figures']} figures")
