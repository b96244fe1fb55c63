"""The classical PI model (2) and the rate-dependent PI model (3)–(4).

``RateDependentPI`` holds thresholds r_i and the dynamic weights w_i = k_i·ẋ + q_i·|ẋ| + b_i: the paper's
(3) is the case q = 0; with k = q = 0 it is the classical PI model (2). It serves as the voltage branch
H1[u] (7) and as the load branch H2[F] (8) (there the paper names the slopes m and the offsets c).

Why the |ẋ| term: the loops of a real stack widen with the drive frequency whichever way the input moves.
A weight linear in the signed rate (3) makes the rising and falling branches differ by a term odd in ẋ,
which cannot widen the loop on both branches at once; on the simulated bench's rate-dependent Bouc–Wen
stage a 16-operator RDPI fitted to a 2–110 Hz sweep left 1.04 µm RMS with (3), 0.40 µm with |ẋ| and
0.29 µm with both. The weights stay piecewise linear in ẋ (knot at 0), so invertibility is still checked
exactly at three rates: the two ends of the rate range and zero.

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
    """Σ_i (k_i·ẋ + q_i·|ẋ| + b_i)·F_{r_i}[x − center] — (4); (2) when k = q = 0.

    ``thresholds`` r (input units, r_0 = 0, increasing), ``b`` (output units per input unit), ``k`` and
    ``q`` (per input unit per input-unit/s), ``center`` (input units), ``rate_tau_s`` (s), ``rate_range``
    (lo, hi) of the rate (input units/s).
    """

    thresholds: FloatArray
    b: FloatArray
    k: FloatArray
    center: float = 0.0
    rate_tau_s: float = 0.0
    rate_range: tuple[float, float] = (0.0, 0.0)
    q: FloatArray | None = None

    def __post_init__(self) -> None:
        self.thresholds = _array(self.thresholds, "thresholds")
        self.b = _array(self.b, "b")
        self.k = _array(self.k, "k")
        n = self.thresholds.size
        self.q = np.zeros(n) if self.q is None else _array(self.q, "q")
        if n == 0:
            raise HysteresisError("a PI model needs at least one operator")
        if self.b.size != n or self.k.size != n or self.q.size != n:
            raise HysteresisError(f"b, k and q need one entry per threshold ({n})")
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
        """True when some k_i or q_i ≠ 0."""
        assert self.q is not None
        return bool(np.any(self.k != 0.0) or np.any(self.q != 0.0))

    def weights(self, rate: float) -> FloatArray:
        """Dynamic weights w = k·ẋ + q·|ẋ| + b (3) at ``rate`` (clamped to ``rate_range``)."""
        lo, hi = self.rate_range
        r = min(max(rate, lo), hi)
        assert self.q is not None
        return self.b + self.k * r + self.q * abs(r)

    def check_invertible(self) -> None:
        """Raise :class:`NotInvertibleError` unless every cumulative weight W_i = Σ_{j≤i} w_j is positive
        over the whole rate range (W is piecewise linear in the rate with a knot at 0, so checking both
        ends and zero suffices)."""
        lo, hi = self.rate_range
        for rate in (lo, hi) + ((0.0,) if lo < 0.0 < hi else ()):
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
        assert self.q is not None
        rdpi_batch(
            self.thresholds, self.b, self.k, self.q, self.center, self.rate_tau_s, lo, hi, y, t, xx, out
        )
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON parameters (exact: floats survive a JSON round trip)."""
        return {
            "thresholds": self.thresholds.tolist(),
            "b": self.b.tolist(),
            "k": self.k.tolist(),
            "q": self.q.tolist() if self.q is not None else None,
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
            np.asarray(d["q"], dtype=float) if d.get("q") is not None else None,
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
