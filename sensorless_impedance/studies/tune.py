"""Tune an observer's parameters by replaying a bag: Optuna's multi-objective search.

    sensorless-impedance tune BAG --observer NAME [--trials N] [--workers N] [--address ADDR]
                              [--no-truth] [--max-delay-ms MS] [--seed S] --out FILE.yaml
                              [--json]

Each trial replays the bag's joint states (:class:`BagSeries`, read and decoded once) through
the observer with one set of parameters, in the core's pipeline
(:meth:`.core.observer_pipeline.ObserverPipeline.run`), and scores two objectives, both
minimised (:func:`evaluate`):

- with ground truth (``/panda_sim/external_joint_torques`` in the bag, unless ``--no-truth``):
  ``rmse`` = the mean over the joints of the RMSE against the truth [Nm], ``delay_ms`` = the
  largest |delay| over the joints [ms] (:func:`.core.metrics.delay_ms`, as ``analyze`` reports);
- without (a robot's free-motion log): ``rmse`` = the residual, the mean over the joints of the
  RMS of the estimate over the free motion [Nm] (the truth there is zero), and ``delay_ms`` =
  the largest delay with which the observer follows known torque steps injected into its input
  (:func:`injected_steps`), with the constraint that it reports them at their size (the step's
  settled mean within :data:`STEP_GAIN_TOLERANCE` of it on every joint). The steps keep the
  objective from being won by a filter that never moves: it has no residual, but reports no
  step.

An injected step ``d`` (7,) [Nm] enters the observer's input with the motion unchanged:

- observers whose input is the applied torque (``ekf_commanded_torque``, ``momentum``): the
  effort becomes ``effort + d``. The robot moved as it did, so the torques that moved it are
  unchanged: the observer sees ``d`` more motor torque than explains the motion, which is what an
  external torque ``-d`` looks like. The expected response is ``-d``.
- the paper's EKF, whose input is the controller's reference: its model is ``B qdd = Bc(q)
  (Kp (q_d - q) + Kd (qd_d - qd) + Ki (int q_d - int q)) + tau_ext`` (Bc the controller's
  inertia, which shapes its PID). Adding ``delta = Kp^-1 Bc(q)^-1 d`` to the reference's ``q_d``
  (q at the sample whose reference it is) adds ``d`` to the PID torque the model predicts,
  again with the motion unchanged: the filter explains the missing motion with ``tau_ext =
  -d``. The expected response is ``-d`` as well.

The response is the estimate with the steps minus the estimate without (two replays a trial).

The search space is every numeric, not read-only parameter of the observer's group
(:data:`.core.params.SPECS`) configured with positive values: one scalar each, log-uniform, a
factor on the configured per-joint vector within ``[1e-3, 1e3]`` and within the ParamSpec's
bounds (:func:`search_space`). The study
samples with TPE (multi-objective, with the step constraint); its first trial is the configured
parameters. The Pareto front is printed and plotted (``FILE.png`` next to ``--out``), and the
chosen point (the lowest ``rmse`` on the front with ``delay_ms <= --max-delay-ms``, else the
lowest delay) is written as a ROS params file (the observer node's section of
config/panda.yaml, only the tuned parameters) for ``--params-file`` and ``ros2 run``.

Where trials run: with one worker and no cluster, in this process. With ``--workers N`` (N > 1)
or a cluster (``--address``, else ``$RAY_ADDRESS``), each trial's :func:`evaluate` (a plain
top-level function of picklable arguments) is a Ray task, N in flight, on the engine the sweep
uses (:mod:`.engine`: a local Ray of N CPUs, or the cluster); the bag's series is put in Ray's
object store once and every task reads it from there. The driver keeps the study (Optuna's
ask and tell) and tells the results in the trials' order, so that the next point is asked
after the same results whatever order the tasks finish in: the same seed and number of
workers give the same trials and the same front, locally or on a cluster. With more workers
more points are asked before the results of the earlier ones are known: the configured point
and the sampler's random start-up trials (:data:`STARTUP_TRIALS`) are the same for any number
of workers, the points TPE chooses after them are not.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import metrics
from ..core.config_file import NODE_GROUPS
from ..core.conventions import N_JOINTS, Topics
from ..core.observer_pipeline import ObserverPipeline
from ..core.observers import REFERENCE, make_observer, observer_entry
from ..core.params import SPECS, make_config
from ..core.series import JointStateSeries
from .engine import cluster_address, ray_engine, run_in_flight

#: Largest lag searched for a delay [s] (as ``analyze``).
MAX_LAG_S = 0.2
#: Injected steps: amplitude per joint [Nm], time on and off [s], first start [s].
STEP_AMPLITUDE_NM = (2.0, 2.0, 2.0, 2.0, 1.0, 1.0, 1.0)
STEP_ON_S = 0.5
STEP_OFF_S = 0.5
STEP_START_S = 1.0
#: A step counts as reported when its settled mean (second half of the step) is within this
#: fraction of its size.
STEP_GAIN_TOLERANCE = 0.2
#: Factor range of the search around the configured value of each parameter.
SEARCH_FACTOR = 1e3
#: Trials Optuna's TPE draws at random before it models the results (its ``n_startup_trials``).
STARTUP_TRIALS = 10
#: Default bound on the chosen point's delay [ms].
MAX_DELAY_MS = 15.0
#: Node section of each observer group in a params file (config/panda.yaml).
GROUP_NODES = {group: node for node, group in NODE_GROUPS.items()}


# --------------------------------------------------------------------------------------------
# The bag, read once
# --------------------------------------------------------------------------------------------
@dataclass
class BagSeries:
    """What a trial replays, decoded once (picklable: arrays and plain values).

    Attributes:
        path: the bag.
        q, qd, effort: joint states (N, 7) [rad, rad/s, Nm] in URDF order.
        reference: the controller's reference logged with each sample (N, 21), or None.
        truth: ground-truth tau_ext at each sample (N, 7) [Nm] (NaN rows where it has none), or
            None (no truth, or not to be used).
        dt: sample period [s].
        groups: the configured values of every observer group and of the controller (the bag's
            run configuration over the params file), group -> {name: value}.
    """

    path: str
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray
    reference: np.ndarray | None
    truth: np.ndarray | None
    dt: float
    groups: dict

    @property
    def duration_s(self) -> float:
        return len(self.q) * self.dt


def load_bag_series(path: str | Path, observer: str, *, use_truth: bool = True,
                    params_file: str | Path | None = None) -> BagSeries:
    """Read the bag's inputs for ``observer`` (and its truth, if asked and present) once.

    Raises:
        ValueError: the observer is unknown, or the bag lacks what it needs.
    """
    from .replay import observer_values, read_inputs, replay_arrays

    entry = observer_entry(observer)
    bag = read_inputs(path, observer)
    js, q, qd, effort, stamp, dt = replay_arrays(bag)
    groups = {g: observer_values(bag, g, params_file) for g in ("ekf", "ekf_commanded",
                                                                  "momentum", "controller")}
    reference = None
    if entry.input == REFERENCE:
        from .replay import references

        reference = np.ascontiguousarray(references(bag, js, observer))
    truth = None
    series = bag.topics.get(Topics.TRUTH_TORQUES)
    if use_truth and isinstance(series, JointStateSeries) and len(series.stamp_ns):
        from ..core.conventions import JOINT_NAMES

        index = [list(series.names).index(n) for n in JOINT_NAMES]
        where = {int(t): i for i, t in enumerate(series.stamp_ns)}
        rows = np.array([where.get(int(t), -1) for t in stamp])
        truth = np.full((len(stamp), N_JOINTS), np.nan)
        ok = rows >= 0
        truth[ok] = np.asarray(series.effort, dtype=float)[rows[ok]][:, index]
        if ok.sum() < 3:
            truth = None
    return BagSeries(str(path), q, qd, effort, reference, truth, dt, groups)


# --------------------------------------------------------------------------------------------
# One trial
# --------------------------------------------------------------------------------------------
def injected_steps(n: int, dt: float) -> np.ndarray:
    """The torque steps d (n, 7) [Nm] injected into the input: joint j steps to
    ``STEP_AMPLITUDE_NM[j]`` for ``STEP_ON_S``, then rests ``STEP_OFF_S``, the joints in turn,
    from ``STEP_START_S`` on (as many rounds as the recording holds)."""
    d = np.zeros((n, N_JOINTS))
    on, off, t0 = (int(round(s / dt)) for s in (STEP_ON_S, STEP_OFF_S, STEP_START_S))
    k, j = t0, 0
    while k + on <= n:
        d[k:k + on, j] = STEP_AMPLITUDE_NM[j]
        k += on + off
        j = (j + 1) % N_JOINTS
    return d


def _config(series: BagSeries, observer: str, params: dict):
    group = observer_entry(observer).group
    values = dict(series.groups[group])
    for name, value in params.items():
        values[name] = (tuple(float(v) for v in np.broadcast_to(value, (N_JOINTS,)))
                        if isinstance(values.get(name), tuple) else float(value))
    return make_config(group, values, where=f"{group} (trial parameters)")


def _replay(series: BagSeries, observer: str, cfg, effort, reference) -> tuple[np.ndarray, int]:
    """tau_ext (N, 7) [Nm] of one replay and the number of faults the pipeline counted."""
    controller = make_config("controller", series.groups["controller"])
    obs = make_observer(observer, cfg, series.dt, controller=controller)
    pipeline = ObserverPipeline(obs)
    tau, _ = pipeline.run(series.q, series.qd, effort, reference, wrench=False)
    return tau, sum(pipeline.faults.counts.values())


def _delay(est: np.ndarray, truth: np.ndarray, dt: float) -> np.ndarray:
    """|delay| per joint [ms] (NaN for a constant column)."""
    return np.abs(metrics.delay_ms(est, truth, dt, MAX_LAG_S))


def _max(values) -> float:
    finite = np.asarray(values, dtype=float)
    finite = finite[np.isfinite(finite)]
    return float(finite.max()) if finite.size else math.inf


def evaluate(series: BagSeries, observer: str, params: dict) -> dict:
    """One trial: replay ``series`` through ``observer`` with ``params`` (its group's values to
    change, {name: scalar or (7,)}) and score it (see the module docstring).

    Returns:
        ``{"rmse" [Nm], "delay_ms" [ms], "feasible": bool, "objective": "truth" |
        "injected_steps", "joints": {"rmse": [7], "delay_ms": [7]}, ...}``; without truth also
        ``"step_gain": [7]`` (the settled mean of the response over the step's size, 1 is exact)
        and ``"step_rmse"`` [Nm]. A replay that fails (e.g. a diverging filter) scores
        ``inf`` with its ``"error"``.
    """
    try:
        cfg = _config(series, observer, params)
        if series.truth is not None:
            return _score_truth(series, observer, cfg)
        return _score_steps(series, observer, cfg)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as err:
        return {"rmse": math.inf, "delay_ms": math.inf, "feasible": False, "error": str(err),
                "objective": "truth" if series.truth is not None else "injected_steps"}


def _score_truth(series: BagSeries, observer: str, cfg) -> dict:
    tau, faults = _replay(series, observer, cfg, series.effort, series.reference)
    ok = np.all(np.isfinite(series.truth), axis=1)
    est, truth = tau[ok], series.truth[ok]
    if not np.all(np.isfinite(est)):
        raise ValueError("the estimate is not finite")
    rmse = metrics.rmse(est, truth)
    delay = _delay(est, truth, series.dt)
    return {"rmse": float(np.mean(rmse)), "delay_ms": _max(delay), "feasible": True,
            "objective": "truth", "faults": faults,
            "joints": {"rmse": rmse.tolist(), "delay_ms": delay.tolist()}}


def _injected_inputs(series: BagSeries, observer: str, cfg, d: np.ndarray):
    """(effort, reference) with the steps ``d`` injected (module docstring)."""
    if observer_entry(observer).input != REFERENCE:
        return series.effort + d, series.reference
    controller = make_config("controller", series.groups["controller"])
    obs = make_observer(observer, cfg, series.dt, controller=controller)
    model = obs.filter.pid_model if obs.filter.pid_model is not None else obs.model
    kp = np.asarray(controller.kp, dtype=float)
    ref = series.reference.copy()
    # sample k takes the reference of sample k - 1: its q_d carries the step of sample k
    for k in np.flatnonzero(np.any(d[1:] != 0.0, axis=1)) + 1:
        B = model.mass_matrix(series.q[k - 1])
        ref[k - 1, N_JOINTS:2 * N_JOINTS] += np.linalg.solve(B, d[k]) / kp
    return series.effort, ref


def _score_steps(series: BagSeries, observer: str, cfg) -> dict:
    n, dt = len(series.q), series.dt
    d = injected_steps(n, dt)
    stepped = np.flatnonzero(np.any(d != 0.0, axis=0))
    if stepped.size == 0:
        raise ValueError(f"the recording ({n * dt:.2f} s) is too short for one injected step "
                         f"({STEP_START_S + STEP_ON_S:.2f} s)")
    tau0, faults0 = _replay(series, observer, cfg, series.effort, series.reference)
    effort, reference = _injected_inputs(series, observer, cfg, d)
    tau1, faults1 = _replay(series, observer, cfg, effort, reference)
    if not (np.all(np.isfinite(tau0)) and np.all(np.isfinite(tau1))):
        raise ValueError("the estimate is not finite")
    residual = np.sqrt(np.mean(tau0 ** 2, axis=0))
    response, expected = tau1 - tau0, -d
    delay = np.full(N_JOINTS, np.nan)
    delay[stepped] = _delay(response[:, stepped], expected[:, stepped], dt)
    on = int(round(STEP_ON_S / dt))
    gain = np.full(N_JOINTS, np.nan)
    for j in stepped:  # the settled half of each of its steps
        starts = np.flatnonzero(np.diff(np.r_[0.0, d[:, j]]) > 0)
        settled = np.concatenate([np.arange(s + on // 2, s + on) for s in starts])
        gain[j] = float(np.mean(response[settled, j]) / np.mean(expected[settled, j]))
    gain_error = np.abs(gain[stepped] - 1.0)
    feasible = bool(np.all(gain_error <= STEP_GAIN_TOLERANCE)
                    and np.all(np.isfinite(delay[stepped])))
    return {"rmse": float(np.mean(residual)), "delay_ms": _max(delay), "feasible": feasible,
            "objective": "injected_steps", "faults": faults0 + faults1,
            "step_gain": gain.tolist(), "step_gain_error": float(np.max(gain_error)),
            "step_rmse": float(np.mean(np.sqrt(np.mean((response - expected)[:, stepped] ** 2,
                                                       axis=0)))),
            "joints": {"rmse": residual.tolist(), "delay_ms": delay.tolist()}}


# --------------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------------
def search_space(series: BagSeries, observer: str) -> dict:
    """name -> (configured per-joint value or scalar, low factor, high factor): each numeric,
    not read-only parameter of the observer's group, a log-uniform factor on its configured
    value within [1/SEARCH_FACTOR, SEARCH_FACTOR] and the ParamSpec's bounds (a parameter
    configured with a zero, e.g. the commanded-torque EKF's ``process_noise_torque``, has no
    scale and stays as configured)."""
    group = observer_entry(observer).group
    out = {}
    for spec in SPECS[group]:
        if spec.read_only or spec.kind not in (float, tuple):
            continue
        value = series.groups[group][spec.name]
        v = np.atleast_1d(np.asarray(value, dtype=float))
        if np.any(v <= 0):  # a factor needs a positive value to scale: kept as configured
            continue
        low = 1.0 / SEARCH_FACTOR
        high = SEARCH_FACTOR
        if spec.low is not None and spec.low > 0:
            low = max(low, float(np.max(spec.low / v)))
        if spec.high is not None:
            high = min(high, float(np.min(spec.high / v)))
        if high > low:
            out[spec.name] = (value, low, high)
    return out


def _params(space: dict, factors: dict) -> dict:
    """Trial parameters from factors: name -> value scaled (vectors per joint)."""
    return {name: (tuple(float(x) * factors[name] for x in base) if isinstance(base, tuple)
                   else float(base) * factors[name])
            for name, (base, _, _) in space.items()}


def pareto_front(trials: list[dict]) -> list[dict]:
    """The feasible trials no other feasible trial dominates (lower or equal on both, lower on
    one), by ``delay_ms``."""
    pts = [t for t in trials if t["feasible"] and math.isfinite(t["rmse"])
           and math.isfinite(t["delay_ms"])]
    front = [t for t in pts if not any(
        o["rmse"] <= t["rmse"] and o["delay_ms"] <= t["delay_ms"]
        and (o["rmse"] < t["rmse"] or o["delay_ms"] < t["delay_ms"]) for o in pts)]
    return sorted(front, key=lambda t: (t["delay_ms"], t["rmse"]))


def choose(front: list[dict], max_delay_ms: float) -> dict | None:
    """The front's point with the lowest rmse among those with ``delay_ms <= max_delay_ms``,
    else the one with the lowest delay."""
    if not front:
        return None
    within = [t for t in front if t["delay_ms"] <= max_delay_ms]
    return min(within, key=lambda t: t["rmse"]) if within else front[0]


def tune(bag: str | Path, observer: str, *, trials: int = 60, workers: int | None = 1,
         address: str | None = None, use_truth: bool = True, seed: int = 0,
         max_delay_ms: float = MAX_DELAY_MS, params_file: str | Path | None = None,
         progress: bool = False, series: BagSeries | None = None) -> dict:
    """Run the study (module docstring) and return its result.

    ``workers``: trials evaluated at once (None: 1 on this machine, the cluster's CPUs on a
    cluster). One worker and no cluster (``address``, else ``$RAY_ADDRESS``): in this process;
    otherwise Ray tasks (:mod:`.engine`).

    Returns:
        ``{"bag", "observer", "objective", "trials": [{number, params, factors, rmse,
        delay_ms, feasible, ...}], "front": [...], "default": trial 0, "chosen": ...,
        "bank": [...] (momentum gains of the bag's bank, with truth), "dominates_bank",
        "improves_default", "engine": {"workers", "address" ('in-process', 'local' or the
        cluster's), "nodes"}}``.

    Raises:
        ValueError: bad arguments, or nothing to tune.
    """
    import optuna

    if trials < 1:
        raise ValueError(f"--trials: need at least 1, got {trials}")
    if workers is not None and workers < 1:
        raise ValueError(f"--workers: need at least 1, got {workers}")
    if series is None:
        series = load_bag_series(bag, observer, use_truth=use_truth, params_file=params_file)
    space = search_space(series, observer)
    if not space:
        raise ValueError(f"observer {observer!r} has no tunable parameter")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True,
                                         n_startup_trials=STARTUP_TRIALS)
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=sampler)
    study.enqueue_trial({name: 1.0 for name in space})  # the configured parameters first
    distributions = {name: optuna.distributions.FloatDistribution(lo, hi, log=True)
                     for name, (_, lo, hi) in space.items()}
    done: list[dict] = []
    bar = _progress(trials, progress)

    def told(trial, result):
        factors = dict(trial.params)
        row = {"number": trial.number, "factors": factors,
               "params": _params(space, factors), **result}
        # <= 0 feasible; by how much the step gain's error exceeds its tolerance
        excess = result.get("step_gain_error", 0.0) - STEP_GAIN_TOLERANCE
        excess = excess if math.isfinite(excess) else 1.0
        trial.set_constraint("reports_injected_steps", min(excess, 0.0) if result["feasible"]
                             else max(excess, 1e-3))
        values = [result["rmse"], result["delay_ms"]]
        if all(math.isfinite(v) for v in values):
            study.tell(trial, values)
        else:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        done.append(row)
        if bar is not None:
            front = pareto_front(done)
            bar.set_postfix_str(_best_text(front, max_delay_ms))
            bar.update(1)

    objective = "truth" if series.truth is not None else "injected_steps"

    def lost(trial, result, error) -> None:
        if error is not None:  # a task the engine lost (or that raised): a failed trial
            result = {"rmse": math.inf, "delay_ms": math.inf, "feasible": False,
                      "objective": objective, "error": f"{type(error).__name__}: {error}"}
        told(trial, result)

    engine = {"workers": 1, "address": "in-process", "nodes": 0}
    try:
        if (workers is None or workers == 1) and cluster_address(address) is None:
            for _ in range(trials):
                trial = study.ask(distributions)
                told(trial, evaluate(series, observer, _params(space, trial.params)))
        else:
            import ray

            with ray_engine(workers, address) as started:
                engine = {"workers": started.slots, "address": started.where,
                          "nodes": started.nodes}
                series_ref = ray.put(series)  # once: every task reads it from the store

                def jobs():
                    for _ in range(trials):
                        trial = study.ask(distributions)
                        yield trial, (series_ref, observer, _params(space, trial.params))

                run_in_flight(evaluate, jobs(), started.slots, lost, ordered=True)
    finally:
        if bar is not None:
            bar.close()
    done.sort(key=lambda t: t["number"])
    front = pareto_front(done)
    chosen = choose(front, max_delay_ms)
    default = done[0]
    result = {
        "bag": str(bag), "observer": observer,
        "objective": "truth" if series.truth is not None else "injected_steps",
        "duration_s": series.duration_s, "max_delay_ms": max_delay_ms, "seed": seed,
        "space": {k: [lo, hi] for k, (_, lo, hi) in space.items()},
        "trials": done, "front": front, "default": default, "chosen": chosen,
        "engine": engine,
    }
    result["improves_default"] = bool(
        chosen is not None and chosen["rmse"] < default["rmse"]
        and chosen["delay_ms"] <= max_delay_ms)
    if series.truth is not None:
        result["bank"] = momentum_bank(series)
        result["dominates_bank"] = bool(front) and all(
            any(t["rmse"] < b["rmse"] and t["delay_ms"] <= b["delay_ms"] for t in front)
            for b in result["bank"])
    return result


#: Gains [1/s] of the momentum observer bank the EKF's front is compared with (the recorded
#: experiment's bank).
BANK_GAINS = (20.0, 50.0, 100.0, 200.0)


def momentum_bank(series: BagSeries, gains=BANK_GAINS) -> list[dict]:
    """The momentum observer at each gain K_O (all joints) on the same samples and truth."""
    out = []
    for k in gains:
        r = evaluate(series, "momentum", {"k_o": float(k)})
        out.append({"k_o": float(k), "rmse": r["rmse"], "delay_ms": r["delay_ms"]})
    return out


def _best_text(front: list[dict], max_delay_ms: float) -> str:
    best = choose(front, max_delay_ms)
    return "no feasible trial yet" if best is None else \
        f"best {best['rmse']:.4f} Nm at {best['delay_ms']:.1f} ms"


def _progress(total: int, on: bool):
    if not on:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="tune", unit="trial")


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------
def params_file_text(result: dict) -> str:
    """The chosen point as a ROS 2 params file: the observer node's section, the tuned values."""
    import yaml

    chosen = result["chosen"]
    if chosen is None:
        raise ValueError("no feasible trial: nothing to write (more --trials, or check the bag)")
    group = observer_entry(result["observer"]).group
    node = GROUP_NODES[group]
    values = {k: (list(v) if isinstance(v, tuple) else v) for k, v in chosen["params"].items()}
    head = (f"# {result['observer']} tuned by `sensorless-impedance tune` on {result['bag']}\n"
            f"# ({result['objective']} objective): rmse {chosen['rmse']:.4f} Nm, delay "
            f"{chosen['delay_ms']:.2f} ms. Parameters not listed keep config/panda.yaml's.\n")
    return head + yaml.safe_dump({node: {"ros__parameters": values}}, sort_keys=False,
                                 default_flow_style=None, width=200)


def plot_front(result: dict, path: str | Path) -> None:
    """Every trial, the Pareto front, the configured point, the chosen one (and the momentum
    bank, with truth) in rmse against delay."""
    from ..analysis.report import new_figure

    fig = new_figure((7.0, 4.5))
    ax = fig.add_subplot()
    ok = [t for t in result["trials"] if math.isfinite(t["rmse"]) and math.isfinite(t["delay_ms"])]
    ax.scatter([t["delay_ms"] for t in ok], [t["rmse"] for t in ok], s=10, c="0.7",
               label="trials")
    front = result["front"]
    ax.plot([t["delay_ms"] for t in front], [t["rmse"] for t in front], "o-", color="C0",
            ms=4, label=f"{result['observer']}: Pareto front")
    d = result["default"]
    if math.isfinite(d["rmse"]):
        ax.plot(d["delay_ms"], d["rmse"], "s", color="C1", label="configured")
    c = result["chosen"]
    if c is not None:
        ax.plot(c["delay_ms"], c["rmse"], "*", color="C3", ms=12, label="chosen")
    for b in result.get("bank", []):
        ax.plot(b["delay_ms"], b["rmse"], "^", color="C2")
        ax.annotate(f"K_O {b['k_o']:g}", (b["delay_ms"], b["rmse"]), fontsize=7,
                    xytext=(3, 3), textcoords="offset points")
    if result.get("bank"):
        ax.plot([], [], "^", color="C2", label="momentum bank")
    truth = result["objective"] == "truth"
    ax.set_xlabel("largest delay over the joints [ms]" + ("" if truth else
                                                         " (injected steps)"))
    ax.set_ylabel("mean RMSE against the truth [Nm]" if truth
                  else "mean residual RMS on free motion [Nm]")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"tune {result['observer']} on {Path(result['bag']).name} "
                 f"({len(result['trials'])} trials)", fontsize=9)
    fig.savefig(path)


def summary(result: dict) -> dict:
    """The result without the trial list (what ``--json`` prints and the docs keep)."""
    return {k: v for k, v in result.items() if k != "trials"} | {
        "n_trials": len(result["trials"]),
        "n_feasible": sum(t["feasible"] for t in result["trials"])}


def format_result(result: dict) -> str:
    """The Pareto front, the configured and the chosen point (and the bank) as plain text."""
    lines = [f"tune {result['observer']} on {result['bag']} ({result['duration_s']:.1f} s, "
             f"objective: {result['objective']}, {len(result['trials'])} trials)",
             f"{'':<12} {'rmse [Nm]':>10} {'delay [ms]':>11}  parameters (factor on the "
             f"configured value)"]

    def row(label, t):
        factors = ", ".join(f"{k} x{v:.3g}" for k, v in t.get("factors", {}).items())
        return f"{label:<12} {t['rmse']:>10.4f} {t['delay_ms']:>11.2f}  {factors}"

    lines.append(row("configured", result["default"]))
    for i, t in enumerate(result["front"]):
        lines.append(row(f"front {i + 1}", t))
    if result["chosen"] is not None:
        lines.append(row("chosen", result["chosen"]))
    else:
        lines.append("chosen       none: no feasible trial")
    for b in result.get("bank", []):
        lines.append(f"{'K_O ' + format(b['k_o'], 'g'):<12} {b['rmse']:>10.4f} "
                     f"{b['delay_ms']:>11.2f}  momentum observer")
    if "dominates_bank" in result:
        lines.append("the front dominates every K_O of the bank (lower RMSE at equal or lower "
                     f"delay): {'yes' if result['dominates_bank'] else 'no'}")
    what = "RMSE" if result["objective"] == "truth" else "residual"
    lines.append(f"the chosen point lowers the {what} against the configured parameters with "
                 f"delay <= {result['max_delay_ms']:g} ms: "
                 f"{'yes' if result['improves_default'] else 'no'}")
    return "\n".join(lines)


def write_outputs(result: dict, out: str | Path) -> list[str]:
    """The params file ``out``, the figure ``out`` with suffix .png and the result
    ``out`` with suffix .json; returns their paths."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(params_file_text(result), encoding="utf-8")
    png, js = out.with_suffix(".png"), out.with_suffix(".json")
    js.write_text(json.dumps(jsonable(result), indent=2) + "\n", encoding="utf-8")
    plot_front(result, png)
    return [str(out), str(png), str(js)]


def jsonable(value):
    """Plain JSON types: numpy scalars to float/int/bool, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value
