"""Error figures used everywhere a model or a controller is scored (the paper's Tables 1–2 and more)."""

from __future__ import annotations

from typing import TypedDict

import numpy as np
from numpy.typing import ArrayLike


class ErrorFigures(TypedDict):
    """``rmse_um``, ``mean_abs_um`` (the paper's "average error"), ``max_abs_um``, ``nrmse_pct`` (RMSE over
    the measured range, %), ``n_samples``."""

    rmse_um: float
    mean_abs_um: float
    max_abs_um: float
    nrmse_pct: float
    n_samples: int


def rmse(err: ArrayLike) -> float:
    """Root mean square of ``err``."""
    e = np.asarray(err, dtype=float)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def error_figures(predicted: ArrayLike, measured: ArrayLike) -> ErrorFigures:
    """The figures of ``predicted − measured``; NRMSE is RMSE / (max − min of ``measured``) × 100."""
    p = np.asarray(predicted, dtype=float)
    m = np.asarray(measured, dtype=float)
    e = p - m
    span = float(np.max(m) - np.min(m)) if m.size else float("nan")
    r = rmse(e)
    return ErrorFigures(
        rmse_um=r,
        mean_abs_um=float(np.mean(np.abs(e))) if e.size else float("nan"),
        max_abs_um=float(np.max(np.abs(e))) if e.size else float("nan"),
        nrmse_pct=100.0 * r / span if span > 0 else float("nan"),
        n_samples=int(e.size),
    )
