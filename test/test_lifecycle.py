"""The controller as a lifecycle node, driven through the services `ros2 lifecycle` calls
(/impedance_controller/get_state and change_state, lifecycle_msgs): unconfigured with
``autostart`` false, configured (subscribed, commanding nothing), activated with the arm away
from the ready pose (the first command holds it: no torque step, no TCP motion), deactivated
(it commands no more), activated again."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.node import Node
from rosgraph_utils import Probe, spin_until

from sensorless_impedance.core.controller_pipeline import ControllerPipeline, SafetyOptions
from sensorless_impedance.core.conventions import DT, Q_READY, TAU_RATE_MAX, Topics
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.robot_model import RobotModel
from sensorless_impedance.core.stability import LoopGains
from sensorless_impedance.nodes.ekf_observer import ObserverNode
from sensorless_impedance.nodes.impedance_controller import ImpedanceControllerNode
from sensorless_impedance.nodes.panda_sim import PandaSim

CONTROLLER = "/impedance_controller"
#: A configuration away from the ready pose [rad] (every joint moved, 0.2-0.45 rad).
Q_AWAY = (np.array(Q_READY) + np.array([0.4, 0.3, -0.3, 0.35, 0.3, -0.3, 0.45])).tolist()
#: First 0.5 s after activation [samples].
WINDOW = 500
#: The largest change of the command from one sample to the next (and of the first command
#: from the torque that holds the arm still, g(q) + the friction of the measured velocity):
#: Franka's torque-rate limit over one sample (libfranka refuses faster commands), 1 Nm.
MAX_STEP = TAU_RATE_MAX * DT
#: Largest TCP motion in the window [m].
MAX_MOTION = 1e-3


class LifecycleClient(Node):
    """What `ros2 lifecycle get` / `set` call."""

    def __init__(self, context, executor, node: str = CONTROLLER):
        super().__init__("lifecycle_client", context=context)
        self.executor_ = executor
        self.get = self.create_client(GetState, f"{node}/get_state")
        self.change = self.create_client(ChangeState, f"{node}/change_state")

    def _call(self, client, request):
        assert spin_until(self.executor_, client.service_is_ready, timeout_s=20.0)
        future = client.call_async(request)
        assert spin_until(self.executor_, future.done, timeout_s=20.0)
        return future.result()

    def state(self) -> str:
        return self._call(self.get, GetState.Request()).current_state.label

    def set(self, transition_id: int) -> bool:
        return self._call(self.change, ChangeState.Request(
            transition=Transition(id=transition_id))).success


@pytest.fixture
def away_scenario(tmp_path):
    """A scenario without pushes that starts at Q_AWAY."""
    path = tmp_path / "away.yaml"
    path.write_text(yaml.safe_dump({"name": "away", "description": "still, away from ready",
                                    "duration": 30.0, "surface": None,
                                    "initial_configuration": Q_AWAY, "events": []}))
    return str(path)


def _params(**values):
    from rclpy.parameter import Parameter
    return [Parameter(k, value=v) for k, v in values.items()]


def _holding_torque(model: RobotModel, q, qd) -> np.ndarray:
    return model.gravity(q) + model.friction(qd)


def test_lifecycle_services_configure_activate_deactivate(ros_context, executor, nodes,
                                                         away_scenario):
    sim = PandaSim(context=ros_context, parameter_overrides=_params(scenario=away_scenario))
    controller = ImpedanceControllerNode(context=ros_context, parameter_overrides=_params(
        autostart=False, use_sim_time=True))
    ekf = ObserverNode("ekf_observer", context=ros_context,
                       parameter_overrides=_params(use_sim_time=True))
    probe = Probe(ros_context)
    client = LifecycleClient(ros_context, executor)
    nodes.add(sim, controller, ekf, probe, client)

    assert client.state() == "unconfigured"
    assert controller.pipeline is None and not probe.commands

    assert client.set(Transition.TRANSITION_CONFIGURE)
    assert client.state() == "inactive"
    # Configured: subscribed and publishing its command topic, so the plant starts and sends
    # its first joint state; nothing is commanded, so the lockstep plant waits at sample 0.
    assert spin_until(executor, lambda: len(probe.js) >= 1, timeout_s=30.0)
    spin_until(executor, lambda: False, timeout_s=0.5)
    assert not probe.commands and sim.loop.k == 0

    q0 = probe.js[0][1]
    np.testing.assert_allclose(q0, Q_AWAY, atol=1e-3)
    assert client.set(Transition.TRANSITION_ACTIVATE)
    assert client.state() == "active"
    assert spin_until(executor, lambda: len(probe.commands) >= WINDOW
                      and len(probe.pose) >= WINDOW, timeout_s=120.0), \
        f"{len(probe.commands)} commands"

    tau = np.array(probe.commands[:WINDOW])
    model = controller.model
    hold = _holding_torque(model, q0, probe.js[0][2])
    first_step = np.abs(tau[0] - hold).max()
    steps = np.abs(np.diff(tau, axis=0)).max()
    assert first_step <= MAX_STEP, f"first command {first_step:.3g} Nm from holding the arm"
    assert steps <= MAX_STEP, f"a command step of {steps:.3g} Nm in the first 0.5 s"
    p = np.array([pos for _, pos in probe.pose[:WINDOW]])
    motion = np.linalg.norm(p - p[0], axis=1).max()
    assert motion <= MAX_MOTION, f"TCP moved {motion * 1e3:.3g} mm in the first 0.5 s"
    # The EKF started from the controller's first reference: its int q and the controller's
    # integrators agree, so it sees no external torque where there is none.
    est = np.array([t for _, t in probe.est_tau["ekf_observer"][-100:]])
    assert np.abs(est).max() < 2.0, f"EKF tau_ext {np.abs(est).max():.3g} Nm at rest"

    # Negative control: a controller whose equilibrium stayed at the ready pose (not taken
    # from the measured state) commands a step far above the bound at this configuration.
    cfg = make_config("controller")
    stale = ControllerPipeline(RobotModel(armature=cfg.armature), cfg, SafetyOptions.defaults(),
                               LoopGains(controller=cfg), DT)
    stale.reset(np.array(Q_READY))
    wrong = stale.step(0, q0, np.zeros(7))
    assert np.abs(wrong - hold).max() > 10 * MAX_STEP

    assert client.set(Transition.TRANSITION_DEACTIVATE)
    assert client.state() == "inactive"
    n = len(probe.commands)
    spin_until(executor, lambda: False, timeout_s=0.5)
    assert len(probe.commands) == n, "commands after deactivation"
    k = sim.loop.k  # lockstep: the plant waits for the command that no longer comes
    assert spin_until(executor, lambda: len(probe.js) == k + 1, timeout_s=5.0)

    # Active again: from the measured state, as the first time.
    assert client.set(Transition.TRANSITION_ACTIVATE)
    assert spin_until(executor, lambda: len(probe.commands) >= n + WINDOW, timeout_s=120.0)
    tau = np.array(probe.commands[n:n + WINDOW])
    q1, qd1 = probe.js[k][1], probe.js[k][2]
    assert np.abs(tau[0] - _holding_torque(model, q1, qd1)).max() <= MAX_STEP
    p = np.array([pos for _, pos in probe.pose[n:n + WINDOW]])
    assert np.linalg.norm(p - p[0], axis=1).max() <= MAX_MOTION


def test_autostart_false_refuses_an_equilibrium_while_inactive(ros_context, executor, nodes):
    """While not active the controller takes no equilibrium request (activation starts at the
    measured pose); the refusal is counted with its reason."""
    controller = ImpedanceControllerNode(context=ros_context,
                                         parameter_overrides=_params(autostart=False))
    client = LifecycleClient(ros_context, executor)
    nodes.add(controller, client)
    assert client.set(Transition.TRANSITION_CONFIGURE)
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.pose.orientation.w = 1.0
    controller._on_equilibrium(msg)
    assert controller.pipeline.faults["equilibrium_refused"] == 1
    assert "not active" in controller.pipeline.faults.last_reason
    assert client.count_publishers(Topics.EFFORT_COMMAND) == 1
    # cleanup destroys what configure created (and configure may build it again)
    assert client.set(Transition.TRANSITION_CLEANUP)
    assert client.state() == "unconfigured"
    assert spin_until(executor, lambda: client.count_publishers(Topics.EFFORT_COMMAND) == 0,
                      timeout_s=10.0)
    assert client.set(Transition.TRANSITION_CONFIGURE)
    assert spin_until(executor, lambda: client.count_publishers(Topics.EFFORT_COMMAND) == 1,
                      timeout_s=10.0)


def test_autostart_configure_refusal_names_the_reason(ros_context, monkeypatch):
    """With autostart, a refused configure fails the construction with its reason, as a plain
    node's did (``main()`` exits with 2); without autostart the node stays unconfigured and
    says why."""
    def refuse(self):
        raise ValueError("calibration file /nonexistent.yaml not found")

    monkeypatch.setattr(ImpedanceControllerNode, "configure_node", refuse)
    with pytest.raises(ValueError, match="configure refused: calibration file"):
        ImpedanceControllerNode(context=ros_context)
    node = ImpedanceControllerNode(context=ros_context,
                                   parameter_overrides=_params(autostart=False))
    try:
        from rclpy.lifecycle import TransitionCallbackReturn

        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node.state_label == "unconfigured" and "calibration file" in node.refusal
    finally:
        node.destroy_node()
