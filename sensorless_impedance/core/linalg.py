"""Small dense linear algebra for the 1 kHz loop.

``numpy.linalg.solve`` carries several times the Python overhead per call of LAPACK's ``dposv``
called directly through SciPy, and the loop solves three symmetric positive-definite systems
per sample.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack


def spd_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """X with A X = B for symmetric positive-definite A (n, n) and B (n,) or (n, k).

    Falls back to an LU solve when the Cholesky factorisation fails (A not positive-definite);
    raises ``numpy.linalg.LinAlgError`` if A is singular.
    """
    _, x, info = lapack.dposv(A, B, lower=0, overwrite_a=0, overwrite_b=0)
    if info == 0:
        return x
    return np.linalg.solve(A, B)
