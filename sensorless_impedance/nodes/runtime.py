"""What every node's ``main()`` shares: command-line help, the executor, the Jazzy spin idiom,
the stop on SIGINT and SIGTERM.

A stop (:func:`run`): rclpy's own signal handlers are not installed (they shut the context down
at once, while callbacks still run and publish on it); SIGINT and SIGTERM set a flag instead,
the spin loop sees it within its bounded wait, and then, with no callback running: each managed
node leaves its active state (:meth:`.lifecycle.ManagedNode.stop`: the controller commands no
more, the driver's hold or brake takes over), the nodes are destroyed in the reverse order of
their creation (the recorder closes its bag), and only then is the context shut down. The
process exits with 0 and logs no error; a stop still running after 20 s (a middleware call
that does not return) writes every thread's stack to stderr and exits with 1. A signal while
the nodes are still being built stops the start once its current step is done (a second
signal: at once; :class:`.launcher.StopRequest`). The executables
start through :mod:`.launcher`, which installs the stop handlers and initialises rclpy before
the node's imports; :func:`run` takes both over.

The executor is rclpy's experimental ``EventsExecutor`` (it dispatches events in C++ and runs
the 1 kHz loop several times faster than the ``SingleThreadedExecutor``; the graph benchmark
measures it, docs/performance.md); ``SENSORLESS_IMPEDANCE_EXECUTOR=single`` selects the
``SingleThreadedExecutor`` instead, which is also the fallback where the EventsExecutor is missing.
The ``MultiThreadedExecutor`` is not used (reports of hangs and CPU burn at high rates).

``$SENSORLESS_IMPEDANCE_REALTIME`` (comma-separated; unset: none) tunes a process for the 1 kHz
loop once its nodes are built: ``gc`` (``gc.collect(); gc.freeze(); gc.disable()``: no collector
pauses in the loop; the nodes allocate no reference cycles in their callbacks), ``fifo`` or
``fifo:PRIORITY`` (SCHED_FIFO, default priority 10), ``cpu:N`` (pin to CPU N). What the OS refuses
is reported on stderr and skipped (clean fallback to the default scheduler).
"""

from __future__ import annotations

import argparse
import faulthandler
import math
import os
import signal
import sys
import textwrap
import time
from collections.abc import Callable, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from sensorless_impedance.core.config_file import section_specs

from . import launcher
from .launcher import REALTIME_ENV, StopRequest, apply_realtime_options, stop_if_requested
from .qos_events import IncompatibleQosWatch

__all__ = ["REALTIME_ENV", "StopRequest", "apply_realtime_options", "make_executor", "run",
           "stop_nodes"]

EXECUTOR_ENV = "SENSORLESS_IMPEDANCE_EXECUTOR"
_SPIN_TIMEOUT_S = 0.1  # longest wait of one spin call [s]
_DRAIN_S = 0.5  # wall time spent delivering the last messages after a run is finished [s]
_STOP_WATCHDOG_S = 20.0  # longest stop before the process dumps its stacks and exits 1 [s]


