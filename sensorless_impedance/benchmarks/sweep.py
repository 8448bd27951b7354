"""Throughput of ``sweep``: the same SPEC with 1 worker, then with 2, back to back, each in a
fresh folder (nothing from a journal), and the ratio of their trials per hour.

    python -m sensorless_impedance.benchmarks.sweep [SPEC] [--workers 1 2] [--json]

The default SPEC is ``config/studies/benchmark.yaml``. Three rates, each in trials per hour:

- ``trials_per_hour``: the study from its start to its table (``sweep --json``'s figure: Ray's
  start, each worker's first imports and compiled-kernel loads, the end's table, figures and
  Ray's stop included);
- ``trials_per_hour_after_start``: the same without Ray's start;
- ``trials_per_hour_steady``: the rate at which trials finish once every worker has finished
  its first, ``(ran - workers) / (t_last - t_workers)`` with ``t_k`` the time the k-th trial
  finished: the rate a study of many trials approaches, when the fixed costs above are small
  against its length.

Each ``ratio`` is of the last run's rate to the first's.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

from ..core.resources import config_dir
from ..studies.sweep import load_spec, run_sweep


def run_sweep_benchmark(spec_path=None, workers: tuple[int, ...] = (1, 2)) -> dict:
    """``{"spec", "trials", "runs": [{"workers", "wall_s", "engine_start_s",
    "trials_per_hour", "trials_per_hour_after_start", "trials_per_hour_steady", "completed",
    "failed"}], "ratio", "ratio_after_start", "ratio_steady"}``: the rates of the module's
    docstring, the ratios of the last run's to the first's (``trials_per_hour_steady`` is None
    when a run has no more trials than workers)."""
    spec = load_spec(spec_path if spec_path is not None
                     else config_dir() / "studies" / "benchmark.yaml")
    runs = []
    for n in workers:
        finished: list[float] = []
        with tempfile.TemporaryDirectory(prefix="sweep-benchmark-") as out:
            s = run_sweep(spec, out, workers=n, progress=False,
                          on_record=lambda _r, f=finished: f.append(time.perf_counter()))
        after = s["wall_s"] - s["engine_start_s"]
        w = s["workers"]
        steady = None
        if len(finished) > w and finished[-1] > finished[w - 1]:
            steady = (len(finished) - w) / (finished[-1] - finished[w - 1]) * 3600.0
        runs.append({"workers": n, "wall_s": s["wall_s"], "engine_start_s": s["engine_start_s"],
                     "trials_per_hour": s["trials_per_hour"],
                     "trials_per_hour_after_start": s["ran"] / after * 3600.0,
                     "trials_per_hour_steady": steady,
                     "completed": s["completed"], "failed": s["failed"]})
    first, last = runs[0], runs[-1]
    steady = (None if None in (first["trials_per_hour_steady"], last["trials_per_hour_steady"])
              else last["trials_per_hour_steady"] / first["trials_per_hour_steady"])
    return {"spec": str(spec.path), "trials": len(spec.trials()), "runs": runs,
            "ratio": last["trials_per_hour"] / first["trials_per_hour"],
            "ratio_after_start": (last["trials_per_hour_after_start"]
                                  / first["trials_per_hour_after_start"]),
            "ratio_steady": steady}


def format_sweep_benchmark(result: dict) -> str:
    def num(value, fmt: str) -> str:
        return "n/a" if value is None else format(value, fmt)

    lines = [f"sweep throughput: {result['spec']} ({result['trials']} trials)",
             f"  {'workers':>7}{'wall [s]':>10}{'Ray start [s]':>15}{'trials/hour':>13}"
             f"{'after start':>13}{'steady':>9}"]
    for r in result["runs"]:
        lines.append(f"  {r['workers']:>7}{r['wall_s']:>10.1f}{r['engine_start_s']:>15.1f}"
                     f"{r['trials_per_hour']:>13.0f}{r['trials_per_hour_after_start']:>13.0f}"
                     f"{num(r['trials_per_hour_steady'], '.0f'):>9}")
    first, last = result["runs"][0]["workers"], result["runs"][-1]["workers"]
    lines.append(f"  {last} workers / {first}: {result['ratio']:.2f}x the trials per hour "
                 f"({result['ratio_after_start']:.2f}x leaving Ray's start out, "
                 f"{num(result['ratio_steady'], '.2f')}x steady)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sensorless_impedance.benchmarks.sweep",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", nargs="?", default=None,
                   help="the study (default: config/studies/benchmark.yaml)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                   help="worker counts, run in this order (default: 1 2)")
    p.add_argument("--json", action="store_true", help="print JSON")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.workers):
        print(f"{p.prog}: error: --workers: expected counts >= 1, got {args.workers}",
              file=sys.stderr)
        return 2
    try:
        result = run_sweep_benchmark(args.spec, tuple(args.workers))
    except (ValueError, FileNotFoundError) as e:
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2) if args.json else format_sweep_benchmark(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
