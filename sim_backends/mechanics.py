"""The mechanics block: the stack's tip displacement x (µm) and the load F (N) on it.

The paper's (13)–(15), m·ẍ = F_z − F with F_z = k_s·z, plus the damping of a real stack, and the loading
actuator of (34) (``[plant.load_actuator]``):

    m·ẍ = k_s·(z − x) − c·ẋ − F,      F = preload + (x_l − x_a)·k_l,  x_a = −x

(SI in the code: x in µm, so m·ẍ·1e-6 N). F is compressive-positive and reduces x; the load stack of free
stroke x_l is pushed back by the tested stack's extension, x_a = −x. With a recorded load replayed instead
(``Plant.simulate(load_n=...)``) F is that force. The block is fed the part of the force that does not
depend on x, q = k_l·x_l (actuator) or q = F (replay), so the x-dependent part k_l·x is a stiffness:
K = k_s + k_l (actuator) or k_s.

- quasi-static (no ``resonance``): x = (k_s·z − q)/K, i.e. F = (z − x)·k_s + preload — (34) on the stack;
- ``resonance``: ẍ = ω²·(z − (K/k_s)·x − q/k_s) − 2ζω·ẋ with ω = 2π·f_res_hz of the stack alone,
  discretised once for the internal step (zero-order hold on z and q).

Parameters P (``NP`` from ``p0``): resonance on, k_s, actuator mode, k_l, preload, A_d and B_d without the
load path (4 + 4), with it (4 + 4). State S (``NS`` from ``s0``): x (µm), ẋ (µm/s), F (N).
"""

from __future__ import annotations

import math

import numpy as np

from sim_backends.config import LoadActuatorParams, MechanicsParams, PlantConfig, ResonanceParams
from sim_backends.discrete import (
    Block,
    FloatArray,
    IntArray,
    check_signal,
    kernel,
    zoh,
)

NP = 21
NS = 3


@kernel
def mech_reset(p: FloatArray, p0: int, s: FloatArray, s0: int, z_um: float, q_n: float) -> float:
    """At rest (static equilibrium) with ``z_um`` and ``q_n`` applied; returns x (µm)."""
    act = p[p0 + 2] != 0.0
    kl = p[p0 + 3] if act else 0.0
    ks = p[p0 + 1]
    x = (ks * z_um - q_n) / (ks + kl)
    s[s0] = x
    s[s0 + 1] = 0.0
    s[s0 + 2] = p[p0 + 4] + q_n + kl * x if act else q_n
    return x


@kernel
def mech_substep(p: FloatArray, p0: int, s: FloatArray, s0: int, z_um: float, q_n: float) -> float:
    """One internal step with ``z_um`` and ``q_n`` held; returns x (µm); the load is left in s[s0 + 2]."""
    act = p[p0 + 2] != 0.0
    kl = p[p0 + 3] if act else 0.0
    ks = p[p0 + 1]
    if p[p0] != 0.0:
        b = p0 + 13 if act else p0 + 5
        x0 = s[s0]
        v0 = s[s0 + 1]
        x = p[b] * x0 + p[b + 1] * v0 + p[b + 4] * z_um + p[b + 5] * q_n
        s[s0 + 1] = p[b + 2] * x0 + p[b + 3] * v0 + p[b + 6] * z_um + p[b + 7] * q_n
    else:
        x = (ks * z_um - q_n) / (ks + kl)
    s[s0] = x
    s[s0 + 2] = p[p0 + 4] + q_n + kl * x if act else q_n
    return x


@kernel
def _mech_advance(p: FloatArray, s: FloatArray, z_um: float, q_n: float, n: int) -> float:
    for _ in range(n):
        mech_substep(p, 0, s, 0, z_um, q_n)
    return s[0]


@kernel
def _mech_run(
    p: FloatArray,
    s: FloatArray,
    z: FloatArray,
    q: FloatArray,
    counts: IntArray,
    x_out: FloatArray,
    f_out: FloatArray,
) -> None:
    x_out[0] = s[0]
    f_out[0] = s[2]
    for j in range(1, z.shape[0]):
        for _ in range(counts[j - 1]):
            mech_substep(p, 0, s, 0, z[j - 1], q[j - 1])
        x_out[j] = s[0]
        f_out[j] = s[2]


