"""The executables' entry points (console scripts, ``ros2 run``): the middleware starts before
the node's imports.

Most of a node's start is its imports (numba, Pinocchio, MuJoCo, the compiled kernels) and the
loading of its kernels; a node that joins a running graph (a controller started against a
running driver) also waits for discovery, which Fast DDS does in its own threads. So an entry
point first installs the stop handlers (:class:`StopRequest`: a SIGINT or SIGTERM from here on
stops the process with exit code 0, also while it imports), applies the scheduler options of
``$SENSORLESS_IMPEDANCE_REALTIME`` (inherited by the middleware's threads), gives Fast DDS the
package's discovery profile where the user configured none (:func:`default_dds_profile`), calls
``rclpy.init`` (this process's DDS participant is created and discovers the running graph
meanwhile), asks for the kernels compiled ahead of time (:mod:`..core.aot`: no numba to import
and load where ``sensorless-impedance warm-cache`` built them), and only then imports the node's
module and calls its ``main``, whose :func:`.runtime.run` finds the context initialised and the
handlers installed. This module imports nothing of the package's core but :mod:`..core.aot`.

``--help`` and ``-h`` skip the early start (nothing to discover); a ``--ros-args`` that rclpy
refuses is left to the node's ``main``, which names it and exits with code 2.

When the node's ``main`` returns (its ordered stop done: :func:`.runtime.stop_nodes`, the
context shut down), the process ends at once with its exit code (:func:`end_process`), without
the interpreter's finalization. That finalization would only delete what is left of the
middleware, this process's DDS participant, by garbage collection, and a Fast DDS teardown while
every peer of the graph tears down at the same moment (one Ctrl-C on a graph) now and then does
not return. The graph has already seen the nodes and their publishers and subscriptions go (each
destroyed in the ordered stop); the peers drop the participant itself at the end of its lease.
"""

from __future__ import annotations

import gc
import importlib
import os
import signal
import sys
from collections.abc import Callable, Sequence

REALTIME_ENV = "SENSORLESS_IMPEDANCE_REALTIME"
#: Fast DDS's (2.x, Jazzy) variable naming its XML profile file.
DDS_PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
#: ``none``: the executables leave Fast DDS's configuration alone (:func:`default_dds_profile`).
DEFAULT_PROFILE_ENV = "SENSORLESS_IMPEDANCE_DDS_PROFILE"
_FAST_DDS = ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")


def default_dds_profile() -> str | None:
    """Give this process the package's discovery profile (``config/fastdds_discovery.xml``:
    the participant re-announces itself every 0.5 s instead of 3 s, so that a node joining a
    running graph of these executables finds it within a fraction of a second) unless the
    user configured Fast DDS: ``$FASTRTPS_DEFAULT_PROFILES_FILE`` set (to anything), a
    ``DEFAULT_FASTRTPS_PROFILES.xml`` in the working directory (which Fast DDS loads by
    itself), another rmw, or ``$SENSORLESS_IMPEDANCE_DDS_PROFILE=none``. The profile in force
    (None: the user's or Fast DDS's own)."""
    if DDS_PROFILE_ENV in os.environ or os.environ.get(DEFAULT_PROFILE_ENV, "") == "none":
        return os.environ.get(DDS_PROFILE_ENV) or None
    if os.environ.get("RMW_IMPLEMENTATION", _FAST_DDS[0]) not in _FAST_DDS or os.path.isfile(
            "DEFAULT_FASTRTPS_PROFILES.xml"):
        return None
    from sensorless_impedance.core.resources import config_dir

    profile = config_dir() / "fastdds_discovery.xml"
    if not profile.is_file():
        return None
    os.environ[DDS_PROFILE_ENV] = str(profile)
    return str(profile)


def apply_realtime_options(spec: str | None = None,
                           only: tuple[str, ...] = ("gc", "fifo", "cpu")) -> list[str]:
    """Apply the options ``only`` of ``$SENSORLESS_IMPEDANCE_REALTIME`` (or ``spec``) to this
    process; the options that took effect (a refused one is reported on stderr and skipped).

    The scheduler options act on the calling thread and on the threads it creates later: apply
    them before ``rclpy.init`` so that the middleware's threads (Fast DDS's receive threads)
    inherit them; ``gc`` once the nodes are built.
    """
    spec = os.environ.get(REALTIME_ENV, "") if spec is None else spec
    done = []
    for option in filter(None, (o.strip() for o in spec.split(","))):
        name, _, value = option.partition(":")
        if name not in only and name in ("gc", "fifo", "cpu"):
            continue
        try:
            if name == "gc":
                gc.collect()
                gc.freeze()
                gc.disable()
            elif name == "fifo":
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(value or 10)))
            elif name == "cpu":
                os.sched_setaffinity(0, {int(value)})
            else:
                raise ValueError("unknown option (known: gc, fifo[:PRIORITY], cpu:N)")
        except (OSError, ValueError) as e:
            print(f"{REALTIME_ENV}: {option!r} not applied: {e}", file=sys.stderr)
            continue
        done.append(option)
    return done


