"""The mismatch report's data, tables and README update (the runs themselves are the
`mismatch-report` command's, too long for a test)."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core.config_file import load_params_file
from sensorless_impedance.core.conventions import JOINT_NAMES
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.studies.mismatch import (
    README_BEGIN,
    README_END,
    build_report,
    describe_plant,
    format_report,
    mismatch_plant,
    plot_report,
    update_readme,
)


def test_the_mismatched_plant_is_the_config_file_and_differs_from_the_default():
    plant = mismatch_plant()
    assert plant == load_params_file(config_dir() / "mismatch.yaml")["plant"]
    default, mismatched = make_config("plant", None), make_config("plant", plant)
    for key in plant:
        assert not np.allclose(getattr(default, key), getattr(mismatched, key)), key


def test_the_mismatched_plant_follows_the_file_and_refuses_one_without_a_plant(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("panda_sim:\n  ros__parameters:\n    friction_scale: 2.0\n    payload_mass: 1.5\n")
    plant = mismatch_plant(f)
    assert plant == {"friction_scale": 2.0, "payload_mass": 1.5}
    assert describe_plant(plant) == "friction x2, 1.5 kg payload"
    f.write_text("panda_sim:\n  ros__parameters:\n    friction_scale: -1.0\n")
    with pytest.raises(ValueError, match="friction_scale"):
        mismatch_plant(f)
    f.write_text("impedance_controller:\n  ros__parameters: {}\n")
    with pytest.raises(ValueError, match="sets no panda_sim parameter"):
        mismatch_plant(f)


def test_the_report_describes_the_plant_it_was_run_on():
    text = describe_plant(mismatch_plant())
    assert text == "link masses +-10 %, friction x1.5, armature 0.1/0.05 kg m^2, 0.5 kg payload"
    assert describe_plant({"link_mass_scales": [1.2] * 7}) == "link masses x1.2"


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
           "held_out_rmse_before": [1.0] * 7,
           "held_out_rmse_after": [0.4, 0.6, 0.4, 0.5, 0.4, 0.4, 0.4]}
    return build_report(runs, cal, None, {"payload_mass": 2.0})


def test_targets_are_evaluated(report):
    for v in report["targets_within_2x"].values():
        assert v["ratio"] == pytest.approx(2.5) and v["within_2x"] is False
    h = report["calibration_halves_joints_2_4"]
    assert h["panda_joint2"]["halved"] is False and h["panda_joint4"]["halved"] is True
    text = format_report(report)
    assert "ratio 2.50 (NOT met)" in text
    assert "panda_joint2 x0.600 (NOT met), panda_joint4 x0.500 (met)" in text
    assert text.count("| ekf_observer |") == 3
    assert "*mismatched*: 2 kg payload, observers on the nominal model" in text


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