def make_executor(context=None):
    """The EventsExecutor if available and not disabled by ``$SENSORLESS_IMPEDANCE_EXECUTOR``."""
    if os.environ.get(EXECUTOR_ENV, "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


class Throttle:
    """True at most once per ``period_s`` of the steady clock: guards a log call in a 1 kHz
    callback. (An rclpy logger call with ``throttle_duration_sec`` inspects the caller's frame even
    when it prints nothing; this check is one clock read.)"""

    def __init__(self, period_s: float = 1.0):
        self.period_s = period_s
        self._next = -math.inf

    def __call__(self) -> bool:
        now = time.monotonic()
        if now < self._next:
            return False
        self._next = now + self.period_s
        return True


def parameters_help(node: str) -> str:
    """The parameters of a node's section of config/panda.yaml, for ``--help``."""
    lines = [f"parameters of {node} (defaults; see config/panda.yaml):"]
    for spec in section_specs(node):
        default = list(spec.default) if isinstance(spec.default, tuple) else spec.default
        ro = ", read-only" if spec.read_only else ""
        lines.append(f"  {spec.name} = {default!r}{ro}")
        lines.append(textwrap.indent(textwrap.fill(spec.description, 90), "      "))
    return "\n".join(lines)


def parse_args(prog: str, description: str, argv: Sequence[str] | None,
               help_nodes: Sequence[str] = (),
               add_arguments: Callable[[argparse.ArgumentParser], None] | None = None
               ) -> argparse.Namespace:
    """Parse the non-ROS arguments (``--help`` lists the nodes' parameters)."""
    argv = list(sys.argv if argv is None else argv)
    epilog = "ROS arguments follow --ros-args, e.g. --ros-args --params-file config/panda.yaml " \
             "-p NAME:=VALUE -r __node:=NEW_NAME\n\n" + "\n\n".join(parameters_help(n)
                                                                  for n in help_nodes)
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    if add_arguments is not None:
        add_arguments(parser)
    try:
        non_ros = remove_ros_args(argv)
    except _rclpy.RCLInvalidROSArgsError as e:  # e.g. a params file that does not parse
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return parser.parse_args(non_ros[1:])


def stop_nodes(nodes: Sequence[Node], executor=None) -> None:
    """The ordered stop: every node that can leave an active state does (the controller stops
    commanding first), then the nodes are taken off the executor and destroyed in reverse
    order, then the executor is shut down. Call it with no callback running."""
    for node in nodes:
        stop = getattr(node, "stop", None)
        if stop is not None:
            stop()
    for node in reversed(nodes):
        if executor is not None:
            executor.remove_node(node)
        node.destroy_node()
    if executor is not None:
        executor.shutdown()


def _compile_notice() -> str | None:
    """What a start that will compile kernels logs; None with the ahead-of-time kernels (no
    numba imported) or with every kernel in the JIT cache."""
    from sensorless_impedance.core import kernels

    if kernels.AOT is not None:
        return None
    from sensorless_impedance.core import kernel_cache

    return kernel_cache.compile_notice()


def run(make_nodes: Callable[[], list[Node]], argv: Sequence[str] | None = None) -> int:
    """``rclpy.init`` (without rclpy's signal handlers), build the nodes, spin them on one
    executor until SIGINT or SIGTERM or until a node's ``finished`` future is done, then
    :func:`stop_nodes` and ``rclpy.try_shutdown()``.

    Returns the process exit code: 0, or 2 when a node refuses its configuration.
    """
    stop, launcher.EARLY = launcher.EARLY, None  # an entry point's early start, if any
    if stop is None:
        apply_realtime_options(only=("fifo", "cpu"))  # inherited by the middleware's threads
        stop = StopRequest()
        stop.install()
    nodes: list[Node] = []
    executor = None
    try:
        if not rclpy.ok():  # (an entry point's early start has done it)
            rclpy.init(args=list(sys.argv if argv is None else argv),
                       signal_handler_options=SignalHandlerOptions.NO)
        notice = _compile_notice()
        if notice is not None:
            rclpy.logging.get_logger("sensorless_impedance").warning(notice)
        stop_if_requested(stop)
        nodes = make_nodes()
        for node in nodes:  # the warnings of rclpy's QoS event handlers, which they lack
            IncompatibleQosWatch(node)
        stop_if_requested(stop)
        apply_realtime_options(only=("gc",))
        executor = make_executor()
        for node in nodes:
            executor.add_node(node)
        stop.armed = True
        finished = [f for f in (getattr(n, "finished", None) for n in nodes) if f is not None]
        for f in finished:
            f.add_done_callback(stop.finish)
        # spin_until_future_complete with a bounded wait, in a loop: the executor dispatches
        # events in C++ without returning to Python between them (less per event than a spin_once
        # loop); it returns once a signal or a node's ``finished`` completes stop.future.
        while not stop.future.done() and rclpy.ok():
            executor.spin_until_future_complete(stop.future, timeout_sec=_SPIN_TIMEOUT_S)
        if stop.requested:
            rclpy.logging.get_logger("sensorless_impedance").info(
                f"{signal.Signals(stop.signal).name}: stopping "
                f"{', '.join(n.get_name() for n in nodes)}")
        else:  # finished: let the messages in flight reach their subscribers (the recorder)
            deadline = time.monotonic() + _DRAIN_S
            while not stop.requested and rclpy.ok() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    except (ValueError, FileNotFoundError, ParameterException,
            _rclpy.RCLInvalidROSArgsError) as e:
        if not nodes:  # a node refused its configuration (rclpy's checks or ours)
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    finally:  # (a second signal meanwhile is only recorded: the stop runs to its end)
        # a stop that does not end (a middleware call that never returns) must still end the
        # process: after _STOP_WATCHDOG_S every thread's stack goes to stderr, exit code 1
        faulthandler.dump_traceback_later(_STOP_WATCHDOG_S, exit=True)
        try:
            stop_nodes(nodes, executor)
        finally:
            rclpy.try_shutdown()
            stop.restore()
            faulthandler.cancel_dump_traceback_later()


def take_waiting(handle, msg_type):
    """Yield (CDR bytes, message info) for every message waiting in the reader queue of the rcl
    subscription ``handle`` (``Subscription.handle``, or one made with ``_rclpy.Subscription``),
    without the executor: what the executor itself calls to take one message."""
    with handle:
        while True:
            got = handle.take_message(msg_type, True)
            if got is None:
                return
            yield got


def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time -> int ns."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_stamp(stamp, stamp_ns: int) -> None:
    """Write int ns into a builtin_interfaces/Time (floor seconds, as formats.cdr does)."""
    stamp.sec, stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
