"""The fast replay gives the numbers of the per-message path: the indexed bulk read of a bag, the
pipeline's whole-recording run, and analyze reading only its topics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sensorless_impedance.analysis.report import analyze_bag
from sensorless_impedance.core.conventions import JOINT_NAMES, Topics
from sensorless_impedance.core.observer_pipeline import ObserverPipeline
from sensorless_impedance.core.operator import ScriptedOperator, load_scenario
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.runner import ClosedLoop
from sensorless_impedance.formats import bag as bag_module
from sensorless_impedance.formats.bag import BagWriter, raw_messages, read_bag
from sensorless_impedance.formats.cdr import JointStateEncoder, MsgType
from sensorless_impedance.formats.recording import config_yaml_text, write_run_bag
from sensorless_impedance.studies.experiment import build_settings
from sensorless_impedance.studies.replay import (
    OBSERVERS,
    estimate,
    observer_values,
    read_inputs,
    replay_arrays,
)

N_STEPS = 1500
#: The wrench of a replay against the per-sample pipeline's: their Jacobians are two double
#: precision evaluations (a few 1e-16 apart), through J^-T of a condition number below 1e3.
WRENCH_RTOL, WRENCH_ATOL = 1e-12, 1e-12  # [-], [N, Nm]


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory):
    """A 1.5 s push_hold run's bag (the push starts at 1 s), every topic the experiment writes."""
    sc = load_scenario("push_hold")
    settings = build_settings(scenario=sc)
    op = ScriptedOperator(sc)
    loop = ClosedLoop(settings, lambda t: op.wrench(t).copy(), np.array(sc.initial_configuration))
    log = loop.run(N_STEPS)
    path = tmp_path_factory.mktemp("run") / "bag"
    write_run_bag(log, path, config_yaml_text(settings))
    return path


def _same_series(a, b, where):
    assert type(a) is type(b), where
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, (where, f.name)
            assert np.array_equal(x, y, equal_nan=True), (where, f.name)  # to the last bit
        else:
            assert x == y, (where, f.name)


def _read_both(path, monkeypatch, **kwargs):
    fast = read_bag(path, **kwargs)
    with monkeypatch.context() as m:
        m.setattr(bag_module, "_read_indexed", lambda *args: False)
        slow = read_bag(path, **kwargs)
    return fast, slow


def test_the_indexed_bulk_read_equals_the_per_message_read_bit_for_bit(run_bag, monkeypatch):
    fast, slow = _read_both(run_bag, monkeypatch)
    assert fast.types == slow.types and fast.counts == slow.counts
    assert fast.metadata == slow.metadata
    assert set(fast.topics) == set(slow.topics) and Topics.REFERENCE in fast.topics
    for topic in fast.topics:
        _same_series(fast.topics[topic], slow.topics[topic], topic)
    # Reading a few topics decodes only those and still lists and counts all of them.
    few, _ = _read_both(run_bag, monkeypatch, topics=[Topics.JOINT_STATES])
    assert set(few.topics) == {Topics.JOINT_STATES}
    assert few.counts == slow.counts and few.types == slow.types
    _same_series(few.topics[Topics.JOINT_STATES], slow.topics[Topics.JOINT_STATES], "few")


def test_raw_messages_are_the_mcap_readers_messages(run_bag):
    from mcap.reader import make_reader

    topics = [Topics.JOINT_STATES, Topics.REFERENCE, Topics.TRUTH_WRENCH]
    ours = raw_messages(run_bag, topics)
    with open(next(run_bag.glob("*.mcap")), "rb") as stream:
        theirs = [(c.topic, m.log_time, m.publish_time, m.data)
                  for _, c, m in make_reader(stream).iter_messages(topics=topics,
                                                                   log_time_order=True)]
    assert len(ours) == 3 * N_STEPS
    # same multiset, each topic in the same order
    for topic in topics:
        assert [m for m in ours if m[0] == topic] == [m for m in theirs if m[0] == topic]
    assert [m[1] for m in ours] == sorted(m[1] for m in ours)


