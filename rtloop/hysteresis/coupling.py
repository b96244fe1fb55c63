"""The cross-coupling term Λ[u, F] (9): a one-hidden-layer back-propagation network.

Λ[u, F] = λ·( f( Σ_i w_i f(w1_i ū + w2_i F̄ + b_i) + b ) − ½ ),   f(a) = 1 / (1 + e^(−a)),

exactly the paper's structure (sigmoid hidden layer of width n, sigmoid output), with the inputs
normalised (ū = (u − u_c)/u_s, F̄ = (F − F_c)/F_s) and the output's (0, 1) range mapped to (−λ/2, λ/2) µm
by the fixed scale λ, chosen at identification from the residual it is trained on. The paper's (9) leaves
the output in (0, 1); a displacement needs a unit and a sign.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtloop.hysteresis.errors import HysteresisError

FloatArray = NDArray[np.float64]


def sigmoid(a: FloatArray) -> FloatArray:
    """f(a) = 1 / (1 + e^(−a)), computed without overflow."""
    out = np.empty_like(a)
    pos = a >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-a[pos]))
    e = np.exp(a[~pos])
    out[~pos] = e / (1.0 + e)
    return out


@dataclass
class CouplingNetwork:
    """Λ[u, F] (9). ``w1``, ``w2``, ``bh``, ``wo``: one entry per hidden unit; ``bo``: output bias;
    ``u_center``/``u_scale`` (V), ``f_center``/``f_scale`` (N) normalise inputs; ``out_scale_um`` is λ."""

    w1: FloatArray
    w2: FloatArray
    bh: FloatArray
    wo: FloatArray
    bo: float
    u_center: float
    u_scale: float
    f_center: float
    f_scale: float
    out_scale_um: float

    def __post_init__(self) -> None:
        for name in ("w1", "w2", "bh", "wo"):
            a = np.ascontiguousarray(getattr(self, name), dtype=float).reshape(-1)
            if not np.all(np.isfinite(a)):
                raise HysteresisError(f"coupling network {name} must be finite")
            setattr(self, name, a)
        h = self.w1.size
        if h == 0 or not (self.w2.size == self.bh.size == self.wo.size == h):
            raise HysteresisError("coupling network arrays need one entry per hidden unit")
        if not (self.u_scale > 0 and self.f_scale > 0):
            raise HysteresisError("coupling network input scales must be > 0")
        for name in ("bo", "u_center", "u_scale", "f_center", "f_scale", "out_scale_um"):
            setattr(self, name, float(getattr(self, name)))

    @property
    def hidden(self) -> int:
        """Width n of the hidden layer."""
        return int(self.w1.size)

    def theta(self) -> FloatArray:
        """Trainable parameters as one vector (w1, w2, bh, wo, bo)."""
        return np.r_[self.w1, self.w2, self.bh, self.wo, self.bo]

    def with_theta(self, theta: ArrayLike) -> CouplingNetwork:
        """A copy with the trainable parameters replaced."""
        th = np.asarray(theta, dtype=float)
        h = self.hidden
        return CouplingNetwork(
            th[:h],
            th[h : 2 * h],
            th[2 * h : 3 * h],
            th[3 * h : 4 * h],
            float(th[4 * h]),
            self.u_center,
            self.u_scale,
            self.f_center,
            self.f_scale,
            self.out_scale_um,
        )

    def __call__(self, u: ArrayLike, f: ArrayLike) -> FloatArray:
        return self.forward_and_gradient(u, f)[0]

    def forward_and_gradient(
        self, u: ArrayLike, f: ArrayLike, want_gradient: bool = False
    ) -> tuple[FloatArray, FloatArray | None]:
        """Λ over arrays u (V), F (N); with ``want_gradient`` also ∂Λ/∂θ (N × len(θ)) by back-propagation."""
        ub = (np.asarray(u, dtype=float).reshape(-1) - self.u_center) / self.u_scale
        fb = (np.asarray(f, dtype=float).reshape(-1) - self.f_center) / self.f_scale
        a = ub[:, None] * self.w1[None, :] + fb[:, None] * self.w2[None, :] + self.bh[None, :]
        hid = sigmoid(a)
        o = hid @ self.wo + self.bo
        so = sigmoid(o)
        lam = self.out_scale_um * (so - 0.5)
        if not want_gradient:
            return lam, None
        d_o = self.out_scale_um * so * (1.0 - so)  # ∂Λ/∂o
        d_a = d_o[:, None] * self.wo[None, :] * hid * (1.0 - hid)  # ∂Λ/∂a_i
        grad = np.concatenate(
            [d_a * ub[:, None], d_a * fb[:, None], d_a, d_o[:, None] * hid, d_o[:, None]], axis=1
        )
        return lam, grad

    def to_dict(self) -> dict[str, Any]:
        return {
            "w1": self.w1.tolist(),
            "w2": self.w2.tolist(),
            "bh": self.bh.tolist(),
            "wo": self.wo.tolist(),
            "bo": self.bo,
            "u_center": self.u_center,
            "u_scale": self.u_scale,
            "f_center": self.f_center,
            "f_scale": self.f_scale,
            "out_scale_um": self.out_scale_um,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CouplingNetwork:
        return cls(
            np.asarray(d["w1"], dtype=float),
            np.asarray(d["w2"], dtype=float),
            np.asarray(d["bh"], dtype=float),
            np.asarray(d["wo"], dtype=float),
            float(d["bo"]),
            float(d["u_center"]),
            float(d["u_scale"]),
            float(d["f_center"]),
            float(d["f_scale"]),
            float(d["out_scale_um"]),
        )
