"""The kernels compiled ahead of time: one extension module per content of ``core/kernels.py``.

A node process that loads its numba kernels from the on-disk cache (:mod:`.kernel_cache`) still
pays numba itself at every start: its import, and at the first kernel its registries of
implementations (which import SciPy's linear algebra for numba's BLAS check), together most of
a node's CPU time before its first cycle. ``sensorless-impedance warm-cache`` therefore also
compiles every kernel, with the one signature the nodes call it with, into an extension module
(numba's ahead-of-time compiler, ``numba.pycc``) under

    cache_root()/aot-<sha256 of kernels.py, 16 hex digits>-<CPU key>/

and the executables (:mod:`..nodes.launcher`) import the kernels from it, without numba. The
module is found by the content of the source (every install tree of the same source shares
it) and the CPU (:func:`cpu_key`); a module built from another content or for another CPU is
not used. It is compiled for this CPU's instruction set with numba's default floating-point
semantics (no fast-math), as the JIT kernels are: the same inputs give the same bits (a test
checks every kernel against its JIT twin).

``$SENSORLESS_IMPEDANCE_KERNELS``: ``aot`` (what the executables ask for: the ahead-of-time
module where it exists for this source, else the JIT kernels), ``jit`` (never the module). A
process that did not ask (the library, the ROS-free runner, the tests in process) uses the JIT
kernels, which compile any signature they meet. The module has only the nodes' signatures
(float64 C-contiguous arrays, float64 and int64 scalars) and, as numba's ahead-of-time exports
do, does not check its arguments against them: a call with another array type reads the memory
as if it were the signature's. Every call site of the package passes the types the warm-up
passes (the parameters are coerced to float64, the decoders write float64 arrays); a test
compares every kernel with its JIT twin on the warm-up's inputs, and the graph tests run the
executables on the module.

This module imports neither numba nor NumPy until :func:`build` is called.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

KERNELS_ENV = "SENSORLESS_IMPEDANCE_KERNELS"
CACHE_ENV = "SENSORLESS_IMPEDANCE_CACHE_DIR"
#: The extension module's name (its file lives in a directory named after the source digest).
MODULE = "sensorless_impedance_kernels_aot"
_KERNELS_PY = Path(__file__).with_name("kernels.py")


def cache_root() -> Path:
    """The directory holding the kernels' caches (:mod:`.kernel_cache`) and modules:
    ``$SENSORLESS_IMPEDANCE_CACHE_DIR``, or ``$XDG_CACHE_HOME/sensorless_impedance/numba``, or
    ``~/.cache/sensorless_impedance/numba``."""
    given = os.environ.get(CACHE_ENV, "")
    if given:
        return Path(given).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "") or os.path.join(os.path.expanduser("~"),
                                                                ".cache")
    return Path(base) / "sensorless_impedance" / "numba"


def cpu_key() -> str:
    """8 hex digits naming this machine's CPU (model and instruction-set flags of
    /proc/cpuinfo): a module compiled for one CPU is not loaded on another that shares the
    cache directory."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    wanted = ("model name", "flags")
    lines = sorted({line.strip() for line in text.splitlines() if line.startswith(wanted)})
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:8]


def module_dir(source: Path = _KERNELS_PY) -> Path:
    """The directory of the ahead-of-time module of ``source``'s content on this CPU."""
    digest = hashlib.sha256(Path(source).read_bytes()).hexdigest()
    return cache_root() / f"aot-{digest[:16]}-{cpu_key()}"


def module_file(source: Path = _KERNELS_PY) -> Path:
    """The extension module file of ``source``'s content (it may not exist)."""
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    return module_dir(source) / f"{MODULE}{suffix}"


def request() -> None:
    """Ask for the ahead-of-time kernels in this process (before ``core.kernels`` is
    imported), unless ``$SENSORLESS_IMPEDANCE_KERNELS`` says ``jit``."""
    os.environ.setdefault(KERNELS_ENV, "aot")


def kernel_names(source: Path = _KERNELS_PY) -> list[str]:
    """The names of the kernels ``source`` defines (the functions decorated ``@kernel``)."""
    return re.findall(r"^@kernel\s*\ndef (\w+)\(", Path(source).read_text(), re.MULTILINE)


def load(source: Path = _KERNELS_PY):
    """The ahead-of-time module of ``source``'s content if this process asked for it and it
    exists; else None (the JIT kernels). It holds every kernel the warm-up calls from Python;
    the others (called only by other kernels) are compiled into their callers."""
    if os.environ.get(KERNELS_ENV, "jit") != "aot":
        return None
    path = module_file(source)
    return load_file(path) if path.is_file() else None


def load_file(path: Path):
    """The extension module at ``path``, or None (with the reason on stderr) if it does not
    load."""
    spec = importlib.util.spec_from_file_location(MODULE, path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ImportError as e:  # e.g. built against another NumPy ABI
        print(f"{path}: not loaded ({e}); using the JIT kernels", file=sys.stderr)
        return None
    return module


def not_compiled(name: str):
    """What an ahead-of-time process binds to a kernel the module does not hold (one that only
    other kernels call): a function that says so when called."""
    def call(*args, **kwargs):
        raise TypeError(f"kernel {name} is not in the ahead-of-time module (the warm-up never "
                        f"calls it from Python); {KERNELS_ENV}=jit uses the JIT kernels")

    call.__name__ = name
    return call


def build(signatures: dict) -> Path:
    """Compile every kernel into the ahead-of-time module of the current ``kernels.py``.

    ``signatures``: kernel name -> (its Python function, its one numba signature). The module
    is written next to a temporary name and renamed, so that a start meanwhile sees either no
    module or a complete one. Returns the module's path."""
    from numba.pycc import CC

    target = module_file()
    target.parent.mkdir(parents=True, exist_ok=True)
    cc = CC(MODULE)
    cc.target_cpu = "host"  # this CPU's instructions, as the JIT (module_dir names the CPU)
    for name, (func, sig) in signatures.items():
        cc.export(name, sig)(func)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix="build-") as tmp:
        cc.output_dir = tmp
        cc.compile()
        built = Path(tmp) / cc.output_file
        staged = target.with_name(target.name + f".{os.getpid()}.tmp")
        shutil.move(str(built), staged)
        os.replace(staged, target)
    sys.modules.pop(MODULE, None)
    return target
