"""The kernels compiled ahead of time (core/aot.py) compute what their JIT twins compute, bit for
bit, on the inputs the nodes give them; the module holds every kernel the package calls from
Python; a process that asked for it imports the nodes without numba.

The module is the one ``sensorless-impedance warm-cache`` builds in the shared cache (the set-up
runs it); where it is missing, or lacks a kernel the warm-up compiles, the test builds it there,
as warm-cache would.
"""

from __future__ import annotations

import copy
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sensorless_impedance.core import aot, kernel_cache, kernels

PACKAGE = Path(kernels.__file__).parents[1]


@pytest.fixture(scope="module")
def aot_module():
    if kernels.AOT is not None:
        pytest.fail("the test process must use the JIT kernels "
                    "(unset SENSORLESS_IMPEDANCE_KERNELS)")
    path, _ = kernel_cache.build_aot()  # the module warm-cache keeps or builds
    module = aot.load_file(path)
    assert module is not None, path
    return module


def _equal(a, b) -> bool:
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return a == b or (a != a and b != b)


def test_every_kernel_equals_its_jit_twin_on_the_warm_up_inputs(aot_module, monkeypatch):
    calls: dict[str, list] = {}

    def recording(name, dispatcher):
        def call(*args):
            if len(calls.setdefault(name, [])) < 5:
                calls[name].append(copy.deepcopy(args))
            return dispatcher(*args)
        return call

    for name, d in kernel_cache.KERNELS.items():
        monkeypatch.setattr(kernels, name, recording(name, d))
    kernel_cache.warm_cache(steps=5)
    compared = 0
    for name, recorded in calls.items():
        jit, ahead = kernel_cache.KERNELS[name], getattr(aot_module, name)
        for args in recorded:
            args_jit, args_aot = copy.deepcopy(args), copy.deepcopy(args)
            out_jit, out_aot = jit(*args_jit), ahead(*args_aot)
            assert _equal(out_jit, out_aot), f"{name}: results differ"
            assert _equal(tuple(args_jit), tuple(args_aot)), f"{name}: out arguments differ"
            compared += 1
    assert compared >= len(calls) >= 15


def test_the_module_holds_every_kernel_the_package_calls_from_python(aot_module):
    called = set()
    for py in PACKAGE.rglob("*.py"):
        if py.name != "kernels.py":
            called |= set(re.findall(r"\bkernels\.([a-z_0-9]+)\(", py.read_text()))
    assert called, "no kernel call found: the pattern is wrong"
    missing = sorted(n for n in called if not hasattr(aot_module, n))
    assert not missing, f"called from Python but not in the ahead-of-time module: {missing}"


def test_an_executable_process_imports_the_nodes_without_numba(aot_module):
    code = ("import sys; from sensorless_impedance.core import aot; aot.request(); "
            "import sensorless_impedance.nodes.impedance_controller, "
            "sensorless_impedance.nodes.ekf_observer, sensorless_impedance.nodes.panda_sim; "
            "from sensorless_impedance.core import kernels; "
            "print(kernels.AOT is not None, 'numba' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if k != aot.KERNELS_ENV}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()
    assert out == ["True", "False"], out
    env[aot.KERNELS_ENV] = "jit"  # the user's way back to the JIT kernels
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()
    assert out == ["False", "True"], out
