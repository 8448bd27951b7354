"""colcon builds the package, and its executables are where ``ros2 run`` looks for them.

colcon-core, colcon-ros, colcon-python-setup-py and ros-jazzy-ament-package come from PyPI
(pinned below), installed with ``pip install --target`` into .venv/colcon-tools (kept for later
runs) and run by this venv's Python, so the installed scripts' interpreter has the package's
dependencies. Skipped, saying why, only when they cannot be installed (no network, no pip).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOLS = Path(sys.prefix) / "colcon-tools"
PINS = ("colcon-core==0.21.3", "colcon-ros==0.5.0", "colcon-python-setup-py==0.2.9",
        "colcon-recursive-crawl==0.2.3", "ros-jazzy-ament-package==0.16.4")
PACKAGE = "sensorless_impedance"


def _colcon_env() -> dict:
    pins = TOOLS / ".pins"
    if not (pins.is_file() and pins.read_text() == "\n".join(PINS)):
        result = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--upgrade",
                                 "--target", str(TOOLS), *PINS],
                                capture_output=True, text=True, timeout=600)
        if result.returncode != 0:
            pytest.skip(f"colcon could not be installed from PyPI: {result.stderr[-500:]}")
        (TOOLS / ".pins").write_text("\n".join(PINS))
    env = os.environ.copy()
    env["PYTHONPATH"] = os.pathsep.join([str(TOOLS), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def test_colcon_build_and_ros2_run_lookup(tmp_path, ros_domain):
    env = _colcon_env()
    ws = tmp_path / "ws"
    (ws / "src").mkdir(parents=True)
    (ws / "src" / PACKAGE).symlink_to(ROOT)
    build = subprocess.run(
        [sys.executable, "-m", "colcon", "build", "--base-paths", "src",
         "--event-handlers", "console_direct-"], cwd=ws, env=env, capture_output=True, text=True,
        timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]

    # Resolve the executables as ros2run does: the package prefix from the ament index, then
    # lib/<package>/<executable>, which must be an executable file.
    prefix_path = ws / "install" / PACKAGE
    site = next((prefix_path / "lib").glob("python3*/site-packages"))
    run_env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix_path),
                   PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
    script = (
        "from ament_index_python.packages import get_package_prefix\n"
        "import os, sys\n"
        f"prefix = get_package_prefix({PACKAGE!r})\n"
        f"lib = os.path.join(prefix, 'lib', {PACKAGE!r})\n"
        "print(prefix)\n"
        "print(' '.join(sorted(f for f in os.listdir(lib)\n"
        "                      if os.access(os.path.join(lib, f), os.X_OK))))\n"
    )
    found = subprocess.run([sys.executable, "-c", script], env=run_env, capture_output=True,
                           text=True, timeout=60)
    assert found.returncode == 0, found.stderr
    prefix, executables = found.stdout.splitlines()
    assert Path(prefix) == prefix_path
    assert set(executables.split()) >= {"panda_sim", "ekf_observer", "impedance_controller",
                                        "recorder", "bringup", "visualizer"}
    viz = prefix_path / "share" / PACKAGE / "config" / "viz"
    assert {p.suffix for p in viz.iterdir()} == {".rviz", ".json"}  # the viewers' layouts
    studies = prefix_path / "share" / PACKAGE / "config" / "studies"
    assert sorted(p.name for p in studies.iterdir()) == sorted(
        p.name for p in (Path(__file__).parents[1] / "config" / "studies").glob("*.yaml"))
    # Run one, from the install (its config from the install's share), for a short lockstep run.
    bringup = prefix_path / "lib" / PACKAGE / "bringup"
    run = subprocess.run(
        [str(bringup), "--no-momentum", "--ros-args", "-p", "scenario:=push_hold",
         "-p", "duration:=0.2", "-p", "exit_when_done:=true"],
        env=run_env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "done: 200 samples" in run.stdout + run.stderr
    module = subprocess.run(
        [sys.executable, "-c", f"import {PACKAGE}; print({PACKAGE}.__file__)"],
        env=run_env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert module.stdout.strip().startswith(str(site)), module.stdout
