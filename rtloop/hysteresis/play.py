"""The play (backlash) operator (1) as a bank of n operators with thresholds r_i ≥ 0.

``PlayOperatorBank.step`` takes one sample (O(n), no allocation) for the control loop; ``batch`` runs a
whole signal for identification. Both start from the explicit initial state ``y0`` and agree to the bit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtloop.hysteresis.errors import HysteresisError
from rtloop.hysteresis.kernels import play_batch, play_step

FloatArray = NDArray[np.float64]


class PlayOperatorBank:
    """Play operators F_{r_i}[v, y0_i] (1): y(t) = max(v(t) − r, min(v(t) + r, y(t − T)))."""

    def __init__(self, thresholds: ArrayLike, y0: ArrayLike | None = None) -> None:
        r = np.ascontiguousarray(thresholds, dtype=float)
        if r.ndim != 1 or r.size == 0:
            raise HysteresisError("thresholds must be a non-empty 1-D array")
        if not np.all(np.isfinite(r)) or np.any(r < 0):
            raise HysteresisError("thresholds must be finite and >= 0")
        self.r = r
        self.y0 = np.zeros_like(r) if y0 is None else np.ascontiguousarray(y0, dtype=float).copy()
        if self.y0.shape != r.shape:
            raise HysteresisError("y0 must have one entry per threshold")
        self.y = self.y0.copy()

    def reset(self) -> None:
        """Back to the initial state ``y0``."""
        self.y[:] = self.y0

    def step(self, v: float) -> FloatArray:
        """Advance by one input sample; returns the operator outputs (the bank's own state array)."""
        play_step(self.r, self.y, float(v))
        return self.y

    def batch(self, v: ArrayLike) -> FloatArray:
        """Outputs Y[t, i] over a whole signal from the initial state (does not touch ``self.y``)."""
        return play_batch(self.r, self.y0, np.ascontiguousarray(v, dtype=float))
