"""Managed (lifecycle) nodes: the states and transitions of ``ros2 lifecycle``, and the stop
of a node that commands the robot.

A :class:`ManagedNode` is an rclpy ``LifecycleNode`` (services ``~/change_state``,
``~/get_state``, ``~/get_available_states``, ``~/get_available_transitions`` and the
``~/transition_event`` topic, which ``ros2 lifecycle`` uses). Its parameters are declared when
the node is built (``ros2 param`` works in every state); a subclass does its set-up in
:meth:`ManagedNode.configure_node` and is told of activation and deactivation:

- ``configure``: :meth:`~ManagedNode.configure_node` (model, gains, publishers, subscriptions,
  timers). What it creates is remembered and destroyed again by ``cleanup``. A refusal
  (``ValueError``) is logged with its reason and leaves the node unconfigured.
- ``activate``: :meth:`~ManagedNode.activate_node`, then :attr:`~ManagedNode.active` is true,
  then :meth:`~ManagedNode.activated`.
- ``deactivate`` (and ``shutdown`` from active, and :meth:`~ManagedNode.stop`, what ``main()``
  calls at SIGINT or SIGTERM): :attr:`~ManagedNode.active` false first, then
  :meth:`~ManagedNode.deactivate_node`; the node logs what it stopped (for the controller: it
  commands no more, the driver's hold or brake takes over).

With the parameter ``autostart`` true the node configures and activates itself once built
(:meth:`ManagedNode.autostart`), as a plain node did; false leaves it unconfigured for an
operator (``ros2 lifecycle set NODE configure``, then ``activate``).
"""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from .qos_events import WithoutQosEventHandlers


class ManagedNode(WithoutQosEventHandlers, LifecycleNode):
    """Base of this package's lifecycle-managed nodes (see the module docstring).

    Attributes:
        active: whether the node is in the active state (a commanding node commands only
            then).
        configured: whether :meth:`configure_node` has run (inactive or active).
    """

    #: Logged at deactivation, after "deactivated: " (what the node no longer does).
    deactivated_text = "stopped"

    def __init__(self, node_name: str, **kwargs):
        super().__init__(node_name, **kwargs)
        self.active = False
        self.configured = False
        #: Why the last transition was refused ('' if none was).
        self.refusal = ""
        self._entities: tuple[list, list, list] = ([], [], [])

    # --- what a subclass provides -----------------------------------------------------------
    def configure_node(self) -> None:
        """Build what the node needs to run (raise ValueError to refuse, with the reason)."""

    def activate_node(self) -> None:
        """Called before the node becomes active (raise ValueError to refuse)."""

    def activated(self) -> None:
        """Called once the node is active."""

    def deactivate_node(self) -> None:
        """Called once the node is no longer active."""

    # --- the lifecycle ----------------------------------------------------------------------
    @property
    def state_label(self) -> str:
        """The current lifecycle state: 'unconfigured', 'inactive', 'active', 'finalized'."""
        return self._state_machine.current_state[1]

    def autostart(self) -> bool:
        """Configure and activate now if the ``autostart`` parameter is true; whether the node
        is active afterwards.

        Raises:
            ValueError: with autostart, a transition was refused (its reason), as a plain
                node's constructor refuses its configuration (``main()`` exits with 2).
        """
        if not self.get_parameter("autostart").value:
            self.get_logger().info(
                f"unconfigured (autostart false): waiting for `ros2 lifecycle set "
                f"{self.get_fully_qualified_name()} configure`, then `activate`")
            return False
        for transition in (self.trigger_configure, self.trigger_activate):
            if transition() != TransitionCallbackReturn.SUCCESS:
                raise ValueError(f"{self.get_fully_qualified_name()}: {self.refusal}")
        return True

    def stop(self) -> None:
        """Leave the active state (the node's last act on SIGINT or SIGTERM), if in it."""
        if self.active:
            self.trigger_deactivate()

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        before = self._snapshot()
        try:
            self.configure_node()
        except (ValueError, FileNotFoundError) as e:
            self.refusal = f"configure refused: {e}"
            self.get_logger().error(self.refusal)
            self._destroy(self._created_since(before))
            return TransitionCallbackReturn.FAILURE
        except Exception as e:  # a bug: rclpy would turn it into ERROR without a word
            self.refusal = f"configure failed: {e!r}"
            self.get_logger().error(self.refusal)
            self._destroy(self._created_since(before))
            return TransitionCallbackReturn.ERROR
        self._entities = self._created_since(before)
        self.configured = True
        self.get_logger().info("configured")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.activate_node()
        except ValueError as e:
            self.refusal = f"activate refused: {e}"
            self.get_logger().error(self.refusal)
            return TransitionCallbackReturn.FAILURE
        result = super().on_activate(state)  # the managed entities (lifecycle publishers)
        self.active = result == TransitionCallbackReturn.SUCCESS
        if self.active:
            self.activated()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False  # first: nothing is published from here on
        self.deactivate_node()
        self.get_logger().info(f"deactivated: {self.deactivated_text}")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._destroy(self._entities)
        self.configured = False
        self.get_logger().info("cleaned up: unconfigured")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.active:
            self.active = False
            self.deactivate_node()
            self.get_logger().info(f"shut down: {self.deactivated_text}")
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.get_logger().error(f"error in a transition from {state.label}: unconfigured")
        self._destroy(self._entities)
        self.configured = False
        return TransitionCallbackReturn.SUCCESS

    # --- what configure created ---------------------------------------------------------------
    def _snapshot(self) -> tuple[list, list, list]:
        return list(self.publishers), list(self.subscriptions), list(self.timers)

    def _created_since(self, before: tuple[list, list, list]) -> tuple[list, list, list]:
        return tuple([e for e in now if e not in old]
                     for now, old in zip(self._snapshot(), before, strict=True))

    def _destroy(self, entities: tuple[list, list, list]) -> None:
        """Destroy publishers, subscriptions and timers (what configure created)."""
        pubs, subs, timers = entities
        for timer in timers:
            self.destroy_timer(timer)
        for sub in subs:
            self.destroy_subscription(sub)
        for pub in pubs:
            self.destroy_publisher(pub)
        self._entities = ([], [], [])
