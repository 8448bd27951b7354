"""The mismatch report's data, tables and README update (the runs themselves are the
`mismatch-report` command's, too long for a test)."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.config_file import load_params_file
from sensorless_impedance.core.conventions import JOINT_NAMES
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.studies.mismatch import (
    MISMATCH_PLANT,
    README_BEGIN,
    README_END,
    build_report,
    format_report,
    plot_report,
    update_readme,
)


def test_config_file_holds_the_same_mismatch():
    values = load_params_file(config_dir() / "mismatch.yaml")["plant"]
    assert set(values) == set(MISMATCH_PLANT)
    for key, value in MISMATCH_PLANT.items():
        assert np.allclose(values[key], value), key


def _metrics(scale: float) -> dict:
    joints = {n: {"rmse": scale * (j + 1) / 10, "delay_ms": 10.0 + j, "nrmse": 0.01, "peak": 1.0}
              for j, n in enumerate(JOINT_NAMES)}
    mean = float(np.mean([v["rmse"] for v in joints.values()]))
    return {"observers": {p: {"joints": joints, "mean_rmse": mean}
                          for p in ("ekf_observer", "ekf_commanded_torque_observer",
                                    "momentum_observer")}}


@pytest.fixture
def report():
    runs = {"matched": _metrics(1.0), "mismatched": _metrics(20.0), "calibrated": _metrics(2.5)}
    cal = {"level": "inertial", "friction_choice": ["gaz"] * 7,
           "held_out_rmse_before": [1.0] * 7, "held_out_rmse_after": [0.4, 0.6, 0.4, 0.5, 0.4, 0.4, 0.4]}
    return build_report(runs, cal, None)


def test_targets_are_evaluated(report):
    for v in report["targets_within_2x"].values():
        assert v["ratio"] == pytest.approx(2.5) and v["within_2x"] is False
    h = report["calibration_halves_joints_2_4"]
    assert h["panda_joint2"]["halved"] is False and h["panda_joint4"]["halved"] is True
    text = format_report(report)
    assert "ratio 2.50 (NOT met)" in text
    assert "panda_joint2 x0.600 (NOT met), panda_joint4 x0.500 (met)" in text
    assert text.count("| ekf_observer |") == 3


def test_readme_block_is_replaced_in_place(tmp_path, report):
    readme = tmp_path / "README.md"
    readme.write_text("# title\n\nintro\n")
    update_readme(readme, "first")
    update_readme(readme, "second")
    body = readme.read_text()
    assert body.count(README_BEGIN) == 1 and body.count(README_END) == 1
    assert "second" in body and "first" not in body and body.startswith("# title\n\nintro\n")
    plot_report(report, tmp_path / "fig.png")
    assert (tmp_path / "fig.png").stat().st_size > 10_000
