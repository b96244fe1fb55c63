"""The output operator S that gives the PI family the asymmetric loops real stacks have.

The classical PI model (2) produces loops that are point-symmetric about their centre; measured piezo
loops are not (the branches bend differently near the two ends). Following Kuhnen's modified PI
approach, the H1 output h passes through a memoryless superposition of one-sided dead-zone operators,
z = S(h). S is piecewise linear with breakpoints β_j and segment slopes σ_j, S(0) = 0.

Why this choice: (a) S keeps the model linear in the PI weights for a fixed S, so least squares still
does the heavy lifting; (b) parametrising S by its segment slopes makes "S invertible" a simple bound
σ_j > 0 that bounded least squares can keep; (c) its inverse is exact and closed-form (another piecewise
linear map), so the model's inverse stays exact: u = H1⁻¹[S⁻¹(z)], with H1⁻¹ from (27)–(29).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtloop.hysteresis.errors import HysteresisError, NotInvertibleError
from rtloop.hysteresis.kernels import deadzone_eval, deadzone_inverse

FloatArray = NDArray[np.float64]


@dataclass
class DeadZoneOutput:
    """S(h) = ∫₀ʰ σ(η) dη: ``breakpoints`` β (µm, increasing, m of them), ``slopes`` σ (m + 1 values)."""

    breakpoints: FloatArray
    slopes: FloatArray

    def __post_init__(self) -> None:
        self.breakpoints = np.ascontiguousarray(self.breakpoints, dtype=float).reshape(-1)
        self.slopes = np.ascontiguousarray(self.slopes, dtype=float).reshape(-1)
        if self.slopes.size != self.breakpoints.size + 1:
            raise HysteresisError("an output operator needs one more slope than breakpoints")
        if not (np.all(np.isfinite(self.breakpoints)) and np.all(np.isfinite(self.slopes))):
            raise HysteresisError("output operator parameters must be finite")
        if np.any(np.diff(self.breakpoints) <= 0):
            raise HysteresisError("output operator breakpoints must increase strictly")

    @classmethod
    def identity(cls) -> DeadZoneOutput:
        """S(h) = h."""
        return cls(np.zeros(0), np.ones(1))

    @property
    def is_identity(self) -> bool:
        """True when S(h) = h."""
        return self.breakpoints.size == 0 and self.slopes[0] == 1.0

    def check_invertible(self) -> None:
        """Raise :class:`NotInvertibleError` unless every slope is positive."""
        bad = np.flatnonzero(~(self.slopes > 0))
        if bad.size:
            raise NotInvertibleError(
                f"output operator slope σ_{int(bad[0])} = {self.slopes[bad[0]]:.6g} is not positive"
            )

    def values_at_breakpoints(self) -> FloatArray:
        """S(β_j)."""
        return np.array([deadzone_eval(self.breakpoints, self.slopes, float(b)) for b in self.breakpoints])

    def __call__(self, h: ArrayLike) -> FloatArray:
        hh = np.atleast_1d(np.asarray(h, dtype=float))
        return np.array([deadzone_eval(self.breakpoints, self.slopes, float(x)) for x in hh])

    def inverse(self, z: ArrayLike) -> FloatArray:
        """S⁻¹(z), exact."""
        self.check_invertible()
        sb = self.values_at_breakpoints()
        zz = np.atleast_1d(np.asarray(z, dtype=float))
        return np.array([deadzone_inverse(self.breakpoints, self.slopes, sb, float(x)) for x in zz])

    def basis(self, h: ArrayLike) -> FloatArray:
        """Φ[t, j] = signed length of [0, h_t] inside segment j, so S(h) = Φ·σ (linear in σ)."""
        hh = np.asarray(h, dtype=float).reshape(-1)
        edges = np.r_[-np.inf, self.breakpoints, np.inf]
        lo = np.minimum(hh, 0.0)[:, None]
        hi = np.maximum(hh, 0.0)[:, None]
        left = np.maximum(edges[:-1][None, :], lo)
        right = np.minimum(edges[1:][None, :], hi)
        length = np.clip(right - left, 0.0, None)
        return np.where(hh[:, None] >= 0, length, -length)

    def to_dict(self) -> dict[str, Any]:
        return {"breakpoints": self.breakpoints.tolist(), "slopes": self.slopes.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DeadZoneOutput:
        return cls(np.asarray(d["breakpoints"], dtype=float), np.asarray(d["slopes"], dtype=float))
