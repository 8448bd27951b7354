"""Scripted operator: wrench profile, holds, scenario validation and the shipped scenarios."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from sensorless_impedance.core.conventions import DT, Q_READY
from sensorless_impedance.core.operator import (
    Event,
    Scenario,
    ScriptedOperator,
    load_scenario,
    parse_scenario,
)
from sensorless_impedance.core.resources import CONFIG_ENV, config_dir, scenario_path


def make_scenario(*events: Event, duration: float = 10.0) -> Scenario:
    return Scenario(name="t", description="", duration=duration, events=tuple(events))


def event_dict(**overrides) -> dict:
    raw = {"kind": "push", "vector": [0.0, 0.0, -20.0], "start": 1.0, "duration": 2.0, "ramp": 0.3}
    raw.update(overrides)
    return raw


def scenario_dict(*events: dict, **overrides) -> dict:
    raw = {"name": "t", "duration": 10.0, "events": list(events) or [event_dict()]}
    raw.update(overrides)
    return raw


def write(tmp_path: Path, text: str, name: str = "scenario.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
    return path


PUSH = Event(kind="push", vector=(3.0, -4.0, 12.0), start=1.0, duration=2.0, ramp=0.3)
TWIST = Event(kind="twist", vector=(0.0, 0.0, 2.0), start=2.0, duration=3.0, ramp=0.4)


# --------------------------------------------------------------------------------------------------
# Wrench profile
# --------------------------------------------------------------------------------------------------
def test_wrench_is_zero_outside_events():
    op = ScriptedOperator(make_scenario(PUSH))
    for t in (0.0, 0.5, 0.999, 3.0, 3.5, 10.0):
        np.testing.assert_array_equal(op.wrench(t), np.zeros(6))


def test_wrench_equals_vector_on_flat_top():
    op = ScriptedOperator(make_scenario(PUSH, TWIST))
    for t in np.linspace(1.3, 1.999, 50):
        np.testing.assert_allclose(op.wrench(t), [3.0, -4.0, 12.0, 0, 0, 0], atol=0, rtol=0)
    for t in np.linspace(3.0, 4.6, 50):  # the push has ended; the twist is flat
        np.testing.assert_allclose(op.wrench(t), [0, 0, 0, 0.0, 0.0, 2.0], atol=0, rtol=0)


def test_wrench_is_continuous_within_the_ramp_slope():
    op = ScriptedOperator(make_scenario(PUSH, TWIST))
    times = np.arange(0.0, 6.0, DT)
    h = op.wrench_series(times)
    jumps = np.abs(np.diff(h, axis=0))
    # Raised cosine: the largest slope is |v| pi / (2 ramp).
    force_limit = np.linalg.norm(PUSH.vector) * math.pi / (2 * PUSH.ramp) * DT
    torque_limit = 2.0 * math.pi / (2 * TWIST.ramp) * DT
    assert np.linalg.norm(np.diff(h[:, :3], axis=0), axis=1).max() <= force_limit * (1 + 1e-9)
    assert jumps[:, 5].max() <= torque_limit * (1 + 1e-9)
    # ... and it does get there: a ramp of the right length, not a step.
    assert jumps[:, 2].max() > 0.9 * 12.0 * math.pi / (2 * PUSH.ramp) * DT


def test_ramp_is_smooth_at_both_ends():
    op = ScriptedOperator(make_scenario(PUSH))
    # C1: the first and last ramp steps are much smaller than the steepest one.
    first = op.wrench(PUSH.start + DT)[2].copy()
    mid = op.wrench(PUSH.start + PUSH.ramp / 2 + DT)[2] - op.wrench(PUSH.start + PUSH.ramp / 2)[2]
    last = op.wrench(PUSH.end - DT)[2]
    assert 0 < first < 0.05 * mid
    assert 0 < last < 0.05 * mid
    assert op.wrench(PUSH.start + PUSH.ramp / 2)[2] == pytest.approx(6.0)


def test_overlapping_events_add_up():
    small = Event(kind="push", vector=(1.0, 1.0, 1.0), start=1.5, duration=1.0, ramp=0.1)
    events = (PUSH, small, TWIST)
    op = ScriptedOperator(make_scenario(*events))
    np.testing.assert_allclose(op.wrench(1.8), [4.0, -3.0, 13.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(op.wrench(2.6), [3.0, -4.0, 12.0, 0.0, 0.0, 2.0])
    # At every time, ramps included: the sum of the single events' wrenches.
    alone = [ScriptedOperator(make_scenario(e)) for e in events]
    for t in np.arange(0.0, 6.0, 0.01):
        expected = sum(single.wrench(t).copy() for single in alone)
        np.testing.assert_allclose(op.wrench(t), expected, rtol=0, atol=1e-12)


def test_step_event_without_ramp():
    op = ScriptedOperator(make_scenario(Event("twist", (1.0, 0.0, 0.0), 1.0, 1.0, 0.0)))
    assert op.wrench(0.9999)[3] == 0.0
    assert op.wrench(1.0)[3] == 1.0
    assert op.wrench(1.9999)[3] == 1.0
    assert op.wrench(2.0)[3] == 0.0


def test_wrench_writes_into_buffers():
    op = ScriptedOperator(make_scenario(PUSH))
    out = np.full(6, np.nan)
    assert op.wrench_into(1.5, out) is out
    np.testing.assert_array_equal(out, [3.0, -4.0, 12.0, 0, 0, 0])
    assert op.wrench(1.5) is op.wrench(0.0)  # one buffer, reused


# --------------------------------------------------------------------------------------------------
# Holds
# --------------------------------------------------------------------------------------------------
def test_holds_are_the_flat_tops():
    op = ScriptedOperator(make_scenario(
        PUSH, Event(kind="twist", vector=(0.0, 1.0, 0.0), start=4.0, duration=2.0, ramp=0.5)))
    holds = op.holds()
    assert [(h.t_start, h.t_end) for h in holds] == [
        pytest.approx((1.3, 2.7)), pytest.approx((4.5, 5.5))]
    np.testing.assert_array_equal(holds[0].wrench, [3.0, -4.0, 12.0, 0, 0, 0])
    np.testing.assert_array_equal(holds[1].wrench, [0, 0, 0, 0.0, 1.0, 0.0])
    for h in holds:
        for t in np.linspace(h.t_start, h.t_end - 1e-9, 20):
            np.testing.assert_allclose(op.wrench(t), h.wrench)


def test_holds_split_where_events_overlap():
    op = ScriptedOperator(make_scenario(PUSH, TWIST))
    holds = op.holds()
    # The push is flat on [1.3, 2.7); the twist ramps on [2.0, 2.4) and is flat on [2.4, 4.6).
    assert [(h.t_start, h.t_end) for h in holds] == [
        pytest.approx((1.3, 2.0)), pytest.approx((2.4, 2.7)), pytest.approx((3.0, 4.6))]
    np.testing.assert_array_equal(holds[1].wrench, [3.0, -4.0, 12.0, 0.0, 0.0, 2.0])
    for h in holds:
        for t in np.linspace(h.t_start, h.t_end - 1e-9, 20):
            np.testing.assert_allclose(op.wrench(t), h.wrench)


def test_an_event_without_flat_top_has_no_hold():
    op = ScriptedOperator(make_scenario(Event("push", (1.0, 0.0, 0.0), 1.0, 1.0, 0.5)))
    assert op.holds() == []


# --------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("event", "expected"),
    [
        (event_dict(kind="pull"), ["events[0].kind", "unknown kind 'pull'", "push", "twist"]),
        ({k: v for k, v in event_dict().items() if k != "ramp"},
         ["events[0]", "missing field 'ramp'"]),
        (event_dict(vector=[1.0, 2.0]), ["events[0].vector", "3 finite numbers", "[1.0, 2.0]"]),
        (event_dict(vector=[1.0, float("nan"), 0.0]), ["events[0].vector", "3 finite numbers"]),
        (event_dict(vector=[1.0, "a", 0.0]), ["events[0].vector", "3 finite numbers"]),
        (event_dict(vector=[1.0, True, 0.0]), ["events[0].vector", "3 finite numbers"]),
        (event_dict(vector=5.0), ["events[0].vector", "3 finite numbers"]),
        (event_dict(duration=0.0), ["events[0].duration", "must be > 0"]),
        (event_dict(duration=-1.0), ["events[0].duration", "must be > 0"]),
        (event_dict(duration="long"), ["events[0].duration", "finite number", "'long'"]),
        (event_dict(start=-0.5), ["events[0].start", "must be >= 0"]),
        (event_dict(ramp=-0.1), ["events[0].ramp", "must be >= 0"]),
        (event_dict(ramp=1.5), ["events[0].ramp", "longer than half the duration"]),
        (event_dict(start=9.0),
         ["events[0]", "ends at 11.0 s", "past the scenario's duration 10.0"]),
        (event_dict(force=[1, 2, 3]), ["events[0].force", "unknown field 'force'"]),
        ("push", ["events[0]", "must be a mapping"]),
    ],
)
def test_invalid_event_is_rejected_with_a_message(event, expected):
    with pytest.raises(ValueError) as info:
        parse_scenario(scenario_dict(event), source="my.yaml")
    message = str(info.value)
    assert message.startswith("my.yaml: ")
    for part in expected:
        assert part in message


def test_error_names_the_event_index():
    with pytest.raises(ValueError, match=r"events\[2\]\.kind: unknown kind 'shove'"):
        parse_scenario(scenario_dict(event_dict(), event_dict(start=4.0), event_dict(kind="shove")))


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ({"speed": 3}, ["unknown key 'speed'", "allowed:", "events"]),
        ({"duration": 0.0}, ["duration: must be > 0"]),
        ({"duration": -5.0}, ["duration: must be > 0"]),
        ({"initial_configuration": [0.0] * 6}, ["initial_configuration", "7 finite numbers"]),
        ({"initial_configuration": [0.0] * 6 + [float("inf")]},
         ["initial_configuration", "7 finite numbers"]),
        ({"events": {"kind": "push"}}, ["events: must be a list"]),
        ({"name": ""}, ["name: must be a non-empty string"]),
        ({"surface": 0.3}, ["surface: must be null or a mapping"]),
        ({"surface": {"stiffness": 1e5}}, ["surface", "missing field 'height'"]),
        ({"surface": {"height": "low"}}, ["surface.height", "finite number"]),
    ],
)
def test_invalid_scenario_is_rejected_with_a_message(overrides, expected):
    with pytest.raises(ValueError) as info:
        parse_scenario(scenario_dict(**overrides), source="my.yaml")
    for part in expected:
        assert part in str(info.value)


def test_missing_top_level_key():
    raw = scenario_dict()
    del raw["duration"]
    with pytest.raises(ValueError, match="missing key 'duration'"):
        parse_scenario(raw)
    with pytest.raises(ValueError, match="must be a mapping"):
        parse_scenario([1, 2, 3])


def test_valid_dict_is_parsed():
    scenario = parse_scenario(scenario_dict(
        event_dict(kind="twist", vector=[1, 0, 0], start=0, duration=1, ramp=0),
        surface={"height": 0.3, "stiffness": 1e5}, description="d"))
    assert scenario.events[0] == Event("twist", (1.0, 0.0, 0.0), 0.0, 1.0, 0.0)
    assert scenario.surface == {"height": 0.3, "stiffness": 1e5}
    assert scenario.initial_configuration == pytest.approx(tuple(Q_READY))
    assert scenario.source == "<string>"


SCENARIO_TEXT = """
    name: t
    duration: 10.0
    events:
      - kind: push
        vector: [0.0, 0.0, -20.0]
        start: 1.0
        duration: 2.0
        ramp: 0.3
      - kind: twist
        vector: [0.0, 0.0, 2.0]
        start: 4.0
        duration: 2.0
        ramp: 0.3
