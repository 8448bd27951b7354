"""The 1 kHz deadline across processes, measured: ``sensorless-impedance benchmark --graph``.

Four runs on this machine, one after the other, each with a ROS_DOMAIN_ID of its own (unique on
the machine, held with a lock file as the tests do) and discovery confined to localhost. In the
realtime runs the nodes use the wall clock (``use_sim_time`` false, as on a robot, and the plant
publishes no /clock, ``publish_clock`` false, as a robot publishes none; ``sim_time`` makes them
follow the plant's /clock):

1. the graph: panda_sim (``mode: realtime``), ekf_observer, impedance_controller and the recorder,
   each a separate process (the installed console scripts, as ``ros2 run`` starts them);
2. ``bringup``: the same nodes (without the momentum observer) in one process, the recorder in
   its own (in the loop's process the recorder's ~10 kHz of callbacks and bag writes would
   compete with the loop for the Python interpreter lock);
3. the baseline: a bare rclpy ping-pong between two processes (``python -m
   sensorless_impedance.benchmarks.graph ping|pong``): a JointState sent at 1 kHz from a steady
   timer, answered at once with a Float64MultiArray; the EventsExecutor and the realtime QoS,
   as the graph uses;
4. lockstep through DDS: panda_sim, impedance_controller and ekf_observer as three processes in
   ``mode: lockstep`` (every sample waits for its command and estimate), 10 s simulated: the
   real-time factor from the plant's joint-state publication times.

Every figure comes from the processes' own timestamps (``time.monotonic_ns``, one clock for all
the processes of the machine), written at shutdown to ``stats_file`` (.npz, see
:class:`~sensorless_impedance.nodes.timing.TimingLog`):

- plant cycle period: the differences of the 1 kHz timer's callback times;
- state-to-command latency of sample k: the plant's receipt of the command the controller
  published for joint state k (the first receipt after its publication: commands arrive in
  order) minus the plant's publication of joint state k. Both publication times are taken just
  before the ``publish`` call, as the ping-pong's send time: the plant, at a higher priority,
  can take a command before the controller's call returns (when the controller is preempted). A
  joint state the controller never answered (dropped by the best-effort stream) counts in
  ``unanswered``;
- late cycles: cycles (from the first answered joint state on) whose tick came before the
  command for the joint state it steps from: the plant then held an older command. The success
  rate is the share of on-time cycles in every sliding window of 100 cycles (min and mean).
  Also reported: the cycles in which no command at all arrived, which is all the plant can
  count (a Float64MultiArray command names no joint state), and which misses a loop that runs
  a sample behind (one command per cycle, each one cycle late);
- observer latency: the controller's receipt of the EKF's wrench estimate stamped k minus the
  plant's publication of joint state k;
- CPU share of each process over the run (``/proc/PID/stat`` utime + stime, one core = 1.0).

Nothing here asserts a time.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..nodes.domains import held_domain_id

NS_PER_SAMPLE = 1_000_000  # stamp of sample k = k * 1 ms [ns]
WINDOW = 100  # cycles of the success-rate window
MAX_MISSED = 20  # consecutive missing cycles that make a Panda (and panda_sim) stop [cycles]
#: SCHED_FIFO priority of each process with the ``fifo`` option: the plant first, then the
#: controller, then the EKF; the recorder stays on the default scheduler.
FIFO_PRIORITY = {"panda_sim": 30, "bringup": 30, "impedance_controller": 20, "ekf_observer": 10,
                 "ping": 30, "pong": 20}
_DOMAIN_IDS = range(100, 30, -1)  # from the top: the tests hand out 30.. upwards
_CLK_TCK = os.sysconf("SC_CLK_TCK")
_LOST_NS = 10_000_000  # a command received more than 10 ms after its publication: lost [ns]
_START_TIMEOUT_S = 120.0  # wall time for the processes to start and connect [s]


# --- statistics ---------------------------------------------------------------------------
def _pcts(ns: np.ndarray, qs=(50, 99, 99.9)) -> dict:
    """Percentiles and max of times in ns, in us (nan when empty)."""
    us = np.asarray(ns, dtype=float) / 1e3
    out = {f"p{q:g}".replace(".", ""): (float(np.percentile(us, q)) if us.size else math.nan)
           for q in qs}
    out["max"] = float(us.max()) if us.size else math.nan
    out["n"] = int(us.size)
    return out


def _publication_times(js_pub: np.ndarray) -> np.ndarray:
    """t[k] = publication time of joint state k [ns] (-1 where unknown)."""
    k = js_pub[:, 0]
    t = np.full(int(k.max()) + 1 if k.size else 0, -1, dtype=np.int64)
    t[k] = js_pub[:, 1]
    return t


def _reflexes(fresh: np.ndarray, max_missed: int = MAX_MISSED) -> int:
    """Runs of at least ``max_missed`` consecutive cycles that are not ``fresh``."""
    edges = np.diff(np.concatenate(([1], fresh.astype(np.int8), [1])))
    starts, ends = np.flatnonzero(edges == -1), np.flatnonzero(edges == 1)
    return int(((ends - starts) >= max_missed).sum())


def _success_figures(fresh: np.ndarray) -> dict:
    """Share of stale cycles, the success rate over every ``WINDOW``-cycle window (min and
    mean) and the runs of >= MAX_MISSED stale cycles, from one bool per cycle."""
    if fresh.size >= WINDOW:
        c = np.concatenate(([0], np.cumsum(fresh)))
        rates = (c[WINDOW:] - c[:-WINDOW]) / WINDOW
    else:
        rates = np.array([fresh.mean()]) if fresh.size else np.array([math.nan])
    return {"ratio": float(1.0 - fresh.mean()) if fresh.size else math.nan,
            "min_success_rate": float(rates.min()), "mean_success_rate": float(rates.mean()),
            "reflexes": _reflexes(fresh)}


def plant_figures(plant) -> dict:
    """Cycle period and the cycles without any command, from the plant's timing file (a mapping
    of arrays): what the plant itself counts (it cannot tell which joint state a command
    answers, so a command one sample behind counts as fresh; see :func:`loop_figures`)."""
    tick = plant["tick"][:, 1]
    n_cmd = plant["commands"][:, 1]
    fresh_any = np.flatnonzero(n_cmd > 0)
    fresh = (n_cmd[fresh_any[0]:] > 0) if fresh_any.size else np.zeros(0, bool)
    s = _success_figures(fresh)
    return {
        "cycles": int(fresh.size),
        "period_us": _pcts(np.diff(tick), (50, 99)),
        "no_command_cycle_ratio": s["ratio"],
        "no_command_min_success_rate": s["min_success_rate"],
        "tick_window_ns": (int(tick[0]), int(tick[-1])) if tick.size else (0, 0),
    }


def _answers(plant, controller):
    """Pair each command with its receipt: (k, got, r, pub), where k[i] is the joint state the
    i-th command answers, got[i] whether it was received (within _LOST_NS) and r[i] when, and
    pub[k] the publication time of joint state k (-1 where unknown)."""
    pub = _publication_times(plant["js_pub"])
    recv = np.sort(plant["cmd_recv"][:, 1])
    cmd = controller["cmd_pub"]
    k = cmd[:, 0] // NS_PER_SAMPLE
    ok = (k < pub.size)
    k, t_cmd = k[ok], cmd[ok, 1]
    i = np.searchsorted(recv, t_cmd)
    got = i < recv.size
    # A receipt after several publications answers the last of them (in order, the others
    # were lost): the earlier ones are unanswered.
    got[:-1] &= i[1:] != i[:-1]
    r = recv[np.minimum(i, recv.size - 1)]
    got &= (r - t_cmd < _LOST_NS) & (pub[k] >= 0)
    return k, got, r, pub


def cycle_on_time(plant, controller) -> tuple[np.ndarray, np.ndarray]:
    """(tick times [ns], on time) of every cycle from the first answered joint state on.

    Cycle k (the plant's tick that steps [t_k, t_k+1]) is on time iff the command the controller
    computed from joint state k was received before that tick; otherwise the plant applied an
    older command (it holds the last one), as a Panda counts a command whose message id is not
    the current state's. ``~on_time`` are the late cycles.
    """
    k, got, r, _ = _answers(plant, controller)
    tick = _publication_times(plant["tick"])  # tick[k] = time of the tick stepping [k, k+1]
    received = np.full(tick.size, np.iinfo(np.int64).max)
    kk = k[got]
    inside = kk < tick.size
    received[kk[inside]] = r[got][inside]
    ticked = np.flatnonzero(tick >= 0)
    on_time = received[ticked] < tick[ticked]
    answered = np.flatnonzero(on_time)
    start = answered[0] if answered.size else ticked.size
    return tick[ticked][start:], on_time[start:]


def loop_figures(plant, controller) -> dict:
    """State-to-command and observer latencies, and the late cycles (:func:`cycle_on_time`),
    from the plant's and the controller's files."""
    k, got, r, pub = _answers(plant, controller)
    latency = r[got] - pub[k[got]]
    _, on_time = cycle_on_time(plant, controller)
    s = _success_figures(on_time)
    w = controller["wrench_recv"]
    wk = w[:, 0] // NS_PER_SAMPLE
    _, first = np.unique(wk, return_index=True)  # the first receipt of each stamp
    wk, wt = wk[first], w[first, 1]
    wok = (wk < pub.size) & (pub[np.minimum(wk, pub.size - 1)] >= 0)
    n_js = int((pub >= 0).sum())
    return {
        "latency_us": _pcts(latency),
        "unanswered": n_js - int(got.sum()),
        "joint_states": n_js,
        "late_cycle_ratio": s["ratio"],
        "min_success_rate": s["min_success_rate"],
        "mean_success_rate": s["mean_success_rate"],
        # runs of >= MAX_MISSED late cycles: communication_constraints_violation reflexes a
        # Panda would raise (the benchmark's plant has the reflex off to measure the whole run)
        "reflexes": s["reflexes"],
        "observer_latency_us": _pcts(wt[wok] - pub[wk[wok]], (50, 99)),
    }


def ping_figures(rtt_ns: np.ndarray) -> dict:
    return {"latency_us": _pcts(rtt_ns)}


# --- processes ----------------------------------------------------------------------------


def _cpu_ticks(pid: int) -> int | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15 of stat)


class _Processes:
    """Started processes, their CPU ticks sampled over time, stopped with SIGINT at the end."""

    def __init__(self, env: dict, logs: Path):
        self.env, self.logs = env, logs
        self.procs: dict[str, subprocess.Popen] = {}
        self.samples: list[tuple[int, dict[str, int]]] = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = (self.logs / f"{name}.log").open("w")
        env = dict(self.env)
        env["SENSORLESS_IMPEDANCE_REALTIME"] = _process_options(env.get(
            "SENSORLESS_IMPEDANCE_REALTIME", ""), name)
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
        self.procs[name] = p
        return p

    def sample(self) -> None:
        now = time.monotonic_ns()
        ticks = {n: t for n, p in self.procs.items() if (t := _cpu_ticks(p.pid)) is not None}
        self.samples.append((now, ticks))

    def wait(self, name: str, timeout_s: float, period_s: float = 0.1) -> bool:
        """Sample the CPU ticks until process ``name`` ends (True) or the timeout (False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.sample()
            if self.procs[name].poll() is not None:
                return True
            if any(p.poll() not in (None, 0) for p in self.procs.values()):
                return False
            time.sleep(period_s)
        return False

    def cpu_share(self, window_ns: tuple[int, int]) -> dict[str, float]:
        """CPU time / wall time of each process over the samples inside ``window_ns``."""
        inside = [s for s in self.samples if window_ns[0] <= s[0] <= window_ns[1]]
        if len(inside) < 2:
            inside = self.samples[-2:]
        (t0, a), (t1, b) = inside[0], inside[-1]
        wall = max(t1 - t0, 1) / 1e9
        return {n: (b[n] - a[n]) / _CLK_TCK / wall for n in a if n in b}

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def _process_options(options: str, name: str) -> str:
    """The options of one process: ``fifo`` becomes ``fifo:PRIORITY`` of
    :data:`FIFO_PRIORITY` (dropped for a process not listed there)."""
    out = []
    for o in filter(None, (o.strip() for o in options.split(","))):
        if o == "fifo":
            if name not in FIFO_PRIORITY:
                continue
            o = f"fifo:{FIFO_PRIORITY[name]}"
        out.append(o)
    return ",".join(out)


def _exe(name: str) -> str:
    exe = Path(sys.executable).parent / name
    if not exe.is_file():
        raise FileNotFoundError(f"{exe} is not installed (bash scripts/setup_venv.sh installs it)")
    return str(exe)


def _env(domain: int, realtime_options: str) -> dict:
    env = os.environ.copy()
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["SENSORLESS_IMPEDANCE_REALTIME"] = realtime_options
    return env


def _params_file() -> str:
    from ..core.resources import config_dir

    return str(config_dir() / "panda.yaml")


def _run_graph(tmp: Path, seconds: float, scenario: str, rt: str, one_process: bool,
               sim_time: bool = False, record: bool = True) -> dict:
    tag = "bringup" if one_process else "graph"
    folder = tmp / tag
    folder.mkdir()
    plant_stats, ctrl_stats = folder / "plant.npz", folder / "controller.npz"
    with held_domain_id(_DOMAIN_IDS) as domain:
        procs = _Processes(_env(domain, rt), folder)
        base = ["--ros-args", "--params-file", _params_file()]
        clock = f"use_sim_time:={'true' if sim_time else 'false'}"
        # The plant starts once every subscriber of /joint_states is there (the controller, the
        # EKF, the recorder) and discovery has settled: an endpoint that matches during the run
        # can stall the plant's executor (docs/late_joiners.md).
        plant_p = ["mode:=realtime", f"scenario:={scenario}", f"duration:={seconds}",
                   "exit_when_done:=true", f"stats_file:={plant_stats}",
                   "max_missed_cycles:=1000000", f"autostart_subscribers:={2 + int(record)}",
                   "autostart_delay:=1.0",
                   # On the wall clock the nodes need no /clock, and a robot publishes none.
                   f"publish_clock:={'true' if sim_time else 'false'}"]
        ctrl_p = ["mode:=realtime", f"stats_file:={ctrl_stats}", clock]
        ekf_p = ["mode:=realtime", clock]
        try:
            # The recorder is its own process in both runs: in the loop's process its ~10 kHz
            # of callbacks and bag writes would compete with the loop for the interpreter lock.
            if record:
                procs.start("recorder", [_exe("recorder"), *base, "-p",
                                         f"output:={folder / 'bag'}", "-p", clock])
            if one_process:
                argv = [_exe("bringup"), "--no-momentum", *base]
                for node, ps in (("panda_sim", plant_p), ("impedance_controller", ctrl_p),
                                 ("ekf_observer", ekf_p)):
                    for p in ps:
                        argv += ["-p", f"{node}:{p}"]
                procs.start("bringup", argv)
                main = "bringup"
            else:
                procs.start("ekf_observer", [_exe("ekf_observer"), *base,
                                             *(a for p in ekf_p for a in ("-p", p))])
                procs.start("impedance_controller",
                            [_exe("impedance_controller"), *base,
                             *(a for p in ctrl_p for a in ("-p", p))])
                procs.start("panda_sim", [_exe("panda_sim"), *base,
                                          *(a for p in plant_p for a in ("-p", p))])
                main = "panda_sim"
            if not procs.wait(main, _START_TIMEOUT_S + seconds):
                raise RuntimeError(f"{tag}: {main} did not finish (logs in {folder})")
        finally:
            procs.stop()
    if not plant_stats.is_file() or not ctrl_stats.is_file():
        raise RuntimeError(f"{tag}: no timing files written (logs in {folder})")
    with np.load(plant_stats) as plant, np.load(ctrl_stats) as ctrl:
        figs = plant_figures(plant)
        figs.update(loop_figures(plant, ctrl))
    figs["cpu_share"] = procs.cpu_share(figs.pop("tick_window_ns"))
    return figs


def lockstep_figures(plant) -> dict:
    """Real-time factor of a lockstep run from the plant's joint-state publication times."""
    t = plant["js_pub"][:, 1]
    wall = (t[-1] - t[0]) / 1e9 if t.size > 1 else math.nan
    simulated = (t.size - 1) * NS_PER_SAMPLE / 1e9
    return {"samples": int(t.size), "simulated_s": simulated, "wall_s": wall,
            "real_time_factor": simulated / wall if wall > 0 else math.nan,
            "sample_period_us": _pcts(np.diff(t), (50, 99))}


def _run_lockstep(tmp: Path, seconds: float, scenario: str, rt: str) -> dict:
    """panda_sim (lockstep, waiting for the EKF's estimate of each sample), ekf_observer and
    impedance_controller as three processes; ``seconds`` of simulated time."""
    folder = tmp / "lockstep"
    folder.mkdir()
    plant_stats = folder / "plant.npz"
    with held_domain_id(_DOMAIN_IDS) as domain:
        procs = _Processes(_env(domain, rt), folder)
        base = ["--ros-args", "--params-file", _params_file()]
        try:
            procs.start("ekf_observer", [_exe("ekf_observer"), *base])
            procs.start("impedance_controller", [_exe("impedance_controller"), *base])
            procs.start("panda_sim", [_exe("panda_sim"), *base, "-p", f"scenario:={scenario}",
                                      "-p", f"duration:={seconds}", "-p", "exit_when_done:=true",
                                      "-p", f"stats_file:={plant_stats}"])
            if not procs.wait("panda_sim", _START_TIMEOUT_S + 20 * seconds):
                raise RuntimeError(f"lockstep: panda_sim did not finish (logs in {folder})")
        finally:
            procs.stop()
    with np.load(plant_stats) as plant:
        figs = lockstep_figures(plant)
        t = plant["js_pub"][:, 1]
    figs["cpu_share"] = procs.cpu_share((int(t[0]), int(t[-1])))
    return figs


def _run_baseline(tmp: Path, seconds: float, rt: str) -> dict:
    folder = tmp / "baseline"
    folder.mkdir()
    out = folder / "ping.npz"
    with held_domain_id(_DOMAIN_IDS) as domain:
        procs = _Processes(_env(domain, rt), folder)
        mod = [sys.executable, "-m", "sensorless_impedance.benchmarks.graph"]
        try:
            procs.start("pong", [*mod, "pong"])
            procs.start("ping", [*mod, "ping", "--seconds", str(seconds), "--out", str(out)])
            if not procs.wait("ping", _START_TIMEOUT_S + seconds):
                raise RuntimeError(f"baseline: ping did not finish (logs in {folder})")
        finally:
            procs.stop()
    with np.load(out) as data:
        figs = ping_figures(data["rtt"])
        window = (int(data["window"][0]), int(data["window"][1]))
    figs["cpu_share"] = procs.cpu_share(window)
    return figs


def run_graph_benchmark(seconds: float = 60.0, scenario: str = "paper",
                        realtime_options: str = "gc,fifo", bringup: bool = True,
                        baseline: bool = True, sim_time: bool = False,
                        keep: str | Path | None = None, record: bool = True,
                        lockstep: bool = True) -> dict:
    """Run the graph, bringup and the baseline for ``seconds`` of wall time each; the figures.

    ``realtime_options``: ``$SENSORLESS_IMPEDANCE_REALTIME`` of every process (see
    :func:`~sensorless_impedance.nodes.runtime.apply_realtime_options`). ``sim_time``: the
    nodes other than the plant follow its /clock (``use_sim_time``); by default they use the
    wall clock, as they would on a robot (realtime mode runs on the wall clock anyway).
    ``keep``: a folder that keeps each run's timing files, logs and bag (default: deleted).
    ``record``: run the recorder (off: to measure what recording costs). ``lockstep``: also
    run the three nodes in lockstep mode as separate processes for ``min(seconds, 10)``
    simulated seconds and report its real-time factor.
    """
    if not seconds > 0.0:
        raise ValueError(f"seconds must be positive, got {seconds!r}")
    if keep is not None:
        Path(keep).mkdir(parents=True, exist_ok=True)
    folder = (tempfile.TemporaryDirectory(prefix="graph_benchmark_") if keep is None
              else contextlib.nullcontext(keep))
    with folder as tmp:
        tmp = Path(tmp)
        try:
            runs = {"graph": _run_graph(tmp, seconds, scenario, realtime_options, False,
                                        sim_time, record)}
            if bringup:
                runs["bringup"] = _run_graph(tmp, seconds, scenario, realtime_options, True,
                                             sim_time, record)
            if baseline:
                runs["baseline"] = _run_baseline(tmp, seconds, realtime_options)
            if lockstep:
                runs["lockstep"] = _run_lockstep(tmp, min(seconds, 10.0), scenario,
                                                 realtime_options)
        except RuntimeError as e:
            if keep is not None:
                raise
            # The temporary folder goes with the exception: its logs are kept for the reader.
            kept = Path(tempfile.mkdtemp(prefix="graph_benchmark_failed_"))
            shutil.copytree(tmp, kept, dirs_exist_ok=True)
            raise RuntimeError(f"{e}; every log kept in {kept}") from e
    g = runs["graph"]
    nan = math.nan
    return {
        "seconds": seconds,
        "realtime_options": realtime_options,
        "sim_time": sim_time,
        "record": record,
        "latency_p50_us": g["latency_us"]["p50"],
        "latency_p99_us": g["latency_us"]["p99"],
        "latency_p999_us": g["latency_us"]["p999"],
        "late_cycle_ratio": g["late_cycle_ratio"],
        "min_success_rate": g["min_success_rate"],
        "baseline_latency_p99_us": runs.get("baseline", {}).get("latency_us", {}).get("p99", nan),
        "bringup_latency_p99_us": runs.get("bringup", {}).get("latency_us", {}).get("p99", nan),
        "lockstep_real_time_factor": runs.get("lockstep", {}).get("real_time_factor", nan),
        "runs": runs,
    }


def _cpu_line(run: dict) -> str:
    return "  CPU share (1 = one core): " + ", ".join(
        f"{n} {v:.2f}" for n, v in run["cpu_share"].items())


def format_graph_benchmark(r: dict) -> str:
    lines = [f"{r['seconds']:g} s per run, realtime options {r['realtime_options'] or 'none'!r}, "
             f"{'sim time (/clock)' if r.get('sim_time') else 'wall clock'} in the nodes"
             + ("" if r.get("record", True) else ", no recorder")]
    for name, f in r["runs"].items():
        if name == "lockstep":
            p = f["sample_period_us"]
            lines.append("lockstep (3 processes, through DDS):")
            lines.append(f"  {f['simulated_s']:g} s simulated in {f['wall_s']:.2f} s: real-time "
                         f"factor {f['real_time_factor']:.2f}; sample period p50 {p['p50']:.1f} "
                         f"p99 {p['p99']:.1f} us")
            lines.append(_cpu_line(f))
            continue
        lat = f["latency_us"]
        lines.append(f"{name}:")
        if "period_us" in f:
            p = f["period_us"]
            lines.append(f"  plant cycle period       p50 {p['p50']:8.1f}  p99 {p['p99']:8.1f}  "
                         f"max {p['max']:8.1f} us ({f['cycles']} cycles)")
        label = "state-to-command latency" if "period_us" in f else "ping-pong round trip    "
        lines.append(f"  {label} p50 {lat['p50']:8.1f}  p99 {lat['p99']:8.1f}  "
                     f"p99.9 {lat['p999']:8.1f}  max {lat['max']:8.1f} us")
        if "period_us" in f:
            lines.append(f"  late cycles {100 * f['late_cycle_ratio']:.3f} % (the command for "
                         f"joint state k not in before tick k), success rate over {WINDOW}-cycle "
                         f"windows min {f['min_success_rate']:.2f} mean "
                         f"{f['mean_success_rate']:.4f}; {f['unanswered']} of "
                         f"{f['joint_states']} joint states unanswered; "
                         f"{f['reflexes']} runs of >= {MAX_MISSED} late cycles (reflexes)")
            lines.append(f"  cycles without any command {100 * f['no_command_cycle_ratio']:.3f} % "
                         f"(what the plant counts), min success rate "
                         f"{f['no_command_min_success_rate']:.2f}")
            o = f["observer_latency_us"]
            lines.append(f"  observer latency         p50 {o['p50']:8.1f}  p99 {o['p99']:8.1f} us")
        lines.append(_cpu_line(f))
    base = r.get("baseline_latency_p99_us", math.nan)
    if math.isfinite(base) and base > 0.0:
        lines.append("p99 latency over the ping-pong's p99 round trip (same run): " + ", ".join(
            f"{name} {f['latency_us']['p99'] / base:.2f}x" for name, f in r["runs"].items()
            if name in ("graph", "bringup")))
    return "\n".join(lines)


# --- the baseline's two processes ---------------------------------------------------------
def _ping_pong(argv: list[str] | None = None) -> int:
    import argparse

    import rclpy
    from rclpy.clock import Clock, ClockType
    from rclpy.executors import ExternalShutdownException
    from rclpy.task import Future
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from ..core.conventions import JOINT_NAMES
    from ..nodes import qos
    from ..nodes.runtime import apply_realtime_options, make_executor

    parser = argparse.ArgumentParser(prog="graph_benchmark", description="the bare baseline")
    parser.add_argument("role", choices=("ping", "pong"))
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", default="ping.npz")
    args = parser.parse_args(argv)
    stream = qos.REALTIME_STREAM
    apply_realtime_options(only=("fifo", "cpu"))
    rclpy.init()
    node = rclpy.create_node(f"baseline_{args.role}")
    n = int(round(args.seconds * 1000))
    sent = np.zeros(n, dtype=np.int64)
    rtt = np.zeros(n, dtype=np.int64)
    got = np.zeros(n, dtype=bool)
    state = {"i": 0, "t0": 0, "t1": 0}
    js = JointState()
    js.name = list(JOINT_NAMES)
    js.position = js.velocity = js.effort = [0.0] * 7
    reply = Float64MultiArray()
    reply.data = [0.0] * 7
    done = Future()
    if args.role == "pong":
        pub = node.create_publisher(Float64MultiArray, "/baseline/reply", stream)

        def on_state(msg):
            reply.data[0] = float(msg.header.stamp.nanosec)
            pub.publish(reply)

        node.create_subscription(JointState, "/baseline/state", on_state, stream)
    else:
        pub = node.create_publisher(JointState, "/baseline/state", stream)

        def on_reply(msg):
            i = int(msg.data[0])
            if 0 <= i < n and not got[i]:
                rtt[i] = time.monotonic_ns() - sent[i]
                got[i] = True

        node.create_subscription(Float64MultiArray, "/baseline/reply", on_reply, stream)

        def on_tick():
            if pub.get_subscription_count() == 0 and state["i"] == 0:
                return  # not connected yet
            i = state["i"]
            if i >= n:
                state["t1"] = time.monotonic_ns()
                done.set_result(True)
                timer.cancel()
                return
            if i == 0:
                state["t0"] = time.monotonic_ns()
            js.header.stamp.nanosec = i
            sent[i] = time.monotonic_ns()
            pub.publish(js)
            state["i"] = i + 1

        timer = node.create_timer(0.001, on_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
    apply_realtime_options(only=("gc",))
    executor = make_executor()
    executor.add_node(node)
    try:
        while rclpy.ok() and not done.done():
            executor.spin_once(timeout_sec=0.1)
        deadline = time.monotonic() + 0.2  # the last replies
        while rclpy.ok() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if args.role == "ping":
            np.savez(args.out, rtt=rtt[got], window=np.array([state["t0"], state["t1"]]))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(_ping_pong())
