"""``sensorless-impedance``: the experiment, the analysis of any bag, and the benchmark.

    sensorless-impedance experiment [--scenario NAME|FILE] [--duration S] [--seed N] [--out DIR]
    sensorless-impedance analyze BAG [--out DIR]
    sensorless-impedance benchmark [--json]
    sensorless-impedance params-file
"""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_experiment(args) -> int:
    from .analysis import format_table
    from .experiment import run_experiment

    metrics = run_experiment(args.scenario, duration=args.duration, seed=args.seed,
                             out_dir=args.out, params_file=args.params_file,
                             wrench_source=args.wrench_source, progress=not args.no_progress)
    print(format_table(metrics))
    run = metrics["run"]
    print(f"\nreal-time factor {run['realtime_factor']:.2f} (loop {run['loop_wall_s']:.1f} s, "
          f"with recording {run['loop_and_recording_wall_s']:.1f} s, {run['messages']} messages)")
    print(f"wrote {args.out}/bag, {args.out}/metrics.json and the figures in {args.out}/")
    return 0


def _cmd_analyze(args) -> int:
    from .analysis import analyze_bag, format_table

    metrics = analyze_bag(args.bag, out_dir=args.out)
    print(format_table(metrics))
    if args.out:
        print(f"wrote {args.out}/metrics.json and the figures")
    return 0


def _cmd_benchmark(args) -> int:
    from .benchmark import format_benchmark, run_benchmark

    result = run_benchmark(seconds=args.seconds)
    print(json.dumps(result, indent=2) if args.json else format_benchmark(result))
    return 0


def _cmd_params_file(args) -> int:
    from .core.config_file import params_file_text

    sys.stdout.write(params_file_text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sensorless-impedance", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("experiment", help="run the simulated experiment and analyse it")
    e.add_argument("--scenario", default="paper", help="scenario name (config/scenarios) or YAML file")
    e.add_argument("--duration", type=float, default=None, help="[s] (default: the scenario's)")
    e.add_argument("--seed", type=int, default=0, help="measurement-noise seed")
    e.add_argument("--out", default="results", help="output folder (default: results)")
    e.add_argument("--params-file", default=None, help="ROS params file (default: config/panda.yaml)")
    e.add_argument("--wrench-source", default="ekf", choices=["ekf", "momentum", "truth", "none"],
                   help="which wrench closes the impedance loop")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=_cmd_experiment)
    a = sub.add_parser("analyze", help="metrics and figures of any bag of this format")
    a.add_argument("bag", help="bag directory or .mcap file")
    a.add_argument("--out", default=None, help="folder for metrics.json and figures")
    a.set_defaults(func=_cmd_analyze)
    b = sub.add_parser("benchmark", help="time per 1 kHz step of each component, real-time factor")
    b.add_argument("--seconds", type=float, default=10.0, help="simulated seconds to time")
    b.add_argument("--json", action="store_true", help="print JSON")
    b.set_defaults(func=_cmd_benchmark)
    f = sub.add_parser("params-file", help="print config/panda.yaml generated from the defaults")
    f.set_defaults(func=_cmd_params_file)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"sensorless-impedance {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
