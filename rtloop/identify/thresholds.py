"""Thresholds of the play operators by (11)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def thresholds(x: ArrayLike, n: int, center: float | None = None) -> FloatArray:
    """r_i = i/n · R, i = 0 … n−1 (11), with R the span the operators see from their centre.

    The paper writes R = |u_max − u_min|, which is right for an input that starts at one end of its
    range (a unipolar drive 0 … u_max from the virgin state at 0). An operator centred at the initial input
    u0 can only ever move when its threshold is below the largest excursion from u0, so rtloop takes
    R = max(u_max − u0, u0 − u_min): exactly (11) for the unipolar case, and half of it for an input that
    swings symmetrically about its start (e.g. ±150 V from 0 V), where (11) would leave half the operators
    dead. ``center`` defaults to the first sample.
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    xx = np.asarray(x, dtype=float).reshape(-1)
    if xx.size == 0:
        raise ValueError("no input samples")
    c = float(xx[0]) if center is None else float(center)
    span = max(float(np.max(xx)) - c, c - float(np.min(xx)))
    if not span > 0:
        span = 1.0  # a constant input: any thresholds do, keep them distinct
    return np.arange(n, dtype=float) / n * span
