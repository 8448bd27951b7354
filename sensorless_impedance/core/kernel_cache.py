"""The on-disk cache of the compiled (numba) kernels, keyed by the content of their source.

numba's own ``cache=True`` keeps compiled kernels next to the source file (``__pycache__``) or,
with ``NUMBA_CACHE_DIR``, under a directory named after the source file's directory path: every
new checkout, venv or colcon install tree (a copy of the same file at another path) compiles
every kernel again at its first start, tens of seconds before the first cycle. Here the cache is
one directory per *content* of the source file,

    $SENSORLESS_IMPEDANCE_CACHE_DIR   (or $XDG_CACHE_HOME/sensorless_impedance/numba, or
                                       ~/.cache/sensorless_impedance/numba)
      kernels-<sha256 of the source file, 16 hex digits>/   numba's index (.nbi) and data (.nbc)

so that every install of the same source shares one cache. Inside it numba keeps one index file
per kernel and Python version, keyed by the kernel's signature, the CPU (name and features) and
numba's version: a cache written on another machine or by another numba is not used, it is
compiled again and overwritten. Where that directory cannot be written, numba's own locations
are used (the in-tree ``__pycache__``, then numba's user-wide cache).

``sensorless-impedance warm-cache`` (run by scripts/setup_venv.sh; after ``colcon build`` by
hand) compiles every kernel the nodes call, so that no node compiles at its first start.

This uses numba's cache classes (``numba.core.caching``: ``FunctionCache``, its
``CompileResultCacheImpl`` and the ``_CacheLocator`` protocol) as its ``cache=True`` does, with
a locator of its own put first.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from numba.core.caching import CompileResultCacheImpl, FunctionCache, _CacheLocator

from .aot import cache_root

#: Rough compile time of one kernel on a desktop CPU [s], for the start-up's notice.
COMPILE_S_PER_KERNEL = 1.2


def source_digest(py_file: str | os.PathLike) -> str:
    """sha256 (hex) of a source file's bytes."""
    return hashlib.sha256(Path(py_file).read_bytes()).hexdigest()


class ContentKeyedLocator(_CacheLocator):
    """numba cache locator: ``cache_root()/<module>-<digest[:16]>``, its source stamp the
    digest (so a copy of the file with another path or mtime finds the same entries)."""

    def __init__(self, py_func, py_file):
        self._lineno = py_func.__code__.co_firstlineno
        self._digest = source_digest(py_file)
        module = os.path.splitext(os.path.basename(py_file))[0]
        self._cache_path = str(cache_root() / f"{module}-{self._digest[:16]}")

    def get_cache_path(self):
        return self._cache_path

    def get_source_stamp(self):
        return self._digest

    def get_disambiguator(self):
        return str(self._lineno)

    @classmethod
    def from_function(cls, py_func, py_file):
        if not os.path.isfile(py_file):
            return None
        self = cls(py_func, py_file)
        try:
            self.ensure_cache_path()
        except OSError:  # not writable: numba's next locator
            return None
        return self


class _ContentKeyedImpl(CompileResultCacheImpl):
    _locator_classes = [ContentKeyedLocator, *CompileResultCacheImpl._locator_classes]


class ContentKeyedCache(FunctionCache):
    """numba's FunctionCache with :class:`ContentKeyedLocator` first."""

    _impl_class = _ContentKeyedImpl

    @property
    def index_path(self) -> str:
        """The kernel's index file (present once one signature was compiled and saved)."""
        return os.path.join(self.cache_path, self._impl.filename_base + ".nbi")


#: Every dispatcher made by :func:`cached`, by name.
KERNELS: dict[str, object] = {}


def cached(dispatcher):
    """Give a numba dispatcher (``njit(func)``, without ``cache=``) the content-keyed cache;
    returns it."""
    dispatcher._cache = ContentKeyedCache(dispatcher.py_func)
    KERNELS[dispatcher.py_func.__name__] = dispatcher
    return dispatcher


def uncached() -> list[str]:
    """The kernels with nothing in the cache yet (they compile at their first call)."""
    return [name for name, d in KERNELS.items()
            if not isinstance(d._cache, ContentKeyedCache)
            or not os.path.isfile(d._cache.index_path)]


def compile_notice() -> str | None:
    """What a start that will compile kernels logs (None when all are cached)."""
    missing = uncached()
    if not missing:
        return None
    where = next(iter(KERNELS.values()))._cache.cache_path if KERNELS else cache_root()
    return (f"{len(missing)} of {len(KERNELS)} numba kernels are not in the cache {where}: "
            f"compiling them now, about {len(missing) * COMPILE_S_PER_KERNEL:.0f} s before the "
            "first cycle (`sensorless-impedance warm-cache` does this ahead of a start)")


