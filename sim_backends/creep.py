"""The creep block: slow growth of the free strain after a change (``creep``) and thermal drift
(``thermal_drift``), z_c = z + Σ a·m_i + drift.

- ``creep``: modes m_i low-pass z with log-spaced time constants τ_i (exact zero-order-hold update
  m ← e_i·m + (1 − e_i)·z, e_i = e^(−h/τ_i)), equal weights a = γ·log₁₀(τ_max/τ_min)/(n − 1): a step of
  z grows by about γ·z per decade of time between τ_min and τ_max (PI's "about 1 % per time decade");
- ``thermal_drift``: drift(t) = rate·τ·(1 − e^(−t/τ)) from reset, independent of the input, updated exactly
  per internal step.

Parameters P (``NP`` from ``p0``): creep on, n, e_1..e_8, a_1..a_8, drift on, rate·τ (µm), e_drift.
State S (``NS`` from ``s0``): m_1..m_8 (µm), drift (µm).
"""

from __future__ import annotations

import math

import numpy as np

from sim_backends.config import CreepParams, PlantConfig, ThermalDriftParams
from sim_backends.discrete import (
    Block,
    FloatArray,
    IntArray,
    check_signal,
    kernel,
)

MAX_MODES = 8
NP = 2 + 2 * MAX_MODES + 3
NS = MAX_MODES + 1


@kernel
def creep_reset(p: FloatArray, p0: int, s: FloatArray, s0: int, z_um: float) -> float:
    """At rest with strain ``z_um`` held for ever, no drift yet; returns z_c (µm)."""
    zc = z_um
    n = int(p[p0 + 1])
    for i in range(MAX_MODES):
        s[s0 + i] = z_um if i < n else 0.0
        if i < n:
            zc += p[p0 + 2 + MAX_MODES + i] * z_um
    s[s0 + MAX_MODES] = 0.0
    return zc


@kernel
def creep_substep(p: FloatArray, p0: int, s: FloatArray, s0: int, z_um: float) -> float:
    """One internal step with strain ``z_um`` held; returns z_c (µm)."""
    zc = z_um
    if p[p0] != 0.0:
        n = int(p[p0 + 1])
        for i in range(n):
            e = p[p0 + 2 + i]
            m = e * s[s0 + i] + (1.0 - e) * z_um
            s[s0 + i] = m
            zc += p[p0 + 2 + MAX_MODES + i] * m
    q = p0 + 2 + 2 * MAX_MODES
    if p[q] != 0.0:
        a = p[q + 1]
        d = a + (s[s0 + MAX_MODES] - a) * p[q + 2]
        s[s0 + MAX_MODES] = d
        zc += d
    return zc


@kernel
def _creep_advance(p: FloatArray, s: FloatArray, z_um: float, zc_um: float, n: int) -> float:
    for _ in range(n):
        zc_um = creep_substep(p, 0, s, 0, z_um)
    return zc_um


@kernel
def _creep_run(p: FloatArray, s: FloatArray, z: FloatArray, counts: IntArray, out: FloatArray) -> None:
    out[0] = creep_reset(p, 0, s, 0, 0.0)
    for j in range(1, z.shape[0]):
        v = out[j - 1]
        for _ in range(counts[j - 1]):
            v = creep_substep(p, 0, s, 0, z[j - 1])
        out[j] = v


class Creep(Block):
    """The creep-and-drift block on its own (streaming ``step``, batch ``simulate``) and its packing into
    the fused plant kernel."""

    NP = NP
    NS = NS

    def __init__(
        self, creep: CreepParams, drift: ThermalDriftParams, internal_step_s: float, *, at_rest: bool = True
    ) -> None:
        self.creep, self.drift = creep, drift
        self._start(internal_step_s)
        self._zc = 0.0
        if at_rest:
            self.reset()

    @classmethod
    def from_config(cls, config: PlantConfig, *, at_rest: bool = True) -> Creep:
        """The creep block of a ``[plant]`` section (``at_rest``: see
        :class:`~sim_backends.discrete.Block`)."""
        return cls(config.creep, config.thermal_drift, config.internal_step_s, at_rest=at_rest)

    def taus_s(self) -> FloatArray:
        """The modes' time constants τ_i (s), log-spaced from tau_min_s to tau_max_s."""
        c = self.creep
        return np.geomspace(c.tau_min_s, c.tau_max_s, c.n_modes)

    def weight(self) -> float:
        """The weight a of every mode: γ·log₁₀(τ_max/τ_min)/(n − 1)."""
        c = self.creep
        return c.gamma_per_decade * math.log10(c.tau_max_s / c.tau_min_s) / (c.n_modes - 1)

    def pack(self, p: FloatArray, p0: int) -> None:
        """Write the parameters into ``p[p0 : p0 + NP]``."""
        p[p0 : p0 + NP] = 0.0
        if self.creep.enabled:
            taus = self.taus_s()
            p[p0] = 1.0
            p[p0 + 1] = len(taus)
            p[p0 + 2 : p0 + 2 + len(taus)] = np.exp(-self.h_s / taus)
            p[p0 + 2 + MAX_MODES : p0 + 2 + MAX_MODES + len(taus)] = self.weight()
        q = p0 + 2 + 2 * MAX_MODES
        if self.drift.enabled:
            p[q] = 1.0
            p[q + 1] = self.drift.rate_um_per_s * self.drift.tau_s
            p[q + 2] = math.exp(-self.h_s / self.drift.tau_s)

    def reset(self, z_um: float = 0.0) -> None:
        """At rest with ``z_um`` held for ever, time 0."""
        self._zc = float(creep_reset(self._p, 0, self._s, 0, float(z_um)))
        self._clock.reset()

    def step(self, z_um: float, dt_s: float) -> float:
        """Advance ``dt_s`` with ``z_um`` held; z_c at the end (µm)."""
        n = self._clock.advance(dt_s)
        self._zc = float(_creep_advance(self._p, self._s, float(z_um), self._zc, n))
        return self._zc

    def simulate(self, t_s: FloatArray, z_um: FloatArray) -> FloatArray:
        """z_c at each t from rest at 0 (z[k] held from t[k] to t[k+1]) (µm)."""
        t, z = check_signal(t_s, z_um)
        self.reset()
        out = np.empty_like(t)
        _creep_run(self._p, self._s, z, self._counts(t), out)
        return out
