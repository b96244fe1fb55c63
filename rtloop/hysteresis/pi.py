"""The classical PI model (2) and the rate-dependent PI model (3)–(4).

``RateDependentPI`` holds thresholds r_i, weight offsets b_i and rate slopes k_i of the dynamic weights
w_i = k_i·ẋ + b_i (3); with every k_i = 0 it is the classical PI model (2). It serves as the voltage
branch H1[u] (7) and as the load branch H2[F] (8) (there the paper names the slopes m and the offsets c).

Operators act on x − center, so the demagnetised (virgin) state is all-zero operators at x = center.
The rate ẋ is estimated from the sampled input by a backward difference through a one-pole low-pass of
time constant ``rate_tau_s`` (0 = the plain backward difference), and the weights at a sample use the
estimate known *before* that sample (one-sample lag, which keeps the inverse exact). On noisy input the
difference amplifies noise by ~1/dt; the low-pass caps that gain at ~1/τ, and the rate is clamped to
``rate_range`` (the range seen when the model was identified), so the weights stay inside the range on
which they were checked to be invertible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtloop.hysteresis.errors import HysteresisError, NotInvertibleError
from rtloop.hysteresis.kernels import rdpi_batch

FloatArray = NDArray[np.float64]


def _array(x: ArrayLike, name: str) -> FloatArray:
    a = np.ascontiguousarray(x, dtype=float)
    if a.ndim != 1:
        raise HysteresisError(f"{name} must be a 1-D array")
    if not np.all(np.isfinite(a)):
        raise HysteresisError(f"{name} must be finite")
    return a


@dataclass
class RateDependentPI:
    """Σ_i (k_i·ẋ + b_i)·F_{r_i}[x − center] — (4); (2) when k = 0.

    ``thresholds`` r (input units, r_0 = 0, increasing), ``b`` and ``k`` (output units per input unit,
    and per input unit per input-unit/s), ``center`` (input units), ``rate_tau_s`` (s), ``rate_range``
    (lo, hi) of the rate (input units/s).
    """

    thresholds: FloatArray
    b: FloatArray
    k: FloatArray
    center: float = 0.0
    rate_tau_s: float = 0.0
    rate_range: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        self.thresholds = _array(self.thresholds, "thresholds")
        self.b = _array(self.b, "b")
        self.k = _array(self.k, "k")
        n = self.thresholds.size
        if n == 0:
            raise HysteresisError("a PI model needs at least one operator")
        if self.b.size != n or self.k.size != n:
            raise HysteresisError(f"b and k need one entry per threshold ({n})")
        if self.thresholds[0] != 0.0 or np.any(np.diff(self.thresholds) <= 0):
            raise HysteresisError("thresholds must start at 0 and increase strictly")
        lo, hi = float(self.rate_range[0]), float(self.rate_range[1])
        if not lo <= hi:
            raise HysteresisError("rate_range must be (lo, hi) with lo <= hi")
        self.rate_range = (lo, hi)
        self.center = float(self.center)
        self.rate_tau_s = float(self.rate_tau_s)
        if self.rate_tau_s < 0:
            raise HysteresisError("rate_tau_s must be >= 0")

    @classmethod
    def classical(cls, thresholds: ArrayLike, weights: ArrayLike, center: float = 0.0) -> RateDependentPI:
        """The classical PI model (2) with static weights w."""
        w = _array(weights, "weights")
        return cls(_array(thresholds, "thresholds"), w, np.zeros_like(w), center)

    @property
    def n(self) -> int:
        """Number of operators."""
        return int(self.thresholds.size)

    @property
    def is_rate_dependent(self) -> bool:
        """True when some k_i ≠ 0."""
        return bool(np.any(self.k != 0.0))

    def weights(self, rate: float) -> FloatArray:
        """Dynamic weights w = k·ẋ + b (3) at ``rate`` (clamped to ``rate_range``)."""
        lo, hi = self.rate_range
        return self.b + self.k * min(max(rate, lo), hi)

    def check_invertible(self) -> None:
        """Raise :class:`NotInvertibleError` unless every cumulative weight W_i = Σ_{j≤i} w_j is positive
        over the whole rate range (W is linear in the rate, so checking both ends suffices)."""
        for rate in self.rate_range:
            W = np.cumsum(self.weights(rate))
            bad = np.flatnonzero(~(W > 0))
            if bad.size:
                i = int(bad[0])
                raise NotInvertibleError(
                    f"cumulative weight W_{i} = {W[i]:.6g} at rate {rate:g} is not positive; "
                    "the inverse (27)-(29) needs every W_i > 0"
                )

    def simulate(self, t_s: ArrayLike, x: ArrayLike) -> FloatArray:
        """Batch output over a whole signal from the virgin state."""
        t = _array(t_s, "t_s")
        xx = _array(x, "x")
        out = np.empty_like(xx)
        y = np.zeros(self.n)
        lo, hi = self.rate_range
        rdpi_batch(self.thresholds, self.b, self.k, self.center, self.rate_tau_s, lo, hi, y, t, xx, out)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON parameters (exact: floats survive a JSON round trip)."""
        return {
            "thresholds": self.thresholds.tolist(),
            "b": self.b.tolist(),
            "k": self.k.tolist(),
            "center": self.center,
            "rate_tau_s": self.rate_tau_s,
            "rate_range": list(self.rate_range),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RateDependentPI:
        """Inverse of :meth:`to_dict`."""
        rr = d.get("rate_range", (0.0, 0.0))
        return cls(
            np.asarray(d["thresholds"], dtype=float),
            np.asarray(d["b"], dtype=float),
            np.asarray(d["k"], dtype=float),
            float(d.get("center", 0.0)),
            float(d.get("rate_tau_s", 0.0)),
            (float(rr[0]), float(rr[1])),
        )


def inverse_parameters(thresholds: ArrayLike, weights: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Thresholds r' (28) and weights w' (29) of the inverse PI for static weights w.

    r'_i = Σ_{j≤i} w_j (r_i − r_j);  w'_0 = 1/w_0,  w'_i = −w_i / (Σ_{j≤i} w_j · Σ_{j<i} w_j).
    Raises :class:`NotInvertibleError` when a cumulative weight is not positive.
    """
    r = _array(thresholds, "thresholds")
    w = _array(weights, "weights")
    W = np.cumsum(w)
    bad = np.flatnonzero(~(W > 0))
    if bad.size:
        raise NotInvertibleError(f"cumulative weight W_{int(bad[0])} = {W[bad[0]]:.6g} is not positive")
    r_inv = W * r - np.cumsum(w * r)
    w_inv = np.empty_like(w)
    w_inv[0] = 1.0 / w[0]
    w_inv[1:] = -w[1:] / (W[1:] * W[:-1])
    return r_inv, w_inv