"""


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("vector: [0.0, 0.0, 2.0]", "vector: [0.0, 2.0]",
         ":10: events[1].vector: must be a list of 3"),
        ("kind: twist", "kind: spin", ":9: events[1].kind: unknown kind 'spin'"),
        ("ramp: 0.3", "ramp: 1.5", ":8: events[0].ramp: 1.5 s is longer than half the duration"),
        ("start: 4.0", "start: 9.0", ":12: events[1].duration: event ends at 11.0 s"),
        ("duration: 10.0\n", "duration: 10.0\nspeed: 1\n", ":3: speed: unknown key 'speed'"),
        ("  - kind: twist\n", "  - kind: twist\n    colour: red\n",
         ":10: events[1].colour: unknown field 'colour'"),
        ("  - kind: twist\n", "  - kind: twist\n    ramp: 0.1\n",
         ":14: events[1].ramp: duplicate key 'ramp'"),
    ],
)
def test_file_errors_give_file_and_line(tmp_path, old, new, expected):
    text = textwrap.dedent(SCENARIO_TEXT).lstrip("\n")
    assert old in text
    path = write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(ValueError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(str(path))
    assert expected in message


def test_missing_event_field_gives_the_event_line(tmp_path):
    text = textwrap.dedent(SCENARIO_TEXT).lstrip("\n").replace("    start: 4.0\n", "")
    assert "start: 4.0" not in text
    with pytest.raises(ValueError, match=r":9: events\[1\]: missing field 'start'"):
        load_scenario(write(tmp_path, text))


def test_file_that_is_not_yaml(tmp_path):
    path = write(tmp_path, """
        name: t
        duration: 10.0
        events: [
          {kind: push, vector: [0, 0, 1], start: 1, duration: 2, ramp: 0.3
    """)
    with pytest.raises(ValueError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}:")
    assert "not valid YAML" in message
    assert "expected ',' or '}'" in message  # yaml's own words


def test_file_with_tab_indentation_gives_yaml_line(tmp_path):
    path = write(tmp_path, "name: t\nduration: 10.0\nevents:\n\t- kind: push\n")
    with pytest.raises(ValueError, match=r":4: not valid YAML"):
        load_scenario(path)


def test_valid_file_loads(tmp_path):
    path = write(tmp_path, SCENARIO_TEXT)
    scenario = load_scenario(path)
    assert [e.kind for e in scenario.events] == ["push", "twist"]
    assert scenario.source == str(path)
    assert load_scenario(str(path)) == scenario


def test_missing_file_names_it(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_scenario(missing)
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_scenario(str(missing))


def test_unknown_scenario_name_lists_the_available_ones():
    with pytest.raises(ValueError) as info:
        load_scenario("no_such_scenario")
    message = str(info.value)
    assert "unknown scenario 'no_such_scenario'" in message
    assert "paper" in message and "push_hold" in message


# --------------------------------------------------------------------------------------------------
# Config folder and the shipped scenarios
# --------------------------------------------------------------------------------------------------
def test_config_dir_is_the_checkouts_by_default(monkeypatch):
    monkeypatch.delenv(CONFIG_ENV, raising=False)
    assert (config_dir() / "scenarios" / "paper.yaml").is_file()
    assert scenario_path("paper") == config_dir() / "scenarios" / "paper.yaml"


def test_config_dir_from_environment(tmp_path, monkeypatch):
    (tmp_path / "scenarios").mkdir()
    write(tmp_path / "scenarios", SCENARIO_TEXT.replace("name: t", "name: mine"), "mine.yaml")
    monkeypatch.setenv(CONFIG_ENV, str(tmp_path))
    assert config_dir() == tmp_path
    assert load_scenario("mine").name == "mine"
    with pytest.raises(ValueError, match=r"available: mine\b"):
        load_scenario("paper")
    monkeypatch.setenv(CONFIG_ENV, str(tmp_path / "absent"))
    with pytest.raises(FileNotFoundError, match=CONFIG_ENV):
        config_dir()


def _axis_events(scenario: Scenario, kind: str) -> set[tuple[int, int]]:
    """(axis, sign) of each event of a kind along a single base axis."""
    found = set()
    for e in scenario.events:
        v = np.asarray(e.vector)
        if e.kind == kind and np.count_nonzero(v) == 1:
            axis = int(np.flatnonzero(v)[0])
            found.add((axis, int(np.sign(v[axis]))))
    return found


def test_paper_scenario():
    scenario = load_scenario("paper")
    assert scenario.name == "paper"
    assert scenario.duration == pytest.approx(50.0, abs=5.0)
    assert scenario.initial_configuration == pytest.approx(tuple(Q_READY))
    assert scenario.surface is None
    assert scenario.events[0].start == pytest.approx(1.0)
    both_signs = {(axis, sign) for axis in range(3) for sign in (-1, 1)}
    assert _axis_events(scenario, "push") == both_signs
    assert {axis for axis, _ in _axis_events(scenario, "twist")} == {0, 1, 2}
    for e in scenario.events:
        magnitude = np.linalg.norm(e.vector)
        if e.kind == "push":
            assert 10.0 <= magnitude <= 30.0
            assert magnitude / 2000.0 <= 0.015 + 1e-12  # [m] deflection of a 2000 N/m spring
        else:
            assert 1.0 <= magnitude <= 3.0
    # Events do not overlap: each flat top is one event's wrench, with rest between events.
    ends = [e.end for e in scenario.events]
    starts = [e.start for e in scenario.events]
    assert all(b > a for a, b in zip(ends[:-1], starts[1:], strict=True))
    assert scenario.events[-1].end < scenario.duration


def test_paper_scenario_long_holds():
    op = ScriptedOperator(load_scenario("paper"))
    holds = op.holds()
    assert len(holds) == len(op.scenario.events)
    long_push = [h for h in holds if h.t_end - h.t_start >= 6.9 and np.any(h.wrench[:3])]
    long_twist = [h for h in holds if h.t_end - h.t_start >= 4.4 and np.any(h.wrench[3:])]
    assert len(long_push) == 1 and len(long_twist) == 1
    assert long_push[0].t_end - long_push[0].t_start == pytest.approx(7.0)
    assert np.linalg.norm(long_push[0].wrench[:3]) == pytest.approx(20.0)
    assert long_twist[0].t_end - long_twist[0].t_start == pytest.approx(4.5)
    assert np.linalg.norm(long_twist[0].wrench[3:]) == pytest.approx(2.0)
    assert long_twist[0].t_start > long_push[0].t_end
    # Rest after the last hold.
    np.testing.assert_array_equal(op.wrench(op.duration - 1e-6), np.zeros(6))


def test_push_hold_scenario():
    op = ScriptedOperator(load_scenario("push_hold"))
    assert op.duration == pytest.approx(6.0)
    (hold,) = op.holds()
    assert hold.t_end - hold.t_start == pytest.approx(3.0)
    assert np.linalg.norm(hold.wrench[:3]) == pytest.approx(20.0)
    np.testing.assert_array_equal(hold.wrench[3:], np.zeros(3))


# --------------------------------------------------------------------------------------------------
# Bounds on the simulated person's wrench (plant parameters max_applied_force, max_applied_torque)
# --------------------------------------------------------------------------------------------------
BOUNDED_TEXT = """
name: bounded
duration: 6.0
events:
  - kind: push
    vector: [180.0, 240.0, 0.0]
    start: 0.5
    duration: 2.0
    ramp: 0.3
  - kind: twist
    vector: [0.0, 18.0, 24.0]
    start: 3.0
    duration: 2.0
    ramp: 0.3
"""


def test_wrench_at_the_bounds_is_accepted(tmp_path):
    """Negative control of the refusals below: 300 N and 30 Nm (the defaults) exactly."""
    op = ScriptedOperator(load_scenario(write(tmp_path, BOUNDED_TEXT)))
    assert np.linalg.norm(op.wrench(1.5)[:3]) == 300.0
    assert np.linalg.norm(op.wrench(4.0)[3:]) == 30.0


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("[180.0, 240.0, 0.0]", "[180.0, 240.0, 1.0]",
     ":5: events[0].vector: force 300 N is above max_applied_force 300 N"),
    ("[0.0, 18.0, 24.0]", "[0.0, 18.0, 24.5]",
     ":10: events[1].vector: torque 30.4 Nm is above max_applied_torque 30 Nm"),
    ("[180.0, 240.0, 0.0]", "[2.8e-313, 5.0e+228, 0.0]",
     ":5: events[0].vector: force 5e+228 N is above max_applied_force 300 N"),
])
def test_wrench_beyond_a_bound_is_refused_naming_file_line_and_field(tmp_path, old, new,
                                                                     expected):
    path = write(tmp_path, textwrap.dedent(BOUNDED_TEXT).replace(old, new))
    scenario = load_scenario(path)  # a valid file: the operator, who applies it, bounds it
    with pytest.raises(ValueError) as info:
        ScriptedOperator(scenario)
    assert str(info.value).startswith(f"{path}{expected}"), info.value


def test_overlapping_pushes_are_bounded_together(tmp_path):
    """200 N and 150 N pushes, each within the bound: where their flat tops overlap the force
    is 350 N, refused naming the later event; apart (or with the bound raised) they pass."""
    text = textwrap.dedent("""
        name: overlap
        duration: 7.0
        events:
          - {kind: push, vector: [0.0, 0.0, -200.0], start: 0.5, duration: 3.0, ramp: 0.3}
          - {kind: push, vector: [0.0, 0.0, -150.0], start: 2.0, duration: 3.0, ramp: 0.3}
    """)
    scenario = load_scenario(write(tmp_path, text))
    with pytest.raises(ValueError) as info:
        ScriptedOperator(scenario)
    message = str(info.value)
    assert ":5: events[1].vector: with events[0] (overlapping events add up) the force " \
           "reaches" in message, message
    assert "above max_applied_force 300 N" in message
    assert ScriptedOperator(scenario, max_force=350.0).wrench(2.5)[2] == -350.0
    # The second ramps in while the first ramps out (complementary raised cosines): <= 200 N.
    apart = load_scenario(write(tmp_path, text.replace("start: 2.0", "start: 3.2"), "b.yaml"))
    assert np.abs(ScriptedOperator(apart).wrench_series(np.arange(0.0, 7.0, DT))).max() <= 200.0