def test_a_message_of_another_layout_falls_back_to_the_per_message_decoder(tmp_path,
                                                                           monkeypatch):
    """One message with the joints in another order (and one without effort): the bulk path
    does not take the topic, the per-message path reorders it, the numbers are the same."""
    rng = np.random.default_rng(0)
    q, qd, tau = rng.normal(size=(3, 20, 7))
    usual = JointStateEncoder(JOINT_NAMES)
    reversed_names = JointStateEncoder(tuple(reversed(JOINT_NAMES)))
    path = tmp_path / "bag"
    with BagWriter(path) as w:
        w.add_topic(Topics.JOINT_STATES, MsgType.JOINT_STATE)
        for k in range(20):
            t = 1_000_000 * (k + 1)
            if k == 7:
                data = reversed_names.encode(t, q[k][::-1], qd[k][::-1], tau[k][::-1])
            elif k == 11:
                data = usual.encode(t, q[k], qd[k], None)
            else:
                data = usual.encode(t, q[k], qd[k], tau[k])
            w.write(Topics.JOINT_STATES, data, t)
    fast, slow = _read_both(path, monkeypatch)
    _same_series(fast.topics[Topics.JOINT_STATES], slow.topics[Topics.JOINT_STATES], "js")
    js = fast.topics[Topics.JOINT_STATES]
    assert np.array_equal(js.position, q)
    assert np.all(np.isnan(js.effort[11])) and np.array_equal(js.effort[7], tau[7])


@pytest.mark.parametrize("observer", OBSERVERS)
def test_the_pipelines_run_equals_its_step_one_sample_at_a_time(run_bag, observer):
    bag = read_inputs(run_bag, observer)
    fast = estimate(bag, observer)
    # The per-sample loop the replay ran before: one ObserverPipeline.step a sample.
    from sensorless_impedance.core.observers import make_observer, observer_entry
    from sensorless_impedance.studies.replay import references

    entry = observer_entry(observer)
    js, q, qd, effort, _, dt = replay_arrays(bag)
    cfg = make_config(entry.group, observer_values(bag, entry.group))
    ctrl = make_config("controller", observer_values(bag, "controller"))
    u = references(bag, js, observer) if entry.input == "reference" else None
    pipeline = ObserverPipeline(make_observer(observer, cfg, dt, controller=ctrl))
    tau, wrench = np.empty((len(q), 7)), np.empty((len(q), 6))
    for k in range(len(q)):
        est = pipeline.step(q[k], qd[k], effort[k], u[k - 1] if u is not None and k else None)
        tau[k], wrench[k] = est.tau_ext, est.wrench
    assert np.array_equal(fast["tau"], tau)
    # The run's Jacobians come from the compiled chain kinematics in one call, the step's from
    # Pinocchio: the same wrench to rounding.
    np.testing.assert_allclose(fast["wrench"], wrench, rtol=WRENCH_RTOL, atol=WRENCH_ATOL)
    assert np.any(tau != 0.0)  # a real estimate, not zeros on both sides


def test_analyze_of_a_path_reads_only_its_topics_and_gives_the_full_reads_metrics(run_bag,
                                                                                monkeypatch):
    from sensorless_impedance.analysis.report import analysed_topics

    wanted = analysed_topics(read_bag(run_bag, topics=()).types)
    assert Topics.REFERENCE not in wanted and Topics.EFFORT_COMMAND not in wanted
    assert Topics.TRUTH_TORQUES in wanted and Topics.estimate_torques("ekf_observer") in wanted
    with monkeypatch.context() as m:
        m.setattr(bag_module, "_read_indexed", lambda *args: False)
        full = analyze_bag(read_bag(run_bag))
    assert analyze_bag(run_bag) == full
    assert full["ground_truth"] and "ekf_observer" in full["observers"]


def test_benchmark_replay_prints_the_realtime_factors_of_every_observer_and_analyze(run_bag,
                                                                                    capsys):
    import json
    import math

    from sensorless_impedance.cli import main

    assert main(["benchmark", "--replay", "--bag", str(run_bag), "--repeat", "2", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["repeat"] == 2
    assert set(r["observe_realtime_factor"]) == set(OBSERVERS)
    assert set(r["observe_command_realtime_factor"]) == set(OBSERVERS)
    assert r["duration_s"] == pytest.approx(N_STEPS * 1e-3) and r["samples"] == N_STEPS
    for name in OBSERVERS:  # the factor is the bag's duration over its fastest run's time
        x, wall = r["observe_realtime_factor"][name], r["wall_s"]["observe"][name]
        assert math.isfinite(x) and x == pytest.approx(r["duration_s"] / wall)
        assert len(r["wall_s_runs"]["observe"][name]) == 2
        assert wall == min(r["wall_s_runs"]["observe"][name])
    assert r["analyze_realtime_factor"] == pytest.approx(r["duration_s"] / r["wall_s"]["analyze"])


def test_benchmark_replay_refuses_a_repeat_below_one(capsys):
    from sensorless_impedance.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["benchmark", "--replay", "--repeat", "0"])
    assert exit_.value.code == 2
    assert "--repeat" in capsys.readouterr().err
