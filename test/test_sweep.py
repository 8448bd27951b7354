"""``sensorless-impedance sweep``: the SPEC's checks, the table, resuming a killed study, and the
same table from a real two-node Ray cluster on 127.0.0.1 as from a local Ray."""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from sensorless_impedance.cli import main
from sensorless_impedance.studies.sweep import (
    JOURNAL,
    TABLE,
    WALL_CLOCK_KEYS,
    Journal,
    flatten_metrics,
    load_spec,
    read_table,
)

#: Four trials: the first two refused by the stability check (mass 0.01: no delay margin), the
#: last two run (seeds 0 and 1). Short runs: the test is of the study, not of the loop.
SPEC = """\
scenario: push_hold
duration: 0.3
seeds: [0, 1]
grid:
  impedance_controller.mass: [0.01, 10.0]
  ekf_observer.process_noise_tau_ext: [3.0e-3]
"""
#: Bounds of the subprocesses [s]: a trial takes ~10 s here, Ray's start 10-40 s.
SWEEP_TIMEOUT = 240.0
RAY_START_TIMEOUT = 90.0


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(MPLBACKEND="Agg", **extra)
    return env


def _sweep_command(spec: Path, out: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "sensorless_impedance.cli", "sweep", str(spec), "--out",
            str(out), "--json", "--no-progress", *args]


def _run_sweep(spec: Path, out: Path, *args: str, env: dict | None = None) -> dict:
    done = subprocess.run(_sweep_command(spec, out, *args), env=env or _env(),
                          capture_output=True, text=True, timeout=SWEEP_TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)


def _journal_lines(out: Path) -> int:
    path = out / JOURNAL
    if not path.is_file():
        return 0
    return path.read_bytes().count(b"\n")


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("spec") / "study.yaml"
    path.write_text(SPEC)
    return path


@pytest.fixture(scope="module")
def local_run(spec_file, tmp_path_factory):
    """The uninterrupted study on a local Ray with 2 workers: (folder, summary, table)."""
    out = tmp_path_factory.mktemp("local")
    summary = _run_sweep(spec_file, out, "--workers", "2")
    return out, summary, read_table(out / TABLE)


# --- the SPEC --------------------------------------------------------------------------------
def test_spec_gives_every_combination_times_every_seed_with_stable_keys(spec_file, tmp_path):
    spec = load_spec(spec_file)
    trials = spec.trials()
    assert [(t.params["impedance_controller.mass"], t.seed) for t in trials] == [
        (0.01, 0), (0.01, 1), (10.0, 0), (10.0, 1)]
    assert len({t.key for t in trials}) == 4
    assert [t.key for t in load_spec(spec_file).trials()] == [t.key for t in trials]
    # Negative control: another duration is another study, whose trials have other keys.
    other = tmp_path / "other.yaml"
    other.write_text(SPEC.replace("duration: 0.3", "duration: 0.4"))
    assert not {t.key for t in load_spec(other).trials()} & {t.key for t in trials}


@pytest.mark.parametrize("text, line, key, problem", [
    (SPEC.replace("impedance_controller.mass:", "impedance_controller.mas:"), 5,
     "grid.impedance_controller.mas", "unknown parameter 'mas'"),
    (SPEC.replace("ekf_observer.process_noise_tau_ext: [3.0e-3]",
                  "panda_sim.friction_scale:\n    - 1.0\n    - 20.0"), 8,
     "grid.panda_sim.friction_scale[1]", "above the maximum 10.0"),
    (SPEC.split("grid:")[0] + "grid: {}\n", 4, "grid", "non-empty mapping"),
    (SPEC.replace("[0.01, 10.0]", "[]"), 5, "grid.impedance_controller.mass", "non-empty list"),
    ("scenario: no_such_scenario\n" + SPEC.split("\n", 1)[1], 1, "scenario", "no_such_scenario"),
    (SPEC.replace("impedance_controller.mass:", "impedance_controller.max_wrench_force:"), 5,
     "grid.impedance_controller.max_wrench_force", "node only"),
    (SPEC.replace("impedance_controller.mass:", "panda_sim.seed:").replace("0.01, 10.0", "3"), 5,
     "grid.panda_sim.seed", "'seeds'"),
    (SPEC.replace("seeds: [0, 1]", "seeds: [0, -1]"), 3, "seeds[1]", "below the minimum"),
    (SPEC + "repeats: 3\n", 7, "repeats", "unknown key"),
    (SPEC.replace("[3.0e-3]", "[[1.0, 2.0]]"), 6,
     "grid.ekf_observer.process_noise_tau_ext[0]", "expected 7 values"),
])
def test_bad_spec_exits_2_naming_line_and_key_before_any_trial(tmp_path, capsys, text, line,
                                                               key, problem):
    spec = tmp_path / "bad.yaml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{spec}:{line}: {key}: " in err, err
    assert problem in err, err
    assert not out.exists()  # nothing ran, nothing was written


