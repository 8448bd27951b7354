"""Tests of the end-to-end experiment: determinism, the bag as independent readers see it, clear
errors for bad inputs, config/panda.yaml against the code's defaults, and the CLI.

Independent oracles: the ``mcap`` reader (raw message bytes), ``mcap_ros2``'s decoder (ROS 2 CDR
from the bag's own schemas), PyYAML for metadata.yaml, the topic table of issue 2 section 3, and
the scripted operator's wrench (push_hold: 20 N down, flat from 1.3 s).
"""

from __future__ import annotations

import json
import re
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from sensorless_impedance import cli
from sensorless_impedance.analysis.report import FIGURES
from sensorless_impedance.core.config_file import (
    NODE_GROUPS,
    NODE_ONLY_PARAMS,
    SIM_TIME_NODES,
    load_params_file,
    params_file_text,
    section_specs,
)
from sensorless_impedance.core.conventions import BASE_FRAME, DT, JOINT_NAMES
from sensorless_impedance.core.operator import load_scenario
from sensorless_impedance.core.params import make_config, to_dict
from sensorless_impedance.core.resources import config_dir
from sensorless_impedance.studies.experiment import build_settings, run_experiment

JS, WS, ARR = "sensor_msgs/msg/JointState", "geometry_msgs/msg/WrenchStamped", \
    "std_msgs/msg/Float64MultiArray"
#: Issue 2, section 3: the topics of every bag and their types.
REQUIRED_TOPICS = {
    "/joint_states": JS,
    "/effort_command": ARR,
    "/impedance_controller/reference": ARR,
    "/panda_sim/external_joint_torques": JS,
    "/panda_sim/external_wrench_in_base_frame": WS,
    "/ekf_observer/external_joint_torques": JS,
    "/ekf_observer/external_wrench_in_base_frame": WS,
    "/momentum_observer/external_joint_torques": JS,
    "/momentum_observer/external_wrench_in_base_frame": WS,
}
#: Extra topics allowed besides the required ones: other observers' estimates (e.g. the K_O
#: sweep's), joint torques as JointState and wrenches as WrenchStamped.
EXTRA_ESTIMATE = re.compile(r"^/(?P<prefix>[A-Za-z0-9_.]+)/external_(?P<kind>joint_torques|"
                            r"wrench_in_base_frame)$")
