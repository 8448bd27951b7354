"""``sensorless-impedance``: the experiment, the analysis of any bag, the benchmarks, the studies
and the generated tables of the documents.

    sensorless-impedance experiment [--scenario NAME|FILE] [--duration S] [--seed N] [--out DIR]
    sensorless-impedance analyze BAG [--out DIR]
    sensorless-impedance benchmark [--json]
    sensorless-impedance benchmark --graph [--seconds 60] [--json]
    sensorless-impedance benchmark --replay [--bag BAG] [--repeat N] [--json]
    sensorless-impedance benchmark --startup [--dds-profile FILE] [--json]
    sensorless-impedance warm-cache
    sensorless-impedance stability [--q Q] [--sample N] [--params-file F] [--json]
    sensorless-impedance params-file
    sensorless-impedance observe BAG --observer NAME [--calibration FILE] --out BAG2
    sensorless-impedance calibrate BAG --out FILE.yaml [--level LEVEL]
    sensorless-impedance tune BAG --observer NAME [--trials N] [--workers N] [--address ADDR]
                              [--no-truth] --out FILE.yaml [--json]
    sensorless-impedance mismatch-report [--out DIR] [--readme README.md]
    sensorless-impedance sweep SPEC.yaml --out DIR [--workers N] [--address ADDR] [--json]
    sensorless-impedance docs-tables [--check] [--root DIR]

Exit codes: 0 done; 1 ``stability`` found a configuration without the required margin, or
``docs-tables --check`` found a generated block that differs from its source (both named);
2 a bad argument, parameter or file (the message names it; for ``sweep``, a bad SPEC's file, line
and key, before any trial runs); 3 a reflex stopped a simulated run
(the plant diverged, a joint beyond its limits, a non-finite command): the reason, its time and
sample are printed, and no metrics or figures are written; 3 also for ``analyze`` of the bag of
such a run; 130 ``sweep`` interrupted (its journal keeps the finished trials: the same command
continues the study). A ``sweep`` trial that fails is a row of its table, not an exit code.
"""

from __future__ import annotations

import argparse
import json
import sys

from .core.conventions import OBSERVER_PREFIX
from .core.reflex import Reflex

#: The observer names (registry: core/observers.py; their topic prefixes: core/conventions.py).
OBSERVERS = tuple(OBSERVER_PREFIX)

#: Exit code of a run stopped by a reflex (and of ``analyze`` of its bag).
EXIT_REFLEX = 3


