"""The hysteresis block: the stack's free strain z (µm) from its voltage u (V) and load F (N).

Two structurally different families (``[plant.hysteresis] kind``):

- ``bouc_wen`` (default rig): z_u = d·u + d₂·u² − h, ḣ = α·d·u̇ − β·|u̇|·h − γ·u̇·|h|, integrated exactly for
  the voltage travelled in each internal step (while the signs of u̇ and h hold, h follows
  h∞ + (h₀ − h∞)·e^(−λ·|Δu|) with λ = β ± γ, split where h crosses zero), so it is exact for any step size;
- ``crpi``: the paper's CRPI family (1)–(10) from ``rtloop.hysteresis`` (a model file or inline
  parameters), stepped by its own kernel ``crpi_step`` once per internal step with dt = h. Its rate
  estimate (a filtered backward difference) then sees the stack voltage as the amplifier delivers it: a
  staircase at the loop's rate unless ``amplifier_lowpass`` smooths it; the model's ``rate_tau_s``
  averages the staircase's rate over the tick.

Two effects act here, the same way for either family (``sim_backends.config`` has their equations):
``rate_dependence`` (a rate-weighted play operator widening the loop with |u̇|) and ``load_coupling``
(gain change with load and a hysteretic load branch F_r[F]). The load used in a step is the one at the end
of the previous step (the mechanics closes the loop through F one internal step later).

Parameters P (``NP`` from ``p0``): family, d, d₂, α·d, β, γ, rate on, c (µm per V/s), r (V), filter
factor, 1/h, load on, g (1/N), c (µm/N), r (N), h, initial state on, its first and last turning points
(V). A CRPI model's own packed arrays (``model.pack()``)
are passed beside P and S. State S (``NS`` from ``s0``): h, previous u, rate play
output, filtered |u̇|, load play output, load at reset, z_u, z.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rtloop.errors import BadInputError
from rtloop.hysteresis import HysteresisError, HysteresisModel
from rtloop.hysteresis.kernels import _play as play  # the play operator (1), one place
from rtloop.hysteresis.kernels import crpi_step, h1_remember
from rtloop.identify.modelfile import load_model
from sim_backends.config import (
    BoucWenParams,
    CrpiParams,
    InitialStateParams,
    LoadCouplingParams,
    PlantConfig,
    RateDependenceParams,
)
from sim_backends.discrete import Block, FloatArray, IntArray, check_signal, kernel

NP = 19
NS = 8

KIND_BOUC_WEN = 0.0
KIND_CRPI = 1.0


@kernel(internal=True)
def bouc_wen_h(h: float, du: float, ad: float, beta: float, gamma: float) -> float:
    """The Bouc–Wen variable h after the voltage moves by ``du`` (exact for n = 1, monotonic step).

    dh/dp = α·d·s − (β + γ·s·sgn h)·h along the travelled voltage p = |Δu|, s = sgn Δu: linear in h while
    sgn h holds, so it is solved in closed form, split at the zero crossing of h.
    """
    if du == 0.0:
        return h
    s = 1.0 if du > 0.0 else -1.0
    p = abs(du)
    if h * s < 0.0:  # moving against h: it relaxes towards zero first
        lam = beta - gamma
        if ad == 0.0:
            return h * math.exp(-lam * p)
        if lam > 1e-12:
            hinf = ad * s / lam
            pz = math.log((hinf - h) / hinf) / lam
        else:
            hinf = 0.0
            pz = -h / (ad * s)
        if p < pz:
            if lam > 1e-12:
                return hinf + (h - hinf) * math.exp(-lam * p)
            return h + ad * s * p
        p -= pz
        h = 0.0
    lam = beta + gamma
    hinf = ad * s / lam
    return hinf + (h - hinf) * math.exp(-lam * p)


@kernel(internal=True)
def bouc_wen_remember(
    rest_v: float, first_v: float, last_v: float, ad: float, beta: float, gamma: float
) -> float:
    """Bouc–Wen's h at ``rest_v`` after the voltage went from the virgin state there to ``first_v``, then
    ``last_v``, then back (``initial_state``); exact, each leg being monotonic (:func:`bouc_wen_h`)."""
    h = bouc_wen_h(0.0, first_v - rest_v, ad, beta, gamma)
    h = bouc_wen_h(h, last_v - first_v, ad, beta, gamma)
    return bouc_wen_h(h, rest_v - last_v, ad, beta, gamma)


@kernel
def hyst_reset(
    p: FloatArray,
    p0: int,
    s: FloatArray,
    s0: int,
    cp: FloatArray,
    cs: FloatArray,
    scratch: FloatArray,
    u_v: float,
    f_n: float,
) -> float:
    """The state at rest at voltage ``u_v`` and load ``f_n``: virgin, or with ``initial_state`` the memory
    of the earlier drive (a CRPI state ``cs`` must hold the model's own starting state already; ``scratch``
    is as long as it); returns z (µm)."""
    remember = p[p0 + 16] != 0.0
    s[s0] = 0.0
    s[s0 + 1] = u_v
    s[s0 + 2] = u_v
    s[s0 + 3] = 0.0
    s[s0 + 4] = f_n
    s[s0 + 5] = f_n
    if p[p0] == KIND_CRPI:
        if remember:
            h1_remember(cp, cs, p[p0 + 17], p[p0 + 18], u_v)
        for i in range(cs.shape[0]):
            scratch[i] = cs[i]
        zu = crpi_step(cp, scratch, u_v, f_n, 0.0)  # the model's value at rest, without committing
    else:
        if remember:
            s[s0] = bouc_wen_remember(u_v, p[p0 + 17], p[p0 + 18], p[p0 + 3], p[p0 + 4], p[p0 + 5])
        zu = p[p0 + 1] * u_v + p[p0 + 2] * u_v * u_v - s[s0]
    z = zu
    if p[p0 + 11] != 0.0:
        z = zu * (1.0 + p[p0 + 12] * f_n)
    s[s0 + 6] = zu
    s[s0 + 7] = z
    return z


@kernel(internal=True)
def hyst_substep(
    p: FloatArray,
    p0: int,
    s: FloatArray,
    s0: int,
    cp: FloatArray,
    cs: FloatArray,
    u_v: float,
    f_n: float,
) -> float:
    """One internal step to stack voltage ``u_v`` under load ``f_n``; returns z (µm). ``cp``, ``cs``: the
    packed CRPI model (empty for Bouc–Wen)."""
    du = u_v - s[s0 + 1]
    s[s0 + 1] = u_v
    if p[p0] == KIND_CRPI:
        zu = crpi_step(cp, cs, u_v, f_n, p[p0 + 15])
    else:
        h = bouc_wen_h(s[s0], du, p[p0 + 3], p[p0 + 4], p[p0 + 5])
        s[s0] = h
        zu = p[p0 + 1] * u_v + p[p0 + 2] * u_v * u_v - h
    s[s0 + 6] = zu
    return hyst_effects(p, p0, s, s0, zu, u_v, du, f_n)


@kernel(internal=True)
def hyst_effects(
    p: FloatArray, p0: int, s: FloatArray, s0: int, zu: float, u_v: float, du: float, f_n: float
) -> float:
    """``rate_dependence`` and ``load_coupling`` on the family's output ``zu``; returns z (µm)."""
    z = zu
    if p[p0 + 6] != 0.0:
        e = p[p0 + 9]
        rho = e * s[s0 + 3] + (1.0 - e) * abs(du) * p[p0 + 10]
        s[s0 + 3] = rho
        r = p[p0 + 8]
        y = play(s[s0 + 2], u_v, r)
        s[s0 + 2] = y
        z += p[p0 + 7] * rho * (y - u_v) / r
    if p[p0 + 11] != 0.0:
        yf = play(s[s0 + 4], f_n, p[p0 + 14])
        s[s0 + 4] = yf
        z = z * (1.0 + p[p0 + 12] * f_n) - p[p0 + 13] * (yf - s[s0 + 5])
    s[s0 + 7] = z
    return z


