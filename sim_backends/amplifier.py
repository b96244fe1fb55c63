"""The amplifier block: gain error and rails, small-signal bandwidth, slew limit (I_max / C).

u_stack = rails(slew(lowpass(rails(gain_ratio · u))))

- gain and rails (always): the stack voltage the amplifier actually delivers for a commanded u (V);
- ``amplifier_lowpass``: ω²/(s² + 2ζωs + ω²), discretised once for the internal step (zero-order hold);
- ``amplifier_slew``: |du_stack/dt| ≤ I_max / C, the current limit into the stack capacitance.

Parameters P (``NP`` floats from ``p0``): gain, u_min, u_max, lowpass on, A_d (4), B_d (2), slew on,
largest change per internal step (V). State S (``NS`` from ``s0``): low-pass state (2), output (V).
"""

from __future__ import annotations

import math

import numpy as np

from sim_backends.config import (
    AmplifierLowpassParams,
    AmplifierParams,
    AmplifierSlewParams,
    PlantConfig,
)
from sim_backends.discrete import (
    Block,
    FloatArray,
    IntArray,
    check_signal,
    kernel,
    zoh,
)

NP = 12
NS = 3


@kernel(internal=True)
def amp_target(p: FloatArray, p0: int, u_v: float) -> float:
    """gain_ratio · u clamped to the rails (V); a nan command is taken as 0 V."""
    v = p[p0] * u_v if u_v == u_v else 0.0
    if v < p[p0 + 1]:
        v = p[p0 + 1]
    elif v > p[p0 + 2]:
        v = p[p0 + 2]
    return v


@kernel
def amp_reset(p: FloatArray, p0: int, s: FloatArray, s0: int, u_v: float) -> float:
    """At rest with ``u_v`` applied for ever; returns the stack voltage (V)."""
    v = amp_target(p, p0, u_v)
    s[s0] = v
    s[s0 + 1] = 0.0
    s[s0 + 2] = v
    return v


@kernel(internal=True)
def amp_substep(p: FloatArray, p0: int, s: FloatArray, s0: int, u_v: float) -> float:
    """One internal step with ``u_v`` held; returns the stack voltage at its end (V)."""
    v = amp_target(p, p0, u_v)
    if p[p0 + 3] != 0.0:
        y0 = s[s0]
        y1 = s[s0 + 1]
        s[s0] = p[p0 + 4] * y0 + p[p0 + 5] * y1 + p[p0 + 8] * v
        s[s0 + 1] = p[p0 + 6] * y0 + p[p0 + 7] * y1 + p[p0 + 9] * v
        v = s[s0]
    if p[p0 + 10] != 0.0:
        o = s[s0 + 2]
        dv = v - o
        st = p[p0 + 11]
        if dv > st:
            dv = st
        elif dv < -st:
            dv = -st
        v = o + dv
    if v < p[p0 + 1]:  # a low-pass overshoot cannot pass the rails either
        v = p[p0 + 1]
    elif v > p[p0 + 2]:
        v = p[p0 + 2]
    s[s0 + 2] = v
    return v


@kernel
def _amp_advance(p: FloatArray, s: FloatArray, u_v: float, n: int) -> float:
    for _ in range(n):
        amp_substep(p, 0, s, 0, u_v)
    return s[2]


@kernel
def _amp_run(p: FloatArray, s: FloatArray, u_v: FloatArray, counts: IntArray, out: FloatArray) -> None:
    out[0] = s[2]
    for j in range(1, u_v.shape[0]):
        for _ in range(counts[j - 1]):
            amp_substep(p, 0, s, 0, u_v[j - 1])
        out[j] = s[2]


class Amplifier(Block):
    """The amplifier block on its own (streaming ``step`` and batch ``simulate``) and its packing into the
    fused plant kernel."""

    NP = NP
    NS = NS

    def __init__(
        self,
        base: AmplifierParams,
        lowpass: AmplifierLowpassParams,
        slew: AmplifierSlewParams,
        internal_step_s: float,
        *,
        at_rest: bool = True,
    ) -> None:
        self.base, self.lowpass, self.slew = base, lowpass, slew
        self._start(internal_step_s)
        if at_rest:
            self.reset()

    @classmethod
    def from_config(cls, config: PlantConfig, *, at_rest: bool = True) -> Amplifier:
        """The amplifier of a ``[plant]`` section (``at_rest``: see :class:`~sim_backends.discrete.Block`)."""
        c = config
        return cls(c.amplifier, c.amplifier_lowpass, c.amplifier_slew, c.internal_step_s, at_rest=at_rest)

    @property
    def range_v(self) -> tuple[float, float]:
        """Output range (V)."""
        return (self.base.u_min_v, self.base.u_max_v)

    def pack(self, p: FloatArray, p0: int) -> None:
        """Write the parameters into ``p[p0 : p0 + NP]``."""
        p[p0 : p0 + NP] = 0.0
        p[p0] = self.base.gain_ratio
        p[p0 + 1] = self.base.u_min_v
        p[p0 + 2] = self.base.u_max_v
        if self.lowpass.enabled:
            w = 2.0 * math.pi * self.lowpass.bandwidth_hz
            z = self.lowpass.damping_ratio
            ad, bd = zoh(np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]]), np.array([0.0, w * w]), self.h_s)
            p[p0 + 3] = 1.0
            p[p0 + 4 : p0 + 8] = ad.ravel()
            p[p0 + 8 : p0 + 10] = bd.ravel()
        if self.slew.enabled:
            p[p0 + 10] = 1.0
            p[p0 + 11] = self.slew.slew_v_per_s * self.h_s

    def reset(self, u_v: float = 0.0) -> None:
        """At rest with ``u_v`` applied, time 0."""
        amp_reset(self._p, 0, self._s, 0, float(u_v))
        self._clock.reset()

    @property
    def u_stack_v(self) -> float:
        """The latest stack voltage (V)."""
        return float(self._s[2])

    def step(self, u_v: float, dt_s: float) -> float:
        """Advance ``dt_s`` with ``u_v`` held; the stack voltage at the end (V)."""
        return float(_amp_advance(self._p, self._s, float(u_v), self._clock.advance(dt_s)))

    def simulate(self, t_s: FloatArray, u_v: FloatArray) -> FloatArray:
        """Stack voltage at each t from reset (u[k] held from t[k] to t[k+1]) (V)."""
        t, u = check_signal(t_s, u_v)
        self.reset()
        out = np.empty_like(t)
        _amp_run(self._p, self._s, u, self._counts(t), out)
        return out