def _positive_int(text: str) -> int:
    """argparse type: an integer of at least 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer of at least 1, got {text}")
    return value


def _configuration(text: str | None):
    """``--q`` as 7 floats [rad] (spaces or commas between them), or None."""
    if text is None:
        return None
    try:
        q = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"--q: expected 7 joint positions [rad], got {text!r}") from None
    if len(q) != 7:
        raise ValueError(f"--q: expected 7 joint positions [rad], got {len(q)}: {text!r}")
    return q


def _cmd_experiment(args) -> int:
    from .analysis.report import format_table
    from .studies.experiment import run_experiment

    try:
        metrics = run_experiment(args.scenario, duration=args.duration, seed=args.seed,
                                 out_dir=args.out, params_file=args.params_file,
                                 wrench_source=args.wrench_source, progress=not args.no_progress,
                                 calibration=args.calibration, render_dir=args.render,
                                 initial_configuration=_configuration(args.q))
    except Reflex as reflex:
        print(f"sensorless-impedance experiment: reflex: {reflex}; run stopped",
              file=sys.stderr)
        samples = "the samples" if reflex.log is None else f"the {reflex.log.n} samples"
        print(f"wrote {args.out}/bag ({samples} before the reflex, marked 'reflex') and "
              f"{args.out}/reflex.json; no metrics or figures", file=sys.stderr)
        return EXIT_REFLEX
    print(format_table(metrics))
    if not metrics["run"]["regular_workspace"]:
        print("\nnote: the initial configuration is outside the regular workspace (joint limits "
              "less 0.1 rad, no self-collision, Jacobian's smallest singular value >= 0.03); "
              "the loop's margin holds there only where `sensorless-impedance stability --q` "
              "says so")
    if "interaction" in metrics:
        from .analysis.interaction import format_interaction

        print()
        print(format_interaction(metrics["interaction"]))
    if "render" in metrics:
        print()
        print(metrics["render"]["message"])
    run = metrics["run"]
    print(f"\nreal-time factor {run['realtime_factor']:.2f} (loop {run['loop_wall_s']:.1f} s, "
          f"with recording {run['loop_and_recording_wall_s']:.1f} s, {run['messages']} messages)")
    print(f"wrote {args.out}/bag, {args.out}/metrics.json, {args.out}/report.html and the "
          f"figures in {args.out}/")
    return 0


def _cmd_analyze(args) -> int:
    from .analysis.report import analyze_bag, format_table

    try:
        metrics = analyze_bag(args.bag, out_dir=args.out)
    except Reflex as reflex:
        print(f"sensorless-impedance analyze: {args.bag} is the bag of a run stopped by a reflex "
              f"({reflex}): no metrics", file=sys.stderr)
        return EXIT_REFLEX
    print(format_table(metrics))
    if args.out:
        from .analysis.report_html import bag_config_text, write_report_html

        page = write_report_html(
            args.out, metrics, title=f"sensorless_impedance analyze: {args.bag}",
            command=["sensorless-impedance", "analyze", args.bag, "--out", args.out],
            config_text=bag_config_text(args.bag))
        print(f"wrote {args.out}/metrics.json, the figures and {page}")
    return 0


def _cmd_benchmark(args) -> int:
    if args.replay:
        from .benchmarks.replay import format_replay_benchmark, run_replay_benchmark

        result = run_replay_benchmark(bag=args.bag, seconds=args.seconds, repeat=args.repeat)
        print(json.dumps(result, indent=2) if args.json else format_replay_benchmark(result))
        return 0
    if args.startup:
        from .benchmarks.startup import format_startup_benchmark, run_startup_benchmark

        result = run_startup_benchmark(keep=args.keep, dds_profile=args.dds_profile)
        print(json.dumps(result, indent=2) if args.json else format_startup_benchmark(result))
        return 0
    if args.graph:
        from .benchmarks.graph import format_graph_benchmark, run_graph_benchmark

        result = run_graph_benchmark(seconds=60.0 if args.seconds is None else args.seconds,
                                     realtime_options=args.realtime_options,
                                     bringup=not args.no_bringup, baseline=not args.no_baseline,
                                     sim_time=args.sim_time, keep=args.keep,
                                     record=not args.no_recorder,
                                     lockstep=not args.no_lockstep)
        print(json.dumps(result, indent=2) if args.json else format_graph_benchmark(result))
        return 0
    from .benchmarks.loop import format_benchmark, run_benchmark

    result = run_benchmark(seconds=10.0 if args.seconds is None else args.seconds)
    print(json.dumps(result, indent=2) if args.json else format_benchmark(result))
    return 0


def _cmd_warm_cache(args) -> int:
    import os
    import time

    from .core import aot

    os.environ[aot.KERNELS_ENV] = "jit"  # this process compiles (and registers) the JIT kernels
    from .core import kernel_cache, kernels  # noqa: F401

    t0 = time.monotonic()
    print(kernel_cache.compile_notice() or "every kernel is in the cache", flush=True)
    missing = kernel_cache.warm_cache()
    print(f"kernel cache {kernel_cache.cache_root()}: ready in {time.monotonic() - t0:.1f} s"
          + (f"; not cached: {missing}" if missing else ""), flush=True)
    if missing:
        return 1
    if args.no_aot:
        return 0
    t0 = time.monotonic()
    try:
        path, built = kernel_cache.build_aot()
    except Exception as e:  # e.g. no C compiler: the nodes use the JIT kernels
        print(f"ahead-of-time kernels not built ({type(e).__name__}: {e}); the executables "
              "load the JIT kernels from the cache instead", file=sys.stderr)
        return 0
    print(f"ahead-of-time kernels: {path} " + (f"built in {time.monotonic() - t0:.1f} s"
                                                 if built else "(built before)"))
    return 0


def _cmd_observe(args) -> int:
    from .studies.replay import observe_bag

    result = observe_bag(args.bag, args.observer, args.out, calibration=args.calibration,
                         params_file=args.params_file, k_o=args.k_o)
    print(f"replayed {result['samples']} joint-state samples ({result['dt_ms']:.3f} ms period) "
          f"through {args.observer}; wrote {args.out} with /{result['prefix']}/... and "
          f"{len(result['counts']) - 2} copied topics")
    print("RMS of the estimate per joint [Nm]: "
          + ", ".join(f"{v:.4f}" for v in result["rms"]))
    for note in result["notes"]:
        print(f"note: {note}")
    return 0


def _cmd_tune(args) -> int:
    from .studies.tune import format_result, summary, tune, write_outputs

    result = tune(args.bag, args.observer, trials=args.trials, workers=args.workers,
                  address=args.address, use_truth=not args.no_truth, seed=args.seed,
                  max_delay_ms=args.max_delay_ms,
                  params_file=args.params_file, progress=not args.no_progress and not args.json)
    files = write_outputs(result, args.out)
    if args.json:
        from .studies.tune import jsonable

        print(json.dumps(jsonable(summary(result) | {"files": files}), indent=2))
    else:
        print(format_result(result))
        print("wrote " + ", ".join(files))
    return 0


def _cmd_calibrate(args) -> int:
    from .studies.replay import calibrate_bag

    result = calibrate_bag(args.bag, args.out, level=args.level, cutoff_hz=args.cutoff)
    print(result.table())
    print(f"wrote {args.out}")
    return 0


def _cmd_mismatch_report(args) -> int:
    from .studies.mismatch import format_report, mismatch_report

    report = mismatch_report(args.out, duration=args.duration, seed=args.seed,
                             readme=args.readme, progress=not args.no_progress,
                             interaction=not args.no_interaction, figure=args.figure)
    print(format_report(report))
    print(report["calibration"]["table"])
    print("wrote " + ", ".join(report["files"])
          + (f" and updated {args.readme}" if args.readme else ""))
    return 0


def _cmd_sweep(args) -> int:
    from .studies.sweep import format_summary, load_spec, run_sweep

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers: expected at least 1, got {args.workers}")
    spec = load_spec(args.spec)
    try:
        summary = run_sweep(spec, args.out, workers=args.workers, address=args.address,
                            progress=not args.no_progress and not args.json)
    except KeyboardInterrupt:
        print(f"sensorless-impedance sweep: interrupted; the finished trials are in "
              f"{args.out}/journal.jsonl: run the same command again to continue",
              file=sys.stderr)
        return 130
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _cmd_stability(args) -> int:
    from .analysis.stability_report import format_stability, stability_report
    from .core.stability import OBSERVERS as ANALYSED

    observers = ANALYSED if args.observer == "all" else (args.observer,)
    report = stability_report(q=_configuration(args.q), sample=args.sample, seed=args.seed,
                              params_file=args.params_file, observers=observers,
                              figure=args.figure, progress=not args.no_progress and not args.json)
    print(json.dumps(report, indent=2) if args.json else format_stability(report))
    return 0 if all(r["all_have_margin"] for r in report["observers"].values()) else 1


def _cmd_params_file(args) -> int:
    from .core.config_file import params_file_text

    sys.stdout.write(params_file_text())
    return 0


def _cmd_docs_tables(args) -> int:
    from .analysis.tables import check_documents, update_documents

    if args.check:
        stale = check_documents(args.root)
        for line in stale:
            print(f"sensorless-impedance docs-tables: {line}; run `sensorless-impedance "
                  f"docs-tables` to regenerate it", file=sys.stderr)
        return 1 if stale else 0
    for line in update_documents(args.root):
        print(f"generated {line}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sensorless-impedance", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("experiment", help="run the simulated experiment and analyse it")
    e.add_argument("--scenario", default="paper",
                   help="scenario name (config/scenarios) or YAML file")
    e.add_argument("--duration", type=float, default=None, help="[s] (default: the scenario's)")
    e.add_argument("--seed", type=int, default=0, help="measurement-noise seed")
    e.add_argument("--q", default=None, metavar="Q",
                   help="start from these 7 joint positions [rad] instead of the scenario's, "
                        "e.g. with --scenario workspace")
    e.add_argument("--out", default="results", help="output folder (default: results)")
    e.add_argument("--params-file", default=None,
                   help="ROS params file (default: config/panda.yaml)")
    e.add_argument("--wrench-source", default="ekf",
                   choices=[*OBSERVERS, "truth", "none"],
                   help="which wrench closes the impedance loop")
    e.add_argument("--calibration", default=None,
                   help="calibration file (YAML) for every observer's model")
    e.add_argument("--render", default=None, metavar="DIR",
                   help="also render PNG frames and an animated GIF of the run offscreen into DIR")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=_cmd_experiment)
    a = sub.add_parser("analyze", help="metrics and figures of any bag of this format")
    a.add_argument("bag", help="bag directory or .mcap file")
    a.add_argument("--out", default=None, help="folder for metrics.json and figures")
    a.set_defaults(func=_cmd_analyze)
    b = sub.add_parser("benchmark", help="time per 1 kHz step of each component, real-time factor")
    b.add_argument("--seconds", type=float, default=None,
                   help="simulated seconds to time (default 10); with --graph, wall seconds of "
                        "each run (default 60)")
    b.add_argument("--json", action="store_true", help="print JSON")
    b.add_argument("--graph", action="store_true",
                   help="the 1 kHz deadline across processes: panda_sim (realtime), ekf_observer, "
                        "impedance_controller, recorder as separate processes, then bringup, "
                        "then a bare rclpy ping-pong baseline")
    b.add_argument("--realtime-options", default="gc,fifo",
                   help="with --graph: $SENSORLESS_IMPEDANCE_REALTIME of every process "
                        "(comma-separated gc, fifo[:PRIO], cpu:N; '' for none)")
    b.add_argument("--no-bringup", action="store_true", help="with --graph: skip the bringup run")
    b.add_argument("--no-baseline", action="store_true",
                   help="with --graph: skip the ping-pong baseline")
    b.add_argument("--sim-time", action="store_true",
                   help="with --graph: the nodes follow the plant's /clock (use_sim_time true, "
                        "one more 1 kHz subscription per node); default: the wall clock, as "
                        "on a robot")
    b.add_argument("--startup", action="store_true",
                   help="cold and warm start of each node (spawn to first output message) from a "
                        "fresh copy of the package, against the running graph")
    b.add_argument("--dds-profile", default=None, metavar="FILE",
                   help="with --startup: a Fast DDS XML profile for every process of the run, "
                        "or 'none' for Fast DDS's own configuration; default: what the "
                        "executables choose (config/fastdds_discovery.xml unless the "
                        "environment names a profile)")
    b.add_argument("--no-lockstep", action="store_true",
                   help="with --graph: skip the lockstep real-time-factor run")
    b.add_argument("--no-recorder", action="store_true",
                   help="with --graph: without the recorder (what recording costs)")
    b.add_argument("--keep", default=None, metavar="DIR",
                   help="with --graph: keep each run's timing files (.npz), logs and bag in DIR; "
                        "with --startup: the fresh trees and the logs")
    b.add_argument("--replay", action="store_true",
                   help="real-time factors of `observe` (each observer) and `analyze` on a bag "
                        "(--bag, default a paper-scenario run of --seconds recorded first)")
    b.add_argument("--bag", default=None, help="with --replay: the bag to replay")
    b.add_argument("--repeat", type=_positive_int, default=3, metavar="N",
                   help="with --replay: runs of each step, the fastest reported (default 3)")
    b.set_defaults(func=_cmd_benchmark)
    w = sub.add_parser("warm-cache", help="compile the numba kernels into the shared cache "
                                          "and the executables' ahead-of-time module (after "
                                          "set-up or colcon build: no node compiles at its "
                                          "first start, and none imports numba)")
    w.add_argument("--no-aot", action="store_true",
                   help="only the JIT cache, no ahead-of-time module (core/aot.py)")
    w.set_defaults(func=_cmd_warm_cache)
    st = sub.add_parser("stability", help="margin of the linearised 1 kHz loop at a configuration "
                                          "or over a sample of the workspace")
    st.add_argument("--q", default=None, metavar="Q",
                    help="7 joint positions [rad], e.g. '0 -0.785 0 -2.356 0 1.571 0.785' "
                         "(default: the ready pose)")
    st.add_argument("--sample", type=int, default=None, metavar="N",
                    help="analyse N configurations of the regular workspace instead")
    st.add_argument("--seed", type=int, default=0, help="seed of the sample")
    st.add_argument("--observer", default="ekf", choices=[*OBSERVERS, "none", "all"],
                    help="the observer whose wrench closes the impedance loop ('none': stiff "
                         "position hold)")
    st.add_argument("--params-file", default=None, help="gains (default config/panda.yaml)")
    st.add_argument("--figure", default=None, metavar="PNG", help="write the figure there")
    st.add_argument("--json", action="store_true", help="print the whole report as JSON")
    st.add_argument("--no-progress", action="store_true", help="no progress bar")
    st.set_defaults(func=_cmd_stability)
    f = sub.add_parser("params-file", help="print config/panda.yaml generated from the defaults")
    f.set_defaults(func=_cmd_params_file)
    o = sub.add_parser("observe", help="replay a bag's /joint_states through an observer")
    o.add_argument("bag", help="bag directory or .mcap file")
    o.add_argument("--observer", required=True,
                   choices=list(OBSERVERS),
                   help="ekf (the paper's) needs /impedance_controller/reference in the bag")
    o.add_argument("--calibration", default=None, help="calibration file (YAML) for its model")
    o.add_argument("--out", required=True, help="output bag directory (must not exist or be empty)")
    o.add_argument("--params-file", default=None,
                   help="parameters where the bag has no run configuration "
                        "(default config/panda.yaml)")
    o.add_argument("--k-o", type=float, default=None, help="momentum observer gain [1/s]")
    o.set_defaults(func=_cmd_observe)
    t = sub.add_parser("tune", help="tune an observer's parameters on a bag (Optuna, RMSE "
                                    "against delay; without truth, injected torque steps)")
    t.add_argument("bag", help="bag directory or .mcap file")
    t.add_argument("--observer", required=True, choices=list(OBSERVERS))
    t.add_argument("--trials", type=int, default=60, help="trials of the study (default 60)")
    t.add_argument("--workers", type=int, default=None,
                   help="trials evaluated at once: 1 (the default without a cluster) in this "
                        "process, more as tasks of a local Ray with that many CPUs; with "
                        "--address, at most this many on the cluster (default: its CPUs)")
    t.add_argument("--address", default=None,
                   help="an existing Ray cluster, e.g. 10.0.0.5:6379 (default: $RAY_ADDRESS, "
                        "else this machine)")
    t.add_argument("--no-truth", action="store_true",
                   help="ignore the bag's ground truth: residual on free motion and injected "
                        "torque steps")
    t.add_argument("--max-delay-ms", type=float, default=15.0,
                   help="the chosen point: lowest RMSE on the front with at most this delay "
                        "[ms] (default 15)")
    t.add_argument("--seed", type=int, default=0, help="seed of the sampler")
    t.add_argument("--params-file", default=None,
                   help="parameters where the bag has no run configuration "
                        "(default config/panda.yaml)")
    t.add_argument("--out", required=True,
                   help="params file of the chosen point (YAML); FILE.png (the Pareto front) "
                        "and FILE.json (every trial) are written next to it")
    t.add_argument("--json", action="store_true", help="print the result as JSON")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_tune)
    c = sub.add_parser("calibrate", help="fit the observers' model on a free-motion bag")
    c.add_argument("bag", help="bag directory or .mcap file recorded without contact")
    c.add_argument("--out", required=True, help="calibration file to write (YAML)")
    c.add_argument("--level", default="auto", choices=["auto", "friction", "payload", "inertial"],
                   help="what to fit besides friction and offsets: a payload, or every link's "
                        "inertial parameters and the armature; auto (default) picks payload or "
                        "inertial by validation error")
    c.add_argument("--cutoff", type=float, default=10.0,
                   help="zero-phase low-pass cutoff for q, qd, qdd and torque [Hz]")
    c.set_defaults(func=_cmd_calibrate)
    m = sub.add_parser("mismatch-report",
                       help="RMSE and delay per observer with matched, mismatched and calibrated "
                            "model, calibration before/after, table contact (several minutes)")
    m.add_argument("--out", default="results/mismatch", help="output folder")
    m.add_argument("--duration", type=float, default=None,
                   help="[s] of each paper-scenario run (default: the scenario's 51 s)")
    m.add_argument("--seed", type=int, default=0, help="measurement-noise seed")
    m.add_argument("--readme", default=None, help="README to update between its markers")
    m.add_argument("--figure", default=None, help="path of the comparison figure "
                                                   "(default: OUT/observer_comparison.png)")
    m.add_argument("--no-interaction", action="store_true", help="skip the table-contact run")
    m.add_argument("--no-progress", action="store_true", help="no progress bars")
    m.set_defaults(func=_cmd_mismatch_report)
    sw = sub.add_parser("sweep", help="closed-loop study: a grid of parameters x seeds, one "
                                      "experiment each, on Ray (local or a cluster), resumable")
    sw.add_argument("spec", help="the study's SPEC (YAML; see docs/studies.md)")
    sw.add_argument("--out", required=True,
                    help="folder of the journal, the table and the figures (rerun the same "
                         "command to continue a study)")
    sw.add_argument("--workers", type=int, default=None,
                    help="CPUs of the local Ray (default: all cores); with --address, trials "
                         "in flight at once (default: the cluster's CPUs)")
    sw.add_argument("--address", default=None,
                    help="an existing Ray cluster, e.g. 10.0.0.5:6379 (default: $RAY_ADDRESS, "
                         "else Ray starts locally)")
    sw.add_argument("--json", action="store_true",
                    help="print trials, completed, failed, workers, wall_s, trials_per_hour, "
                         "... as JSON")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.set_defaults(func=_cmd_sweep)
    d = sub.add_parser("docs-tables", help="rewrite the generated tables of README.md and "
                                           "docs/*.md from their sources in docs/results/")
    d.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 naming each block that differs from its source")
    d.add_argument("--root", default=".", help="the package's checkout (default: .)")
    d.set_defaults(func=_cmd_docs_tables)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except Reflex as reflex:  # a benchmark or a study whose run stopped
        print(f"sensorless-impedance {args.command}: reflex: {reflex}; run stopped",
              file=sys.stderr)
        return EXIT_REFLEX
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"sensorless-impedance {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