@kernel
def _hyst_advance(
    p: FloatArray, s: FloatArray, cp: FloatArray, cs: FloatArray, u_v: float, f_n: float, n: int
) -> float:
    for _ in range(n):
        hyst_substep(p, 0, s, 0, cp, cs, u_v, f_n)
    return s[7]


@kernel
def _hyst_run(
    p: FloatArray,
    s: FloatArray,
    cp: FloatArray,
    cs: FloatArray,
    u_v: FloatArray,
    f_n: FloatArray,
    counts: IntArray,
    out: FloatArray,
) -> None:
    out[0] = s[7]
    for j in range(1, u_v.shape[0]):
        for _ in range(counts[j - 1]):
            hyst_substep(p, 0, s, 0, cp, cs, u_v[j - 1], f_n[j - 1])
        out[j] = s[7]


def load_crpi(params: CrpiParams, base_dir: Path) -> HysteresisModel:
    """The CRPI-family model a ``[plant.hysteresis]`` section names: its model file (relative to
    ``base_dir``) or its inline parameters. Bad input is a BadInputError naming the file or the field."""
    if params.model is not None:
        path = Path(params.model).expanduser()
        return load_model(path if path.is_absolute() else base_dir / path)
    try:
        return HysteresisModel.from_dict(dict(params.parameters or {}))
    except KeyError as exc:
        raise BadInputError(
            "[plant]", f"plant.hysteresis.parameters.{exc.args[0]}", "required field is missing"
        ) from None
    except (TypeError, ValueError, HysteresisError) as exc:
        raise BadInputError("[plant]", "plant.hysteresis.parameters", f"invalid model ({exc})") from None


