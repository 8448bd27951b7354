"""The Fast DDS profiles of config/ (``FASTRTPS_DEFAULT_PROFILES_FILE``) load without a parser
error and leave a graph that communicates: a talker and a listener, each a process started with
the profile, exchange messages. Fast DDS falls back to its defaults on a profile it cannot parse
and only logs ``XMLPARSER Error``, so a broken profile would pass silently; a broken copy of a
profile shows that the check sees it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sensorless_impedance.core.resources import config_dir

PROFILES = sorted(p.name for p in config_dir().glob("fastdds_*.xml"))

_LISTENER = """
import sys, time, rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("profile_listener")
got = []
node.create_subscription(String, "/profile_check", got.append, 10)
deadline = time.monotonic() + 60.0
while not got and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
print("received" if got else "nothing received")
"""
_TALKER = """
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("profile_talker")
pub = node.create_publisher(String, "/profile_check", 10)
node.create_timer(0.05, lambda: pub.publish(String(data="hello")))
rclpy.spin(node)
"""


def _exchange(profile: Path) -> str:
    """Both processes' output (Fast DDS logs to stdout) with ``profile`` in both
    environments."""
    env = {**os.environ, "FASTRTPS_DEFAULT_PROFILES_FILE": str(profile)}
    talker = subprocess.Popen([sys.executable, "-c", _TALKER], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        listener = subprocess.run([sys.executable, "-c", _LISTENER], env=env, text=True,
                                  capture_output=True, timeout=120)
    finally:
        talker.kill()
        talker_out, _ = talker.communicate()
    return listener.stdout + listener.stderr + talker_out


@pytest.mark.parametrize("name", PROFILES)
def test_profile_loads_and_the_graph_communicates(name, ros_domain):
    out = _exchange(config_dir() / name)
    assert "XMLPARSER" not in out and "Error" not in out, out
    assert "received" in out.split(), out


def test_a_broken_profile_is_seen(ros_domain, tmp_path):
    broken = tmp_path / "broken.xml"
    text = (config_dir() / "fastdds_discovery.xml").read_text()
    assert "<sec>0</sec>" in text
    broken.write_text(text.replace("<sec>0</sec>", "<sec>zero</sec>"))
    assert "XMLPARSER" in _exchange(broken)



def test_the_executables_default_to_the_discovery_profile_unless_fast_dds_is_configured(
        monkeypatch, tmp_path):
    from sensorless_impedance.nodes import launcher

    env = launcher.DDS_PROFILE_ENV
    monkeypatch.chdir(tmp_path)
    for var in (env, launcher.DEFAULT_PROFILE_ENV, "RMW_IMPLEMENTATION"):
        monkeypatch.delenv(var, raising=False)
    assert launcher.default_dds_profile() == str(config_dir() / "fastdds_discovery.xml")
    assert os.environ[env] == str(config_dir() / "fastdds_discovery.xml")

    mine = tmp_path / "mine.xml"
    monkeypatch.setenv(env, str(mine))  # the user's profile stays
    assert launcher.default_dds_profile() == str(mine) and os.environ[env] == str(mine)

    monkeypatch.delenv(env)
    monkeypatch.setenv(launcher.DEFAULT_PROFILE_ENV, "none")  # opted out
    assert launcher.default_dds_profile() is None and env not in os.environ

    monkeypatch.delenv(launcher.DEFAULT_PROFILE_ENV)
    monkeypatch.setenv("RMW_IMPLEMENTATION", "rmw_cyclonedds_cpp")  # not Fast DDS
    assert launcher.default_dds_profile() is None and env not in os.environ

    monkeypatch.delenv("RMW_IMPLEMENTATION")
    (tmp_path / "DEFAULT_FASTRTPS_PROFILES.xml").write_text("<profiles/>")  # Fast DDS loads it
    assert launcher.default_dds_profile() is None and env not in os.environ
