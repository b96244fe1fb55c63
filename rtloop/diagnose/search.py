"""Searching a candidate's nonlinear parameters over their unit box: a coarse grid on the search rows,
local searches from the best grid points in different basins, then a bounded Gauss–Newton polish on all
fitting rows (:func:`search_unit`). The residual is given (:data:`Residual`): the fit that calls it
(:mod:`rtloop.diagnose.fit`) solves the linear parameters inside each evaluation (variable projection).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, minimize, minimize_scalar

from sim_backends.effects import FitParam

FloatArray = NDArray[np.float64]

Residual = Callable[[FloatArray, bool], FloatArray | None]
"""The fitting-row residual vector at a point of the unit box (None where the parameters are invalid)."""
Objective = Callable[[FloatArray, bool], float]


def sse_of(fun: Residual) -> Objective:
    memo: dict[tuple[bool, tuple[float, ...]], float] = {}

    def f(v: FloatArray, search: bool) -> float:
        key = (search, tuple(round(float(x), 9) for x in v))
        if key not in memo:
            r = fun(np.clip(np.asarray(v, dtype=float), 0.0, 1.0), search)
            memo[key] = float(r @ r) if r is not None else math.inf
        return memo[key]

    return f


def grid_points(p: FitParam) -> int:
    """Grid points along a parameter's unit axis: 5 on a linear scale, about two per decade on a log scale
    (at least 5, at most 9): minima along wide log axes are narrow."""
    if not p.log:
        return 5
    decades = math.log10(p.hi / p.lo)
    return int(min(9, max(5, round(2.0 * decades) + 1)))


def search_unit(
    fun: Residual,
    params: Sequence[FitParam],
    starts: int = 3,
    gate: float | None = None,
    start: FloatArray | None = None,
    polish_it: bool = True,
) -> tuple[FloatArray, bool]:
    """The minimiser of the residual ``fun`` over the unit box of ``params``: a grid on the search rows,
    local searches (Brent in one dimension, bounded Nelder–Mead in more) from the best ``starts`` grid
    points that lie in different basins (more than one grid step apart), then a bounded Gauss–Newton polish
    (trust-region reflective, :func:`broyden_jacobian`) of the best on all fitting rows: the variable
    projection's residual is smooth near its minimum, which is steep (a fraction of a percent off in a
    bandwidth already leaves several times the noise). ``gate``: skip the polish unless the search-row
    error came down to it. Returns the point and whether the search came down to ``gate`` (judged before
    the polish, which moves on all fitting rows and may leave the search rows' minimum). ``start``: a
    point known to lie in the minimum's basin (the same effect's fit of the round before): one local search
    from it replaces the grid and its other starts. ``polish_it=False``: the caller polishes the point
    jointly with more parameters, which supersedes a polish of these alone (:func:`rtloop.diagnose.fit.
    fit_effect` beside the effects chosen before)."""
    k = len(params)
    f = sse_of(fun)
    if k == 0:
        return np.zeros(0), gate is None or f(np.zeros(0), True) <= gate
    sizes = [grid_points(p) for p in params] if k < 3 else [3] * k
    steps = np.array([1.0 / (n - 1) for n in sizes])
    if start is not None:
        chosen = [np.clip(np.asarray(start, dtype=float), 0.0, 1.0)]
    else:
        chosen = _grid_starts(f, sizes, steps, starts)
    if not chosen:
        return np.zeros(k), False
    local = [_local(f, c, 0.5 * steps, True, k) for c in chosen]
    best = min(local, key=lambda x: f(x, True))
    if gate is not None and not f(best, True) <= gate:
        return best, False  # a candidate that explains little on the search rows is not worth the polish
    return (polish(fun, f, best) if polish_it else best), True


def _grid_starts(f: Objective, sizes: Sequence[int], steps: FloatArray, starts: int) -> list[FloatArray]:
    """The best ``starts`` points of the grid of ``sizes`` points per axis on the search rows that lie in
    different basins (more than 1.5 grid steps apart)."""
    k = len(sizes)
    axes = [np.linspace(0.0, 1.0, n) for n in sizes]
    grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(k, -1).T
    vals = np.array([f(g, True) for g in grid])
    chosen: list[FloatArray] = []
    for i in np.argsort(vals):
        if not math.isfinite(vals[i]):
            break
        if all(np.max(np.abs(grid[i] - c) / steps) > 1.5 for c in chosen):
            chosen.append(grid[i])
        if len(chosen) >= starts:
            break
    return chosen


def polish(fun: Residual, f: Objective, x0: FloatArray) -> FloatArray:
    """Bounded Gauss–Newton on the full fitting rows from ``x0``; ``x0`` again when it does not help."""
    r0 = fun(x0, False)
    if r0 is None:
        return x0

    def resid(v: FloatArray) -> FloatArray:
        r = fun(np.clip(v, 0.0, 1.0), False)
        return r if r is not None else 1e3 * np.abs(r0) + 1.0

    res = least_squares(
        resid,
        np.clip(x0, 1e-9, 1.0 - 1e-9),
        jac=broyden_jacobian(resid),
        bounds=(0.0, 1.0),
        method="trf",
        x_scale=0.05,
        max_nfev=8,
        xtol=1e-7,
        ftol=1e-10,
    )
    x = np.clip(np.asarray(res.x, dtype=float), 0.0, 1.0)
    return x if f(x, False) <= f(x0, False) else x0


def broyden_jacobian(resid: Callable[[FloatArray], FloatArray]) -> Callable[[FloatArray], FloatArray]:
    """The Jacobian of ``resid`` (µm per unit of the box) for the polish's trust-region steps: forward
    differences at the start (step 1e-4, inward at the upper bound), then Broyden's rank-one update at
    each later point, J ← J + (Δr − J·Δx)·Δxᵀ/|Δx|², which meets the secant condition J·Δx = Δr. Each
    iteration then costs one evaluation instead of one per parameter more (why: a joint polish of four
    parameters was the diagnosis's costliest step)."""
    st: dict[str, FloatArray] = {}

    def jac(v: FloatArray) -> FloatArray:
        v = np.asarray(v, dtype=float)
        r = resid(v)
        if "J" not in st:
            J = np.empty((r.size, v.size))
            for i in range(v.size):
                h = 1e-4 * max(1.0, abs(v[i]))
                if v[i] + h > 1.0:
                    h = -h
                w = v.copy()
                w[i] += h
                J[:, i] = (resid(w) - r) / (w[i] - v[i])
        else:
            J = st["J"]
            dx = v - st["x"]
            dd = float(dx @ dx)
            if dd > 0.0:
                J = J + np.outer(r - st["r"] - J @ dx, dx) / dd
        st["J"], st["x"], st["r"] = J, v.copy(), r
        return J

    return jac


def _local(f: Objective, x0: FloatArray, step: FloatArray, search: bool, k: int) -> FloatArray:
    f0 = f(x0, search)
    scale = f0 if f0 > 0 and math.isfinite(f0) else 1.0
    if k == 1:
        lo, hi = max(0.0, float(x0[0] - step[0])), min(1.0, float(x0[0] + step[0]))
        res = minimize_scalar(
            lambda v: f(np.array([v]), search) / scale,
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-3 if search else 3e-4, "maxiter": 10 if search else 6},
        )
        x = np.array([float(res.x)])
        return x if f(x, search) <= f0 else x0
    simplex = [x0] + [
        np.clip(x0 + step[i] * np.eye(k)[i] * (1 if x0[i] < 0.5 else -1), 0, 1) for i in range(k)
    ]
    res = minimize(
        lambda v: f(v, search) / scale,
        x0,
        method="Nelder-Mead",
        bounds=[(0.0, 1.0)] * k,
        options={
            "initial_simplex": np.array(simplex),
            "maxfev": (12 if search else 8) * k,
            "xatol": 1e-3,
            "fatol": 1e-7,
        },
    )
    x = np.clip(np.asarray(res.x, dtype=float), 0.0, 1.0)
    return x if f(x, search) <= f0 else x0


__all__ = ["Objective", "Residual", "broyden_jacobian", "grid_points", "polish", "search_unit", "sse_of"]
