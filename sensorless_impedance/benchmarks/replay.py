"""Speed of the offline tools on a recording, as real-time factors measured in one run.

    sensorless-impedance benchmark --replay [--bag BAG] [--json]

For a bag of ``duration_s`` seconds of joint states each factor is ``duration_s / wall time``:

- ``observe_realtime_factor[name]``: the replay of observer ``name`` (:func:`.studies.replay.
  estimate` on the bag's path: its input topics read and decoded, the observer run through the
  core's pipeline, tau_ext and the wrench of every sample);
- ``observe_command_realtime_factor[name]``: the whole ``observe`` command, the replay plus the
  output bag written (every copied topic and the two estimate topics);
- ``analyze_realtime_factor``: ``analyze`` without figures (:func:`.analysis.report.analyze_bag`
  on the bag's path: the topics it needs read and decoded, every metric).

Each step is timed ``--repeat`` times (default 3), the rounds one after the other over every
step, and its factor is that of its fastest run, as ``timeit`` reports: on a shared machine
whose speed drifts within minutes a run is only ever slowed, by what else the machine did
meanwhile (``wall_s_runs`` keeps every run's time). Without ``--bag`` the paper scenario is run
in closed loop (``--seconds``, default the scenario's) and recorded first, as ``experiment``
records it. One small replay of each observer before the timing loads the compiled kernels and
the robot model once, as a tuner that replays many times does. Figures only; nothing here
asserts a time.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _record_paper_bag(directory: Path, seconds: float | None, scenario: str = "paper") -> Path:
    """Run ``scenario`` in closed loop for ``seconds`` (default its duration) and write its bag."""
    from ..core.operator import ScriptedOperator, load_scenario
    from ..core.runner import ClosedLoop
    from ..formats.recording import config_yaml_text, write_run_bag
    from ..studies.experiment import build_settings

    sc = load_scenario(scenario)
    settings = build_settings(scenario=sc)
    op = ScriptedOperator(sc)
    loop = ClosedLoop(settings, lambda t: op.wrench(t).copy(), np.array(sc.initial_configuration))
    duration = sc.duration if seconds is None else float(seconds)
    log = loop.run(int(round(duration * 1000)))
    path = directory / "bag"
    write_run_bag(log, path, config_yaml_text(settings))
    return path


def _warm_up(bag: Path, observers) -> None:
    """One short replay of each observer: compiled kernels and the model loaded."""
    from ..formats.bag import read_bag
    from ..studies.replay import estimate, input_topics

    for name in observers:
        short = read_bag(bag, topics=input_topics(name))
        for topic, series in list(short.topics.items()):
            short.topics[topic] = _head(series, 50)
        estimate(short, name)


def _head(series, n: int):
    """The first ``n`` samples of a series (dataclass of arrays)."""
    import dataclasses

    return dataclasses.replace(series, **{
        f.name: getattr(series, f.name)[:n] for f in dataclasses.fields(series)
        if isinstance(getattr(series, f.name), np.ndarray)})


def run_replay_benchmark(bag: str | Path | None = None, seconds: float | None = None,
                         observers=None, command: bool = True, repeat: int = 3) -> dict:
    """Real-time factors of ``observe`` (each observer) and ``analyze`` on one bag.

    Args:
        bag: the recording (default: a paper-scenario run recorded here first).
        seconds: length of that run [s] (default the scenario's); ignored with ``bag``.
        observers: observer names (default all of :data:`.studies.replay.OBSERVERS`).
        command: also time the whole ``observe`` command (output bag written).
        repeat: runs of each step (at least 1); each factor is that of the fastest.

    Returns:
        ``{"bag", "duration_s", "samples", "repeat", "observe_realtime_factor": {name: x},
        "observe_command_realtime_factor": {name: x}, "analyze_realtime_factor", "wall_s":
        {...}, "cpu_s": {...}, "wall_s_runs": {...}}``; each factor is ``duration_s`` / the
        wall time of that step's fastest run (``wall_s``; ``wall_s_runs`` every run's, in
        order); ``cpu_s`` is the process's CPU time of that run (on a shared machine, wall
        time much above it means the step waited for a core).
    """
    repeat = int(repeat)
    if repeat < 1:
        raise ValueError(f"repeat: expected at least 1 run, got {repeat}")
    from ..analysis.report import analyze_bag
    from ..core.conventions import Topics
    from ..formats.bag import read_bag
    from ..studies.replay import OBSERVERS, estimate, observe_bag

    observers = tuple(OBSERVERS if observers is None else observers)
    with tempfile.TemporaryDirectory(prefix="replay_benchmark_") as tmp:
        tmp = Path(tmp)
        path = Path(bag) if bag is not None else _record_paper_bag(tmp, seconds)
        js = read_bag(path, topics=[Topics.JOINT_STATES]).topics[Topics.JOINT_STATES]
        stamps = np.asarray(js.stamp_ns, dtype=np.int64)
        if stamps.size < 2:
            raise ValueError(f"{path}: fewer than 2 joint states, nothing to replay")
        duration = float(stamps[-1] - stamps[0]) * 1e-9 + float(np.median(np.diff(stamps))) * 1e-9
        _warm_up(path, observers)
        # (wall, cpu) [s] of every run: by observer for the observe steps, a list for analyze
        runs: dict = {"observe": {}, "observe_command": {}, "analyze": []}

        def timed(kind, name, fn, *args):
            t0, c0 = time.perf_counter(), time.process_time()
            fn(*args)
            run = (time.perf_counter() - t0, time.process_time() - c0)
            (runs[kind] if name is None else runs[kind].setdefault(name, [])).append(run)

        for _ in range(repeat):
            for name in observers:
                timed("observe", name, estimate, path, name)
                if command:
                    out = tmp / f"observed_{name}"
                    timed("observe_command", name, observe_bag, path, name, out)
                    shutil.rmtree(out, ignore_errors=True)
            timed("analyze", None, analyze_bag, path)

    def of_fastest(column: int, kind: str):
        """Column 0 (wall) or 1 (CPU) of each step's fastest run."""
        if kind == "analyze":
            return min(runs[kind])[column]
        return {name: min(r)[column] for name, r in runs[kind].items()}

    kinds = ("observe", "observe_command", "analyze")
    wall = {kind: of_fastest(0, kind) for kind in kinds}
    return {
        "bag": str(bag) if bag is not None else f"paper scenario, {duration:.3f} s (recorded)",
        "duration_s": duration,
        "samples": int(stamps.size),
        "repeat": repeat,
        "observe_realtime_factor": {k: duration / v for k, v in wall["observe"].items()},
        "observe_command_realtime_factor": {k: duration / v
                                            for k, v in wall["observe_command"].items()},
        "analyze_realtime_factor": duration / wall["analyze"],
        "wall_s": wall,
        "cpu_s": {kind: of_fastest(1, kind) for kind in kinds},
        "wall_s_runs": {"analyze": [w for w, _ in runs["analyze"]],
                        **{kind: {name: [w for w, _ in r] for name, r in runs[kind].items()}
                           for kind in kinds[:2]}},
    }


def format_replay_benchmark(r: dict) -> str:
    """The benchmark's result as a plain-text table."""
    lines = [f"bag: {r['bag']} ({r['duration_s']:.3f} s, {r['samples']} joint states); "
             f"the fastest of {r['repeat']} runs of each step",
             f"{'step':<42} {'wall [s]':>9} {'cpu [s]':>8} {'x real time':>12}"]
    wall, cpu = r["wall_s"], r["cpu_s"]
    for name, x in r["observe_realtime_factor"].items():
        lines.append(f"{'observe ' + name + ' (replay)':<42} {wall['observe'][name]:>9.3f} "
                     f"{cpu['observe'][name]:>8.3f} {x:>12.1f}")
    for name, x in r["observe_command_realtime_factor"].items():
        lines.append(f"{'observe ' + name + ' (+ output bag)':<42} "
                     f"{wall['observe_command'][name]:>9.3f} "
                     f"{cpu['observe_command'][name]:>8.3f} {x:>12.1f}")
    lines.append(f"{'analyze (metrics, no figures)':<42} {wall['analyze']:>9.3f} "
                 f"{cpu['analyze']:>8.3f} {r['analyze_realtime_factor']:>12.1f}")
    return "\n".join(lines)