class Mechanics(Block):
    """The mechanics block on its own (streaming ``step``, batch ``simulate``) and its packing into the
    fused plant kernel."""

    NP = NP
    NS = NS

    def __init__(
        self,
        base: MechanicsParams,
        resonance: ResonanceParams,
        load_actuator: LoadActuatorParams,
        internal_step_s: float,
        *,
        at_rest: bool = True,
    ) -> None:
        self.base, self.resonance, self.load_actuator = base, resonance, load_actuator
        self._start(internal_step_s)
        if at_rest:
            self.reset()

    @classmethod
    def from_config(cls, config: PlantConfig, *, at_rest: bool = True) -> Mechanics:
        """The mechanics of a ``[plant]`` section (``at_rest``: see :class:`~sim_backends.discrete.Block`)."""
        c = config
        return cls(c.mechanics, c.resonance, c.load_actuator, c.internal_step_s, at_rest=at_rest)

    @property
    def mass_kg(self) -> float:
        """The effective mass m = k_s/(2π f_res)² (kg) (k_s in N/m)."""
        w = 2.0 * math.pi * self.resonance.f_res_hz
        return self.base.k_s_n_per_um * 1e6 / (w * w)

    def resonance_hz(self, with_load_path: bool) -> float:
        """The undamped first resonance (Hz), with the load path's stiffness in parallel or without."""
        k = self.base.k_s_n_per_um
        kl = self.load_actuator.k_l_n_per_um if with_load_path else 0.0
        return self.resonance.f_res_hz * math.sqrt((k + kl) / k)

    def pack(self, p: FloatArray, p0: int) -> None:
        """Write the parameters into ``p[p0 : p0 + NP]`` (actuator mode when the load actuator is on)."""
        p[p0 : p0 + NP] = 0.0
        ks = self.base.k_s_n_per_um
        kl = self.load_actuator.k_l_n_per_um
        p[p0 + 1] = ks
        p[p0 + 2] = 1.0 if self.load_actuator.enabled else 0.0
        p[p0 + 3] = kl
        p[p0 + 4] = self.load_actuator.preload_n
        if self.resonance.enabled:
            p[p0] = 1.0
            w = 2.0 * math.pi * self.resonance.f_res_hz
            zeta = self.resonance.damping_ratio
            for k_total, at in ((ks, p0 + 5), (ks + kl, p0 + 13)):
                a = np.array([[0.0, 1.0], [-w * w * k_total / ks, -2.0 * zeta * w]])
                b = np.array([[0.0, 0.0], [w * w, -w * w / ks]])
                ad, bd = zoh(a, b, self.h_s)
                p[at : at + 4] = ad.ravel()
                p[at + 4 : at + 8] = bd.ravel()

    def reset(self, z_um: float = 0.0, q_n: float = 0.0) -> None:
        """Static equilibrium with ``z_um`` and ``q_n``, time 0."""
        mech_reset(self._p, 0, self._s, 0, float(z_um), float(q_n))
        self._clock.reset()

    def load_input_n(self, x_l_um: float = 0.0, f_n: float | None = None) -> float:
        """q, the x-independent force (N): ``f_n`` when given (a replayed load, which also switches the
        block to replay mode), else k_l·x_l of the load actuator, else 0."""
        if f_n is not None:
            self._p[2] = 0.0
            return float(f_n)
        self._p[2] = 1.0 if self.load_actuator.enabled else 0.0
        return self.load_actuator.k_l_n_per_um * float(x_l_um) if self.load_actuator.enabled else 0.0

    @property
    def x_um(self) -> float:
        """The latest displacement (µm)."""
        return float(self._s[0])

    @property
    def f_n(self) -> float:
        """The latest load on the stack (N)."""
        return float(self._s[2])

    def step(self, z_um: float, dt_s: float, x_l_um: float = 0.0, f_n: float | None = None) -> float:
        """Advance ``dt_s`` with the free strain ``z_um`` and the load actuator's free stroke ``x_l_um``
        (or a replayed load ``f_n``) held; x at the end (µm)."""
        q = self.load_input_n(x_l_um, f_n)
        return float(_mech_advance(self._p, self._s, float(z_um), q, self._clock.advance(dt_s)))

    def simulate(
        self,
        t_s: FloatArray,
        z_um: FloatArray,
        x_l_um: FloatArray | None = None,
        f_n: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """(x (µm), F (N)) at each t from equilibrium at rest (inputs held from t[k] to t[k+1])."""
        t, z = check_signal(t_s, z_um)
        if f_n is not None:
            q = check_signal(t, f_n)[1].copy()
            self.load_input_n(0.0, 0.0)
        else:
            xl = np.zeros_like(t) if x_l_um is None else check_signal(t, x_l_um)[1]
            scale = self.load_input_n(1.0)
            q = scale * xl
        self.reset(0.0, float(q[0]))
        x_out = np.empty_like(t)
        f_out = np.empty_like(t)
        _mech_run(self._p, self._s, z, q, self._counts(t), x_out, f_out)
        return x_out, f_out