def test_flattened_metrics_keep_every_number_but_the_wall_clock():
    metrics = {"observers": {"ekf_observer": {"mean_rmse": 0.1, "joints": {"j1": {"rmse": 0.2}}}},
               "holds": [{"ratio": 1.0, "wrench": [0.0, 2.0]}], "notes": ["a", "b"],
               "stiffness": [2000.0, 100.0], "files": ["x.png"],
               "run": {"seed": 3, **{k: 1.5 for k in WALL_CLOCK_KEYS}}}
    assert flatten_metrics(metrics) == {
        "observers.ekf_observer.mean_rmse": 0.1, "observers.ekf_observer.joints.j1.rmse": 0.2,
        "holds.0.ratio": 1.0, "holds.0.wrench.0": 0.0, "holds.0.wrench.1": 2.0, "notes": "a; b",
        "stiffness.0": 2000.0, "stiffness.1": 100.0, "run.seed": 3}


def test_a_trial_without_records_writes_nothing_and_gives_the_recorded_runs_row(tmp_path):
    """records=False (what a trial runs): metrics from the samples in memory, equal to those
    of the bag the recorded run writes, a hold's compliance included."""
    from sensorless_impedance.studies.experiment import run_experiment

    recorded = run_experiment("push_hold", seed=3, out_dir=tmp_path / "recorded",
                              progress=False)
    bare = run_experiment("push_hold", seed=3, out_dir=tmp_path / "bare", progress=False,
                          records=False)
    assert not (tmp_path / "bare").exists()
    assert (tmp_path / "recorded" / "bag" / "metadata.yaml").is_file()
    row = flatten_metrics(recorded)
    assert len(recorded["holds"]) == 1 and recorded["run"]["messages"] > 0
    assert flatten_metrics(bare) == row and bare["files"] == []
    # Negative control: another seed, another row.
    other = run_experiment("push_hold", seed=4, progress=False, records=False)
    assert flatten_metrics(other) != row


def test_journal_drops_a_line_cut_short_and_appends_after_it(tmp_path):
    path = tmp_path / JOURNAL
    path.write_text(json.dumps({"key": "a", "status": "ok"}) + "\n" + '{"key": "b", "sta')
    journal = Journal(path)
    assert list(journal.records) == ["a"]
    journal.append({"key": "c", "status": "failed"})
    journal.close()
    assert list(Journal(path).records) == ["a", "c"]


# --- running studies -------------------------------------------------------------------------
def test_local_sweep_has_a_row_a_trial_with_its_parameters_metrics_and_errors(local_run):
    out, summary, (header, rows) = local_run
    assert {k: summary[k] for k in ("trials", "completed", "failed", "ran", "workers")} == {
        "trials": 4, "completed": 2, "failed": 2, "ran": 4, "workers": 2}
    assert summary["wall_s"] > 0 and summary["trials_per_hour"] > 0
    col = {name: i for i, name in enumerate(header)}
    assert header[:7] == ["index", "trial", "seed", "status", "error",
                          "impedance_controller.mass", "ekf_observer.process_noise_tau_ext"]
    assert [r[col["index"]] for r in rows] == ["0", "1", "2", "3"]
    assert not any(c.endswith(k) for c in header for k in WALL_CLOCK_KEYS)
    rmse = col["observers.ekf_observer.mean_rmse"]
    for row in rows[:2]:  # mass 0.01: refused before running, a row with the reason
        assert row[col["status"]] == "failed"
        assert row[col["error"]].startswith("gains refused: ") and "delay margin" in row[
            col["error"]]
        assert row[rmse] == ""
    for row, seed in zip(rows[2:], ("0", "1"), strict=True):
        assert row[col["status"]] == "ok" and row[col["error"]] == ""
        assert row[col["seed"]] == row[col["run.seed"]] == seed
        assert float(row[rmse]) > 0
    # The seeds' rows differ (so equal tables below are not equal by construction).
    assert rows[2][rmse] != rows[3][rmse]
    figures = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figures == ["ekf_observer.process_noise_tau_ext.png", "impedance_controller.mass.png"]


