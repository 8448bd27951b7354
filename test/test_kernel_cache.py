"""The kernel cache is keyed by the source's content: a copy of a kernel module at another path
(another checkout, venv or colcon install tree) loads what the first compiled, where numba's own
``cache=True`` compiles again; a start that will compile says so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

MODULE = textwrap.dedent("""
    from numba import njit
    from sensorless_impedance.core.kernel_cache import cached

    @njit(cache=True)
    def numba_own(x):
        return 2.0 * x + 1.0

    @cached
    @njit
    def ours(x):
        return 2.0 * x + 1.0
""")

PROBE = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, sys.argv[1])
    import kmod
    from sensorless_impedance.core import kernel_cache
    notice = kernel_cache.compile_notice()
    assert kmod.ours(1.0) == 3.0 and kmod.numba_own(1.0) == 3.0
    print(json.dumps({"notice": notice, "after": kernel_cache.compile_notice(),
                      "ours": [kmod.ours.stats.cache_hits.get(s, 0)
                               for s in kmod.ours.signatures]
                      + [sum(kmod.ours.stats.cache_misses.values())],
                      "own": [sum(kmod.numba_own.stats.cache_hits.values()),
                              sum(kmod.numba_own.stats.cache_misses.values())]}))
""")


def _run(tree: Path, cache: Path) -> dict:
    env = {**os.environ, "SENSORLESS_IMPEDANCE_CACHE_DIR": str(cache)}
    env.pop("NUMBA_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", PROBE, str(tree)], capture_output=True,
                         text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture
def trees(tmp_path):
    """The same kernel module in two directories (two install trees), the second written
    later (another mtime)."""
    a, b = tmp_path / "tree_a", tmp_path / "tree_b"
    for t in (a, b):
        t.mkdir()
        (t / "kmod.py").write_text(MODULE)
    return a, b


def test_a_copy_at_another_path_loads_the_compiled_kernel(trees, tmp_path):
    a, b = trees
    cache = tmp_path / "cache"
    first = _run(a, cache)
    assert "1 of 1 numba kernels are not in the cache" in first["notice"]
    assert "about" in first["notice"] and "warm-cache" in first["notice"]
    assert first["after"] is None
    assert first["ours"][-1] == 1  # compiled once
    second = _run(b, cache)
    assert second["notice"] is None  # nothing to compile: the start says nothing
    assert second["ours"] == [1, 0]  # loaded from the cache, not compiled
    # Negative control: numba's own cache=True keys by the path and compiles the copy again.
    assert second["own"] == [0, 1]
    # One cache directory per content: another source is compiled, not confused with it.
    (b / "kmod.py").write_text(MODULE.replace("2.0 * x + 1.0", "3.0 * x"))
    changed = subprocess.run(
        [sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); import kmod; "
         "from sensorless_impedance.core import kernel_cache; "
         "n = kernel_cache.compile_notice() is not None; print(kmod.ours(1.0), n)", str(b)],
        capture_output=True, text=True, timeout=300,
        env={**os.environ, "SENSORLESS_IMPEDANCE_CACHE_DIR": str(cache)})
    assert changed.returncode == 0, changed.stderr[-3000:]
    assert changed.stdout.split() == ["3.0", "True"]
    assert len(list(cache.iterdir())) == 2
