"""`tune`: an observer's parameters searched on a short bag, with and without ground truth; the
params file it writes loads in the runner and in the observer node; the no-truth objective is
not won by an observer that never moves; trials on a local Ray and on a real two-node Ray
cluster on 127.0.0.1 give the local result."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import yaml
from test_sweep import _env, ray_cluster  # noqa: F401 (the Ray cluster fixture of the sweep)

from sensorless_impedance.cli import main
from sensorless_impedance.core.config_file import load_params_file
from sensorless_impedance.core.operator import ScriptedOperator, load_scenario
from sensorless_impedance.core.runner import ClosedLoop
from sensorless_impedance.formats.recording import config_yaml_text, write_run_bag
from sensorless_impedance.studies import tune as tuning
from sensorless_impedance.studies.experiment import build_settings

PUSH_STEPS = 1800  # [samples] of 1 ms: push_hold's push starts at 1 s
FREE_STEPS = 3000  # [samples]: the injected steps of joints 1 and 2 fit (from 1 s, 0.5 s on/off)


def _record(path, scenario: str, steps: int, contact: bool):
    sc = load_scenario(scenario)
    settings = build_settings(scenario=sc)
    op = ScriptedOperator(sc)
    wrench = (lambda t: op.wrench(t).copy()) if contact else (lambda t: np.zeros(6))
    loop = ClosedLoop(settings, wrench, np.array(sc.initial_configuration))
    write_run_bag(loop.run(steps), path, config_yaml_text(settings))
    return path


@pytest.fixture(scope="module")
def push_bag(tmp_path_factory):
    """A 1.8 s push_hold run with its ground truth."""
    return _record(tmp_path_factory.mktemp("push") / "bag", "push_hold", PUSH_STEPS, True)


@pytest.fixture(scope="module")
def free_bag(tmp_path_factory):
    """3 s without contact (the robot holds its pose against measurement noise)."""
    return _record(tmp_path_factory.mktemp("free") / "bag", "push_hold", FREE_STEPS, False)


@pytest.fixture(scope="module")
def free_series(free_bag):
    return tuning.load_bag_series(free_bag, "momentum", use_truth=False)


def test_tune_with_truth_writes_a_params_file_that_the_runner_loads(push_bag, tmp_path,
                                                                    capsys):
    out = tmp_path / "tuned" / "momentum.yaml"
    assert main(["tune", str(push_bag), "--observer", "momentum", "--trials", "6", "--out",
                 str(out), "--json", "--max-delay-ms", "1000"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["objective"] == "truth" and printed["n_trials"] == 6
    assert (tmp_path / "tuned" / "momentum.png").stat().st_size > 0
    every = json.loads((tmp_path / "tuned" / "momentum.json").read_text())
    assert len(every["trials"]) == 6
    assert every["trials"][0]["factors"] == {"k_o": 1.0}  # the configured point first
    chosen = printed["chosen"]
    assert chosen in every["front"]
    # The front: no trial is better on both objectives than a front point.
    for t in every["trials"]:
        for f in every["front"]:
            assert not (t["rmse"] < f["rmse"] and t["delay_ms"] < f["delay_ms"])
    # The momentum bank of the bag is scored on the same truth.
    assert [b["k_o"] for b in printed["bank"]] == list(tuning.BANK_GAINS)
    loaded = load_params_file(out)  # what `experiment --params-file` and the runner read
    assert np.allclose(loaded["momentum"]["k_o"], chosen["params"]["k_o"], rtol=0, atol=0)
    text = yaml.safe_load(out.read_text())
    assert list(text) == ["momentum_observer"]


def test_the_tuned_params_file_loads_in_the_observer_node(push_bag, tmp_path, ros_domain):
    import rclpy

    from sensorless_impedance.nodes.ekf_observer import ObserverNode

    result = tuning.tune(push_bag, "ekf", trials=3, max_delay_ms=1000.0)
    out = tmp_path / "ekf.yaml"
    tuning.write_outputs(result, out)
    chosen = result["chosen"]["params"]
    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(out)], context=context,
               domain_id=ros_domain)
    try:
        node = ObserverNode("ekf_observer", context=context)
        try:
            for name, value in chosen.items():
                got = node.get_parameter(name).value
                assert np.array_equal(np.asarray(got, dtype=float), np.asarray(value)), name
        finally:
            node.destroy_node()
    finally:
        context.try_shutdown()


def test_injected_steps_are_reported_by_the_default_observer_at_their_size(free_series):
    r = tuning.evaluate(free_series, "momentum", {})
    assert r["objective"] == "injected_steps" and r["feasible"]
    stepped = [g for g in r["step_gain"] if g is not None and math.isfinite(g)]
    assert len(stepped) == 2  # joints 1 and 2 stepped in 3 s
    assert all(abs(g - 1.0) < 0.05 for g in stepped)
    assert 0.0 < r["delay_ms"] < 60.0  # K_O 50: a first-order lag of 20 ms
    # the same steps through the paper's EKF (input: the reference)
    ekf = tuning.evaluate(tuning.load_bag_series(free_series.path, "ekf", use_truth=False),
                          "ekf", {})
    assert ekf["feasible"] and all(abs(g - 1.0) < 0.05 for g in ekf["step_gain"][:2])


def test_an_observer_that_never_moves_does_not_win_the_no_truth_objective(free_series):
    moving = tuning.evaluate(free_series, "momentum", {})
    frozen = tuning.evaluate(free_series, "momentum", {"k_o": 0.1})  # the spec's lowest gain
    assert frozen["rmse"] < moving["rmse"]  # the residual alone would prefer it...
    assert not frozen["feasible"]  # ...but it does not report the steps
    assert frozen["delay_ms"] > moving["delay_ms"]
    assert frozen["step_rmse"] > 5 * moving["step_rmse"]
    # and the study does not choose it
    result = tuning.tune(free_series.path, "momentum", trials=5, use_truth=False,
                         series=free_series, max_delay_ms=1000.0)
    assert result["objective"] == "injected_steps"
    assert result["chosen"]["feasible"]
    assert all(t["feasible"] for t in result["front"])
    assert abs(result["chosen"]["step_gain_error"]) <= tuning.STEP_GAIN_TOLERANCE


def _points(result: dict) -> list[tuple]:
    return [(t["number"], t["factors"], t["rmse"], t["delay_ms"], t["feasible"])
            for t in result["trials"]]


def test_trials_on_a_local_ray_score_as_in_process_and_share_the_start_up_points(free_series):
    trials = tuning.STARTUP_TRIALS + 2
    one = tuning.tune(free_series.path, "momentum", trials=trials, use_truth=False,
                      series=free_series)
    two = tuning.tune(free_series.path, "momentum", trials=trials, use_truth=False,
                      series=free_series, workers=2)
    assert one["engine"] == {"workers": 1, "address": "in-process", "nodes": 0}
    assert two["engine"] == {"workers": 2, "address": "local", "nodes": 1}
    assert [t["number"] for t in two["trials"]] == list(range(trials))
    # The configured point and the random start-up points do not depend on the worker count,
    # and evaluate scores them the same in a Ray worker as in this process.
    assert _points(two)[:tuning.STARTUP_TRIALS] == _points(one)[:tuning.STARTUP_TRIALS]
    # Negative control: another seed draws other start-up points.
    other = tuning.tune(free_series.path, "momentum", trials=3, use_truth=False,
                        series=free_series, seed=1)
    assert _points(other)[1:3] != _points(one)[1:3]


#: Bound of a `tune` subprocess [s] (Ray's start is 10-40 s here).
TUNE_TIMEOUT = 240.0


def _run_tune(bag, out, *args: str, env: dict) -> tuple[dict, dict, str]:
    """`tune` in a subprocess: (printed summary, every trial (FILE.json), the params file)."""
    command = [sys.executable, "-m", "sensorless_impedance.cli", "tune", str(bag), "--observer",
               "momentum", "--trials", str(tuning.STARTUP_TRIALS + 4), "--max-delay-ms",
               "1000", "--json", "--no-progress", "--out", str(out), *args]
    done = subprocess.run(command, env=env, capture_output=True, text=True,
                          timeout=TUNE_TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    every = json.loads(out.with_suffix(".json").read_text())
    return json.loads(done.stdout), every, out.read_text()


def test_tune_on_a_two_node_ray_cluster_gives_the_local_result(
        push_bag, tmp_path, ray_cluster):  # noqa: F811 (the fixture imported above)
    address, env = ray_cluster
    cluster, cluster_all, cluster_file = _run_tune(push_bag, tmp_path / "cluster" / "m.yaml",
                                                   "--address", address, env=env)
    local, local_all, local_file = _run_tune(push_bag, tmp_path / "local" / "m.yaml",
                                             "--workers", "2", env=_env())
    assert cluster["engine"] == {"workers": 2, "address": address, "nodes": 2}
    assert local["engine"] == {"workers": 2, "address": "local", "nodes": 1}
    # Results are told in the trials' order: the same points after the start-up ones too,
    # whichever node finished first, the same front and the same params file.
    assert _points(cluster_all) == _points(local_all)
    assert cluster_all["front"] == local_all["front"]
    assert cluster["chosen"] == local["chosen"]
    assert cluster_file == local_file
    # Negative control: another seed is another study (so equal is not equal by construction).
    other = tuning.tune(push_bag, "momentum", trials=3, seed=1, max_delay_ms=1000.0)
    assert _points(other)[1:3] != _points(local_all)[1:3]


def test_bad_arguments_exit_2_naming_them(push_bag, tmp_path, capsys):
    out = str(tmp_path / "x.yaml")
    assert main(["tune", str(push_bag), "--observer", "momentum", "--trials", "0",
                 "--out", out]) == 2
    assert "--trials" in capsys.readouterr().err
    assert main(["tune", str(tmp_path / "missing"), "--observer", "momentum",
                 "--out", out]) == 2
    assert "no bag" in capsys.readouterr().err


def test_the_search_space_keeps_every_trial_within_the_param_specs(free_series):
    from sensorless_impedance.core.params import SPECS

    space = tuning.search_space(free_series, "momentum")
    base, low, high = space["k_o"]
    spec = next(s for s in SPECS["momentum"] if s.name == "k_o")
    assert min(base) * low >= spec.low and max(base) * high <= spec.high
    assert low == pytest.approx(spec.low / 50.0) and high == pytest.approx(spec.high / 50.0)
    commanded = tuning.search_space(free_series, "ekf_commanded_torque")
    assert "process_noise_torque" not in commanded  # configured as 0: no scale to search
    assert "armature" not in commanded and "calibration" not in commanded  # read-only
    assert "process_noise_tau_ext" in commanded