CLI_DURATION = 2.0  # [s]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _mcap_file(bag_dir: Path) -> Path:
    files = sorted(bag_dir.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def _messages(bag_dir: Path) -> list[tuple]:
    """Every message of the bag as (topic, log_time, publish_time, sequence, data bytes)."""
    with open(_mcap_file(bag_dir), "rb") as f:
        return [(ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                for _, ch, m in make_reader(f).iter_messages(log_time_order=True)]


# --------------------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def seeded_bags(tmp_path_factory):
    """push_hold for 1.5 s: twice with seed 0, once with seed 1."""
    root = tmp_path_factory.mktemp("seeds")
    out = {}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        run_experiment("push_hold", duration=1.5, seed=seed, out_dir=root / name, progress=False)
        out[name] = _messages(root / name / "bag")
    return out


def test_same_seed_gives_identical_messages(seeded_bags):
    a, b = seeded_bags["a"], seeded_bags["b"]
    assert len(a) > 9 * 1500
    assert len(a) == len(b)
    for ma, mb in zip(a, b, strict=True):
        assert ma == mb


def test_different_seed_gives_different_measurements(seeded_bags):
    a, c = seeded_bags["a"], seeded_bags["c"]
    assert [m[:2] for m in a] == [m[:2] for m in c]  # same topics and stamps ...
    js_a = [m[4] for m in a if m[0] == "/joint_states"]
    js_c = [m[4] for m in c if m[0] == "/joint_states"]
    differing = sum(x != y for x, y in zip(js_a, js_c, strict=True))
    assert differing >= 0.99 * len(js_a)  # ... but other noise on every sample


# --------------------------------------------------------------------------------------------------
# The CLI and the bag it writes
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "results"
    code = cli.main(["experiment", "--scenario", "push_hold", "--duration", str(CLI_DURATION),
                     "--out", str(out), "--no-progress"])
    return code, out


def test_cli_experiment_writes_bag_metrics_and_figures(cli_run):
    code, out = cli_run
    assert code == 0
    assert not (out / "reflex.json").exists()  # the control of test_reflex.py's diverged run
    assert (out / "bag" / "metadata.yaml").is_file()
    _mcap_file(out / "bag")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["run"]["scenario"] == "push_hold"
    assert metrics["run"]["duration_s"] == CLI_DURATION
    assert {"ekf_observer", "momentum_observer"} <= set(metrics["observers"])
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(FIGURES) and len(pngs) == 4
    for name in pngs:
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 1000


def test_cli_analyze_reads_the_bag_back(cli_run, tmp_path, capsys):
    _, out = cli_run
    capsys.readouterr()
    assert cli.main(["analyze", str(out / "bag"), "--out", str(tmp_path)]) == 0
    assert "ekf_observer" in capsys.readouterr().out
    again = json.loads((tmp_path / "metrics.json").read_text())
    first = json.loads((out / "metrics.json").read_text())
    # The same bag gives the same numbers whether analysed by `experiment` or by `analyze`.
    assert again["observers"] == first["observers"]
    assert again["holds"] == first["holds"]
    assert sorted(p.name for p in tmp_path.glob("*.png")) == sorted(FIGURES)


def _ros2_messages(mcap_path: Path):
    with warnings.catch_warnings():  # mcap_ros2.reader warns that it is deprecated
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages
    return read_ros2_messages(str(mcap_path))


def test_mcap_ros2_decoder_reads_topics_types_and_counts(cli_run):
    _, out = cli_run
    n_samples = int(round(CLI_DURATION / DT))
    counts: Counter = Counter()
    types: dict[str, str] = {}
    last: dict[str, object] = {}
    at_hold: dict[str, object] = {}
    t_hold_ns = int(1.5e9)  # push_hold: flat top from 1.3 s
    for m in _ros2_messages(_mcap_file(out / "bag")):
        topic = m.channel.topic
        counts[topic] += 1
        types[topic] = m.schema.name
        msg = m.ros_msg
        if hasattr(msg, "header"):
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert stamp == m.log_time_ns  # computed from the sample stamped so
        if m.schema.name == JS:
            assert list(msg.name) == list(JOINT_NAMES)
        if m.schema.name == WS:
            assert msg.header.frame_id == BASE_FRAME
        if m.log_time_ns == t_hold_ns:
            at_hold[topic] = msg
        last[topic] = msg
    for topic, msg_type in REQUIRED_TOPICS.items():
        assert types.get(topic) == msg_type, topic
    for topic, msg_type in types.items():
        if topic not in REQUIRED_TOPICS:
            match = EXTRA_ESTIMATE.match(topic)
            assert match and match["prefix"] != "panda_sim", topic
            assert msg_type == (JS if match["kind"] == "joint_torques" else WS), topic
            assert f"/{match['prefix']}/external_joint_torques" in types, topic
    assert set(counts.values()) == {n_samples}
    # Contents: the arrays have their documented lengths, the truth is the operator's push.
    assert len(last["/effort_command"].data) == 7
    assert len(last["/impedance_controller/reference"].data) == 21
    assert len(last["/joint_states"].position) == len(last["/joint_states"].velocity) == 7
    truth = at_hold["/panda_sim/external_wrench_in_base_frame"].wrench
    np.testing.assert_allclose([truth.force.x, truth.force.y, truth.force.z], [0.0, 0.0, -20.0],
                               atol=1e-12)
    ekf = at_hold["/ekf_observer/external_wrench_in_base_frame"].wrench
    assert ekf.force.z == pytest.approx(-20.0, abs=1.0)  # [N]


def test_metadata_yaml_counts_match_the_mcap_file(cli_run):
    _, out = cli_run
    with open(_mcap_file(out / "bag"), "rb") as f:
        reader = make_reader(f)
        counts = Counter(ch.topic for _, ch, _ in reader.iter_messages())
    with open(_mcap_file(out / "bag"), "rb") as f:
        summary = make_reader(f).get_summary()
    mcap_types = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    info = yaml.safe_load((out / "bag" / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"]
    listed = {e["topic_metadata"]["name"]: e for e in info["topics_with_message_count"]}
    assert set(listed) == set(counts)
    for topic, entry in listed.items():
        assert entry["message_count"] == counts[topic], topic
        assert entry["topic_metadata"]["type"] == mcap_types[topic], topic
    assert info["message_count"] == sum(counts.values())
    assert info["duration"]["nanoseconds"] == int(round((CLI_DURATION - DT) * 1e9))
    assert [Path(p).name for p in info["relative_file_paths"]] == [_mcap_file(out / "bag").name]


# --------------------------------------------------------------------------------------------------
# Clear errors
# --------------------------------------------------------------------------------------------------
def test_unknown_scenario_name_lists_the_available_ones():
    with pytest.raises(ValueError, match=r"unknown scenario 'no_such_scenario'") as exc:
        load_scenario("no_such_scenario")
    assert "paper" in str(exc.value) and "push_hold" in str(exc.value)


def test_cli_unknown_scenario_exits_2_with_a_message(tmp_path, capsys):
    out = tmp_path / "results"
    code = cli.main(["experiment", "--scenario", "no_such_scenario", "--out", str(out),
                     "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'no_such_scenario'" in err and "push_hold" in err
    assert not (out / "bag").exists()


MALFORMED_SCENARIOS = [
    # (text, what the message must contain)
    ("name: bad\nduration: 2.0\nevents:\n  - kind: push\n    vector: [0.0, -20.0]\n"
     "    start: 0.5\n    duration: 1.0\n    ramp: 0.2\n",
     [":5:", "events[0].vector", "3 finite numbers"]),
    ("name: bad\nduration: 2.0\nevents:\n  - kind: shove\n    vector: [0.0, 0.0, -20.0]\n"
     "    start: 0.5\n    duration: 1.0\n    ramp: 0.2\n",
     [":4:", "events[0].kind", "'shove'"]),
    ("name: bad\nduration: 2.0\nevents: [\n", ["not valid YAML"]),
    ("name: bad\nevents: []\n", ["missing key 'duration'"]),
]


@pytest.mark.parametrize("text, expected", MALFORMED_SCENARIOS)
def test_malformed_scenario_file_names_file_line_and_problem(tmp_path, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as exc:
        load_scenario(path)
    message = str(exc.value)
    assert str(path) in message
    for part in expected:
        assert part in message, message


def test_cli_malformed_scenario_exits_2_naming_the_problem(tmp_path, capsys):
    text, expected = MALFORMED_SCENARIOS[0]
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert cli.main(["experiment", "--scenario", str(path), "--out", str(tmp_path / "r"),
                     "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and all(part in err for part in expected), err


STRONG_PUSH = ("name: strong\nduration: 0.2\nevents:\n  - kind: push\n"
               "    vector: [0.0, 0.0, -350.0]\n    start: 0.0\n    duration: 0.2\n"
               "    ramp: 0.1\n")


def test_cli_push_beyond_max_applied_force_exits_2_unless_the_bound_is_raised(tmp_path, capsys):
    """A 350 N push: refused with the default bound (300 N) naming the file, line and field;
    accepted with max_applied_force 400 N in the params file (the parameter decides)."""
    scenario = tmp_path / "strong.yaml"
    scenario.write_text(STRONG_PUSH)
    args = ["experiment", "--scenario", str(scenario), "--duration", "0.05", "--no-progress"]
    assert cli.main(args + ["--out", str(tmp_path / "refused")]) == 2
    err = capsys.readouterr().err
    assert f"{scenario}:5: events[0].vector: force 350 N is above max_applied_force 300 N" in err
    assert not (tmp_path / "refused" / "bag").exists()
    params = tmp_path / "params.yaml"
    params.write_text("panda_sim:\n  ros__parameters:\n    max_applied_force: 400.0\n")
    assert build_settings(params).plant.max_applied_force == 400.0
    assert cli.main(args + ["--out", str(tmp_path / "run"), "--params-file", str(params)]) == 0
    assert (tmp_path / "run" / "metrics.json").is_file()


def test_cli_experiment_starts_from_the_given_configuration(tmp_path, capsys):
    """--q: the run starts there (the bag's first joint state, the metrics), says whether it is
    in the regular workspace, and a configuration outside the joint limits exits 2 naming the
    joint."""
    import json

    q = [0.5, -0.3, 0.2, -2.0, 0.1, 1.8, 0.7]
    out = tmp_path / "run"
    args = ["experiment", "--scenario", "workspace", "--duration", "0.05", "--no-progress"]
    assert cli.main(args + ["--out", str(out), "--q", " ".join(map(str, q))]) == 0
    run = json.loads((out / "metrics.json").read_text())["run"]
    assert run["initial_configuration"] == q and run["regular_workspace"] is True
    assert "outside the regular workspace" not in capsys.readouterr().out
    stretched = [0.0, 0.0, 0.0, -0.08, 0.0, 0.1, 0.0]  # elbow straight: singular, near a limit
    assert cli.main(args + ["--out", str(tmp_path / "s"),
                            "--q", ",".join(map(str, stretched))]) == 0
    assert "outside the regular workspace" in capsys.readouterr().out
    bad = [0.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0]  # joint 4 above its -0.0698 rad limit
    assert cli.main(args + ["--out", str(tmp_path / "b"), "--q", " ".join(map(str, bad))]) == 2
    assert "panda_joint4 at 0.5 rad is outside its limits" in capsys.readouterr().err
    assert cli.main(args + ["--out", str(tmp_path / "c"), "--q", "1 2 3"]) == 2
    assert "--q: expected 7 joint positions" in capsys.readouterr().err


BAD_KP = [1000.0, 1500.0, 1500.0, 1500.0, 400.0, 200.0]  # 6 gains for 7 joints


def _params_file(tmp_path: Path, kp) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(
        "impedance_controller:\n"
        "  ros__parameters:\n"
        "    stiffness: [2000.0, 2000.0, 2000.0, 100.0, 100.0, 100.0]\n"
        f"    kp: {kp}\n"
    )
    return path


def test_wrong_length_gain_vector_in_params_file_names_file_node_and_parameter(tmp_path):
    path = _params_file(tmp_path, BAD_KP)
    with pytest.raises(ValueError) as exc:
        load_params_file(path)
    message = str(exc.value)
    for part in (str(path), "impedance_controller", "kp", "expected 7 values, got 6"):
        assert part in message, message


def test_params_file_error_gives_the_line(tmp_path):
    """load_params_file's docstring: "ValueError naming the file, line, node and parameter of any
    problem"; kp is on line 4."""
    path = _params_file(tmp_path, BAD_KP)
    with pytest.raises(ValueError, match=re.escape(f"{path}:4")):
        load_params_file(path)


def test_cli_wrong_length_gain_vector_exits_2(tmp_path, capsys):
    path = _params_file(tmp_path, BAD_KP)
    assert cli.main(["experiment", "--scenario", "push_hold", "--duration", "0.1",
                     "--params-file", str(path), "--out", str(tmp_path / "r"),
                     "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "kp" in err and "expected 7 values, got 6" in err, err


@pytest.mark.parametrize(
    "group, name, value, expected",
    [
        ("controller", "kp", BAD_KP, "controller: kp: expected 7 values, got 6"),
        ("controller", "stiffness", [2000.0] * 5,
         "controller: stiffness: expected 6 values, got 5"),
        ("controller", "kd", 30.0, "controller: kd: expected a list of 7 numbers"),
        ("ekf", "process_noise_tau_ext", [1e-3] * 8,
         "ekf: process_noise_tau_ext: expected 7 values, got 8"),
        ("momentum", "k_o", [50.0] * 6, "momentum: k_o: expected 7 values, got 6"),
        ("controller", "kp", [1000.0] * 6 + ["x"], "controller: kp[6]: expected a number"),
        ("controller", "stifness", [1.0] * 6, "controller: unknown parameter 'stifness'"),
    ],
)
def test_make_config_rejects_bad_vectors_naming_the_parameter(group, name, value, expected):
    with pytest.raises(ValueError, match=re.escape(expected)):
        make_config(group, {name: value})


# --------------------------------------------------------------------------------------------------
# config/panda.yaml
# --------------------------------------------------------------------------------------------------
def test_panda_yaml_holds_the_code_defaults():
    path = config_dir() / "panda.yaml"
    data = yaml.safe_load(path.read_text())
    assert set(data) == set(NODE_ONLY_PARAMS)  # every node's section (the recorder's too)
    for node in NODE_ONLY_PARAMS:
        values = dict(data[node]["ros__parameters"])
        assert values.pop("use_sim_time", False) == (node in SIM_TIME_NODES), node
        specs = {s.name: s for s in section_specs(node)}  # the driver's parameters too
        assert set(values) == set(specs), node  # every parameter, nothing else
        for name, spec in specs.items():
            value = values[name]
            if isinstance(spec.default, tuple):
                assert isinstance(value, list) and len(value) == len(spec.default), name
                kind = str if isinstance(spec.default[0], str) else float  # YAML 1.1 floats
                assert all(isinstance(v, kind) for v in value), (name, value)
                assert tuple(value) == spec.default, name
            else:
                assert type(value) is type(spec.default) and value == spec.default, name
    # The loader agrees, and the file is what the generator writes.
    assert set(load_params_file(path)) == set(NODE_GROUPS.values())
    assert path.read_text() == params_file_text()


def test_default_settings_are_the_code_defaults():
    """The experiment reads config/panda.yaml; that gives the same configs as the specs."""
    settings = build_settings()
    for group in ("controller", "ekf", "momentum", "plant"):
        assert to_dict(getattr(settings, group)) == to_dict(make_config(group)), group
