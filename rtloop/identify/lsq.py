"""Bounded linear least squares for the weights (12), fast on millions of rows."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve, cholesky
from scipy.optimize import lsq_linear
from threadpoolctl import threadpool_limits

FloatArray = NDArray[np.float64]


def bounded_lsq(
    A: FloatArray,
    b: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    penalty: FloatArray | None = None,
) -> FloatArray:
    """argmin ‖A x − b‖² (+ ‖P x‖² when ``penalty`` P is given) subject to lower ≤ x ≤ upper.

    The objective J of (12) is reduced first to its p × p normal form (A has millions of rows, p tens of
    columns): with AᵀA = RᵀR, ‖A x − b‖² = ‖R x − R⁻ᵀAᵀb‖² + const, and scipy's bounded solver
    (``lsq_linear``, trust-region reflective) then works on p rows. Columns are scaled to unit norm for
    conditioning; a tiny ridge keeps R defined when a column carries no information (an operator that
    never moves), which also pins that column's weight near the bounds' feasible value instead of letting
    it wander.
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    p = A.shape[1]
    # BLAS on one thread: threaded BLAS on a loaded 2-core machine is 5-50x slower here, not faster
    with threadpool_limits(limits=1, user_api="blas"):
        G = A.T @ A  # no scaled copy of A (it may have millions of rows)
        g = A.T @ b
    if penalty is not None:
        P = np.asarray(penalty, dtype=float)
        G = G + P.T @ P
    scale = np.sqrt(np.diag(G)).copy()
    scale[scale == 0] = 1.0
    G = G / np.outer(scale, scale)
    g = g / scale
    G[np.diag_indices(p)] += 1e-12 * max(float(np.trace(G)) / p, 1e-300)
    try:
        R = cholesky(G, lower=False)
    except np.linalg.LinAlgError:
        G[np.diag_indices(p)] += 1e-8 * max(float(np.trace(G)) / p, 1e-300)
        R = cholesky(G, lower=False)
    rhs = np.linalg.solve(R.T, g)
    res = lsq_linear(R, rhs, bounds=(lower * scale, upper * scale), method="trf", tol=1e-12, max_iter=2000)
    x = np.asarray(res.x, dtype=float) / scale
    # an unconstrained problem is solved exactly by the normal equations; use it when the bounds are idle
    if not np.any(np.isfinite(lower)) and not np.any(np.isfinite(upper)):
        x = cho_solve(cho_factor(G), g) / scale
    return x