def warm_cache(steps: int = 20) -> list[str]:
    """Compile (or load) every kernel the nodes and the runner call, into the cache: a few
    samples of the ROS-free closed loop (plant, controller pipeline, every observer of the
    registry) from the ready pose, and the nodes' own warm-ups. Returns the kernels still not
    in the cache afterwards (none expected: a name here compiles at every first start)."""
    import numpy as np

    from .controller_pipeline import ControllerPipeline, SafetyOptions
    from .conventions import DT, Q_READY
    from .observer_pipeline import ObserverPipeline
    from .observers import OBSERVERS, make_observer
    from .params import make_config
    from .robot_model import RobotModel
    from .runner import ClosedLoop, RunSettings
    from .sim_loop import SimLoop
    from .stability import LoopGains

    q0 = np.array(Q_READY)
    loop = ClosedLoop(RunSettings(), lambda t: np.zeros(6), q0)
    loop.run(steps)
    controller = make_config("controller")
    model = RobotModel(armature=controller.armature)
    ControllerPipeline(model, controller, SafetyOptions.defaults(), LoopGains(
        controller=controller), DT).warm_up(q0)
    z = np.zeros(len(q0))
    for name, entry in OBSERVERS.items():
        pipeline = ObserverPipeline(make_observer(name, make_config(entry.group), DT))
        for _ in range(3):
            pipeline.step(q0, z, z, np.concatenate((z, q0, z)))
        ObserverPipeline(make_observer(name, make_config(entry.group), DT)).run(  # a replay's
            np.stack((q0, q0)), np.stack((z, z)), np.stack((z, z)),
            np.stack((np.concatenate((z, q0, z)),) * 2))
    for mode in ("lockstep", "realtime"):
        SimLoop.for_scenario(None, make_config("plant"), mode).warm_up()
    # called from Python only off the warm-up's path (the stability check of a gain change,
    # the observers' health check): with the types those callers pass
    from . import kernels
    from .controller import jacobian_transpose_pinv
    from .safety import is_spd

    jacobian_transpose_pinv(model.jacobian(q0))
    is_spd(np.eye(3))
    kernels.cholesky_solve(np.eye(6), np.ones((6, 7)))
    for name, entry in OBSERVERS.items():  # the EKFs' transition, off the step's path (the
        kf = make_observer(name, make_config(entry.group), DT).filter  # stability check)
        if kf is not None:
            kf.reset(z, q0)
            kf.transition(kf.x, np.concatenate((z, q0, z)) if kf.NX == 28 else z)
    # the EKFs' steps on dynamics from Pinocchio (a controller's model other than the
    # filter's, a chain the chain kernels do not cover): paper_ekf_step and
    # commanded_ekf_step from Python
    from .ekf import PaperEKF
    from .ekf_commanded import CommandedTorqueEKF

    pinocchio_model = RobotModel(armature=controller.armature)
    pinocchio_model.chain = None
    kf = PaperEKF(pinocchio_model, make_config("ekf"), (controller.kp, controller.kd,
                                                        controller.ki), DT)
    kf.reset(z, q0)
    kf.step(z, q0, np.concatenate((z, q0, DT * q0)))
    kf = CommandedTorqueEKF(pinocchio_model, make_config("ekf_commanded"), DT)
    kf.reset(z, q0)
    kf.step(z, q0, z)
    return uncached()


def aot_signatures() -> dict:
    """Kernel name -> (its Python function, its one signature) of every kernel compiled in this
    process (after :func:`warm_cache`); a kernel compiled for several signatures is refused
    (the ahead-of-time module has one per kernel)."""
    out = {}
    for name, d in KERNELS.items():
        sigs = d.nopython_signatures
        if len(sigs) > 1:
            raise RuntimeError(f"kernel {name} is called with {len(sigs)} signatures "
                               f"({', '.join(map(str, sigs))}): one per kernel for the "
                               "ahead-of-time module")
        if sigs:
            out[name] = (d.py_func, sigs[0])
    return out


def build_aot(rebuild: bool = False) -> tuple[str, bool]:
    """The ahead-of-time module (:mod:`.aot`) of the kernels the nodes call (:func:`warm_cache`
    first): its path, and whether it was built now. An existing module is kept if it holds
    every kernel the warm-up compiled (one built by another warm-up may lack some)."""
    from . import aot

    left = warm_cache()
    if left:
        raise RuntimeError(f"kernels not compiled by the warm-up: {', '.join(left)}")
    signatures = aot_signatures()
    path = aot.module_file()
    if not rebuild and path.is_file():
        module = aot.load_file(path)
        if module is not None and all(hasattr(module, name) for name in signatures):
            return str(path), False
    return str(aot.build(signatures)), True