class Hysteresis(Block):
    """The hysteresis block on its own (streaming ``step``, batch ``simulate``) and its packing into the
    fused plant kernel. For the CRPI family, ``crpi_params`` and :meth:`crpi_state` are the model's packed
    arrays, which the plant keeps next to its own."""

    NP = NP
    NS = NS

    def __init__(
        self,
        family: BoucWenParams | CrpiParams,
        rate: RateDependenceParams,
        load: LoadCouplingParams,
        internal_step_s: float,
        base_dir: Path | None = None,
        initial: InitialStateParams | None = None,
        *,
        at_rest: bool = True,
    ) -> None:
        self.family, self.rate, self.load = family, rate, load
        self.initial = initial if initial is not None else InitialStateParams()
        self.model: HysteresisModel | None = None
        if isinstance(family, CrpiParams):
            self.model = load_crpi(family, Path.cwd() if base_dir is None else Path(base_dir))
        self.crpi_params, cs = self.model.pack() if self.model is not None else (np.zeros(0), np.zeros(0))
        self._cs = cs
        self._start(internal_step_s)
        if at_rest:
            self.reset()

    @classmethod
    def from_config(
        cls, config: PlantConfig, base_dir: Path | None = None, *, at_rest: bool = True
    ) -> Hysteresis:
        """The hysteresis block of a ``[plant]`` section (model files relative to ``base_dir``; ``at_rest``:
        see :class:`~sim_backends.discrete.Block`)."""
        return cls(
            config.hysteresis,
            config.rate_dependence,
            config.load_coupling,
            config.internal_step_s,
            base_dir,
            config.initial_state,
            at_rest=at_rest,
        )

    def crpi_state(self) -> FloatArray:
        """A virgin packed state of the CRPI model (empty for Bouc–Wen)."""
        return self.model.pack()[1] if self.model is not None else np.zeros(0)

    def pack(self, p: FloatArray, p0: int) -> None:
        """Write the parameters into ``p[p0 : p0 + NP]``."""
        p[p0 : p0 + NP] = 0.0
        fam = self.family
        if isinstance(fam, BoucWenParams):
            p[p0] = KIND_BOUC_WEN
            p[p0 + 1] = fam.d_um_per_v
            p[p0 + 2] = fam.d2_um_per_v2
            p[p0 + 3] = fam.alpha * fam.d_um_per_v
            p[p0 + 4] = fam.beta_per_v
            p[p0 + 5] = fam.gamma_per_v
        else:
            p[p0] = KIND_CRPI
        if self.rate.enabled:
            p[p0 + 6] = 1.0
            p[p0 + 7] = self.rate.half_width_um_per_kv_s / 1000.0
            p[p0 + 8] = self.rate.threshold_v
            p[p0 + 9] = math.exp(-self.h_s / self.rate.rate_tau_s)
        p[p0 + 10] = 1.0 / self.h_s
        if self.load.enabled:
            p[p0 + 11] = 1.0
            p[p0 + 12] = self.load.gain_change_per_kn / 1000.0
            p[p0 + 13] = self.load.compliance_um_per_kn / 1000.0
            p[p0 + 14] = self.load.threshold_n
        p[p0 + 15] = self.h_s
        if self.initial.enabled:
            p[p0 + 16] = 1.0
            p[p0 + 17] = self.initial.first_turn_v
            p[p0 + 18] = self.initial.last_turn_v

    def reset(self, u_v: float = 0.0, f_n: float = 0.0) -> None:
        """At rest at ``u_v`` and ``f_n``, time 0: virgin, or with the memory of ``initial_state``."""
        self._cs = self.crpi_state()
        scratch = np.empty_like(self._cs)
        hyst_reset(self._p, 0, self._s, 0, self.crpi_params, self._cs, scratch, float(u_v), float(f_n))
        self._clock.reset()

    @property
    def z_um(self) -> float:
        """The latest free strain (µm)."""
        return float(self._s[7])

    def step(self, u_v: float, dt_s: float, f_n: float = 0.0) -> float:
        """Advance ``dt_s`` with ``u_v`` (V) and ``f_n`` (N) held; z at the end (µm)."""
        n = self._clock.advance(dt_s)
        return float(_hyst_advance(self._p, self._s, self.crpi_params, self._cs, float(u_v), float(f_n), n))

    def simulate(self, t_s: FloatArray, u_v: FloatArray, f_n: FloatArray | None = None) -> FloatArray:
        """z at each t from the virgin state at 0 V (inputs held from t[k] to t[k+1]) (µm)."""
        t, u = check_signal(t_s, u_v)
        f = np.zeros_like(t) if f_n is None else check_signal(t, f_n)[1]
        self.reset(0.0, float(f[0]))
        out = np.empty_like(t)
        counts = self._counts(t)
        _hyst_run(self._p, self._s, self.crpi_params, self._cs, u, f, counts, out)
        return out
