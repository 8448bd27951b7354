"""Speed of the 1 kHz loop, measured in one run: time per step of each component and the
experiment's real-time factor with recording. Figures only; nothing here asserts a time."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def _stats_us(ns: np.ndarray) -> dict:
    us = ns / 1e3
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99))}


def run_benchmark(seconds: float = 10.0, scenario: str = "paper") -> dict:
    from ..core.operator import ScriptedOperator, load_scenario
    from ..formats.recording import BagStream, config_yaml_text
    from ..core.runner import ClosedLoop
    from ..studies.experiment import build_settings

    sc = load_scenario(scenario)
    settings = build_settings(scenario=sc)
    n = int(round(seconds * 1000))
    op = ScriptedOperator(sc)
    loop = ClosedLoop(settings, lambda t: op.wrench(t).copy(), np.array(sc.initial_configuration))
    loop.timings = np.zeros((n, 5), dtype=np.int64)
    with tempfile.TemporaryDirectory() as tmp:
        # As the experiment does: the bag is written by a second process while the loop runs.
        t0 = time.perf_counter()
        stream = BagStream(Path(tmp) / "bag", loop.prefixes, config_yaml_text(settings))
        loop.run(n, on_block=stream.send)
        t_loop = time.perf_counter() - t0
        stream.close()
        t_total = time.perf_counter() - t0
    tm = loop.timings[1:]  # the first step initialises
    names = ("controller", "ekf", "momentum", "plant", "ekf_commanded")
    stats = {name: _stats_us(tm[:, i]) for i, name in enumerate(names)}
    return {
        "simulated_s": seconds,
        "ekf_step_us": stats["ekf"]["median"],
        "ekf_commanded_step_us": stats["ekf_commanded"]["median"],
        "momentum_step_us": stats["momentum"]["median"],
        "controller_step_us": stats["controller"]["median"],
        "plant_step_us": stats["plant"]["median"],
        "p99_us": {k: v["p99"] for k, v in stats.items()},
        "budget_share": {k: v["median"] / 1000.0 for k, v in stats.items()},
        "loop_step_us": t_loop / n * 1e6,
        "realtime_factor_loop": seconds / t_loop,
        "realtime_factor": seconds / t_total,
    }


def format_benchmark(r: dict) -> str:
    lines = [f"{'component':12s} {'median [us]':>12s} {'p99 [us]':>10s} {'of 1 ms':>8s}"]
    for name, key in (("ekf", "ekf_step_us"), ("ekf_commanded", "ekf_commanded_step_us"),
                      ("momentum", "momentum_step_us"),
                      ("controller", "controller_step_us"), ("plant", "plant_step_us")):
        lines.append(f"{name:12s} {r[key]:12.1f} {r['p99_us'][name]:10.1f} "
                     f"{100 * r['budget_share'][name]:7.1f}%")
    lines.append(f"whole loop step {r['loop_step_us']:.1f} us (all observers, logging)")
    lines.append(f"real-time factor {r['realtime_factor_loop']:.2f} until the loop ends, "
                 f"{r['realtime_factor']:.2f} until the bag is closed ({r['simulated_s']:g} s "
                 f"simulated; the bag is written by a second process during the loop)")
    return "\n".join(lines)