class StopRequest:
    """SIGINT and SIGTERM as a request to stop (:mod:`.runtime`), between :meth:`install` and
    :meth:`restore`.

    A signal while the process imports or builds its nodes is recorded, and the start stops at
    its next step (:func:`stop_if_requested`: after the imports, after the nodes are built),
    not inside it: an exception raised at an arbitrary point of a start can land in a compiled
    kernel's call back into Python (numba's lookup of a LAPACK function, its cache writer),
    which turns it into a fatal error. A second signal before that step raises
    KeyboardInterrupt at once (a start that compiles kernels for tens of seconds).

    Attributes:
        signal: the signal received (None before one).
        armed: False while the nodes are built (see above); True once they spin: a signal only
            sets :attr:`signal` and completes :attr:`future`.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        from rclpy.task import Future

        self.signal: int | None = None
        self.armed = False
        #: Done at the first signal (or by :meth:`finish`): what the spin waits on. (An
        #: executor that always has work, lockstep in one process, returns from a bounded spin
        #: only when the future it waits on is done.)
        self.future = Future()
        self._previous: dict[int, object] = {}

    def finish(self, *_) -> None:
        """End the spin (a node's run is finished, or a signal came)."""
        if not self.future.done():
            self.future.set_result(True)

    @property
    def requested(self) -> bool:
        return self.signal is not None

    def install(self, previous: dict | None = None) -> None:
        """Take SIGINT and SIGTERM; :meth:`restore` puts back ``previous`` (signal -> handler)
        if given, else the handlers found now."""
        for sig in self.SIGNALS:
            found = signal.signal(sig, self._handle)
            self._previous[sig] = found if previous is None else previous[sig]

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum, frame) -> None:
        again = self.signal is not None
        self.signal = signum
        if self.armed:
            self.finish()
        elif again:
            raise KeyboardInterrupt


def stop_if_requested(stop: StopRequest | None) -> None:
    """Raise KeyboardInterrupt if a signal came while the process was starting (a step of the
    start is done: :class:`StopRequest`)."""
    if stop is not None and stop.requested and not stop.armed:
        raise KeyboardInterrupt


#: The stop request installed by :func:`early_start` (None before, or in a process that did
#: not start through an entry point of this module): :func:`.runtime.run` takes it over.
EARLY: StopRequest | None = None


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def early_start(argv: Sequence[str] | None = None) -> StopRequest | None:
    """Install the stop handlers, apply the scheduler options and ``rclpy.init`` (see the module
    docstring); the stop request, or None where the early start does not apply. A signal
    before the stop request is installed (while rclpy imports) raises KeyboardInterrupt."""
    global EARLY
    argv = list(sys.argv if argv is None else argv)
    if "-h" in argv or "--help" in argv:
        return None
    original = {sig: signal.signal(sig, _interrupt) for sig in StopRequest.SIGNALS}
    from sensorless_impedance.core import aot

    aot.request()  # the kernels compiled ahead of time, where they exist: no numba to import
    default_dds_profile()  # before rclpy creates this process's participant
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    try:
        remove_ros_args(argv)  # refuses what rclpy.init would refuse, without logging it
    except Exception:
        for sig, handler in original.items():
            signal.signal(sig, handler)
        return None
    stop = StopRequest()
    stop.install(previous=original)  # restore() puts back the handlers found at the entry
    apply_realtime_options(only=("fifo", "cpu"))
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    EARLY = stop
    return stop


def _entry(module: str) -> Callable[[], int]:
    def main(argv: Sequence[str] | None = None) -> int:
        try:
            stop = early_start(argv)
            node_main = importlib.import_module(module).main
            stop_if_requested(stop)
        except KeyboardInterrupt:  # a signal while importing: stop at once, as while building
            _stop_now()
            return 0
        end_process(node_main(argv))

    main.__name__ = module.rsplit(".", 1)[1]
    main.__doc__ = f"The ``{main.__name__}`` executable: :func:`early_start`, then " \
                   f"``{module}.main``, then :func:`end_process` with its exit code."
    return main


def end_process(code: int) -> None:
    """End the process with exit ``code`` now: Python's and C's output streams flushed, no
    interpreter finalization (see the module docstring)."""
    import ctypes

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken stream: nothing more to write
            pass
    ctypes.CDLL(None).fflush(None)  # rcutils' log lines (stderr, or a buffered stream)
    os._exit(int(code))


def _stop_now() -> None:
    global EARLY
    if "rclpy" in sys.modules:
        import rclpy

        rclpy.try_shutdown()
    if EARLY is not None:
        EARLY.restore()
        EARLY = None


_NODES = "sensorless_impedance.nodes."
panda_sim = _entry(_NODES + "panda_sim")
ekf_observer = _entry(_NODES + "ekf_observer")
impedance_controller = _entry(_NODES + "impedance_controller")
recorder = _entry(_NODES + "recorder")
bringup = _entry(_NODES + "bringup")
visualizer = _entry(_NODES + "visualizer")
franka_standin = _entry(_NODES + "franka_standin")