def test_killed_sweep_resumes_without_redoing_trials_to_the_same_table(local_run, spec_file,
                                                                      tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(_sweep_command(spec_file, out, "--workers", "2"), env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + SWEEP_TIMEOUT
        while _journal_lines(out) == 0 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:  # SIGKILL the sweep and what it started (its process group)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    journaled = _journal_lines(out)
    assert 1 <= journaled < 4, f"{journaled} trials journaled when killed"
    summary = _run_sweep(spec_file, out, "--workers", "2")
    assert summary["skipped"] == journaled and summary["ran"] == 4 - journaled
    assert read_table(out / TABLE) == local_run[2]
    assert _journal_lines(out) == 4
    # Run again: nothing left to run, the same table.
    again = _run_sweep(spec_file, out)
    assert again["ran"] == 0 and again["skipped"] == 4
    assert read_table(out / TABLE) == local_run[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _RayNode:
    """``ray start --block ...`` in its own process group, ready once it says so; stopped by
    signals to that process group (``ray stop`` would stop every Ray on the machine)."""

    def __init__(self, args: list[str], env: dict, log: Path):
        ray = Path(sys.executable).with_name("ray")
        self.proc = subprocess.Popen([str(ray), "start", "--block", "--num-cpus=1", *args],
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True)
        self.ready = threading.Event()
        self._log = log
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        with open(self._log, "w") as f:
            for line in self.proc.stdout:
                f.write(line)
                f.flush()
                if "Ray runtime started" in line:
                    self.ready.set()

    def wait_ready(self, timeout: float) -> float:
        """Seconds until it was ready; TimeoutError (with its output) if it was not in time or
        it ended."""
        t0 = time.monotonic()
        while not self.ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise TimeoutError(f"ray start not ready ({time.monotonic() - t0:.0f} s, exit "
                                   f"code {self.proc.poll()}): {self._log.read_text()}")
        return time.monotonic() - t0

    def terminate(self) -> None:
        """SIGTERM to its process group: ``ray start --block`` then stops what it started."""
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass

    def stop(self, wait: float = 5.0) -> None:
        """Terminate, wait up to ``wait`` s, then SIGKILL whatever of its group is left."""
        self.terminate()
        try:
            self.proc.wait(wait)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)


@pytest.fixture
def ray_cluster():
    """A Ray head and a second Ray node on 127.0.0.1 (one CPU each) with a token of their own:
    (address, the environment that reaches them)."""
    tmp = Path(tempfile.mkdtemp(prefix="ray-sweep-"))  # short: Ray's socket paths
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32))
    # A node's raylet waits for its agents' ports; on a loaded 2-core machine they may take
    # longer than Ray's default allows.
    env = _env(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token),
               RAY_agent_register_timeout_ms="120000")
    port = _free_port()
    address = f"127.0.0.1:{port}"
    nodes = []
    try:
        nodes.append(_RayNode(["--head", f"--port={port}", "--node-ip-address=127.0.0.1",
                               "--include-dashboard=false", f"--temp-dir={tmp}"], env,
                              tmp / "head.log"))
        nodes[0].wait_ready(RAY_START_TIMEOUT)
        for attempt in range(2):  # a raylet that timed out at its start is started once more
            node = _RayNode([f"--address={address}", "--node-ip-address=127.0.0.1"], env,
                            tmp / f"node{attempt}.log")
            nodes.append(node)
            try:
                node.wait_ready(RAY_START_TIMEOUT)
                break
            except TimeoutError:
                node.stop()
                if attempt == 1:
                    raise
        yield address, env
    finally:
        for node in nodes:  # all at once, then each waited for
            node.terminate()
        for node in reversed(nodes):
            node.stop()


def test_sweep_on_a_two_node_ray_cluster_gives_the_local_table(local_run, spec_file, tmp_path,
                                                             ray_cluster):
    address, env = ray_cluster
    out = tmp_path / "cluster"
    summary = _run_sweep(spec_file, out, "--address", address, env=env)
    assert summary["address"] == address
    assert summary["nodes"] == 2 and summary["workers"] == 2
    assert summary["ran"] == 4
    assert read_table(out / TABLE) == local_run[2]
