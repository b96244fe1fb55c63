"""The twin as a design matrix: which signals the design kernel produces for a ``[plant]`` section, the
post-hysteresis chain probed from the plant's own blocks, and the mapping between the solved parameter
vector and a plant configuration.

The post-hysteresis chain (creep and drift → mechanics → sensor gain, offset and low-pass; the delay is
kept as the sensor's ring) is affine in the free strain z, the replayed load q and a constant: its
matrices per internal step are *probed* by calling the blocks' own step and reset kernels
(``sim_backends.creep``, ``mechanics``, ``sensor``) on unit vectors, so the design follows the plant's
equations exactly without restating them. Which entries of each block's state are dynamic is taken from
the block's documented state layout and the effects switched on.

Parameter vector θ of a design (columns in this order): the hysteresis family's (Bouc–Wen: d (µm/V),
d₂ (µm/V²), α·d (µm/V), with the shape columns α·d·δβ, α·d·δγ; CRPI family: the cumulative H1 weights W
at each rate knot, then the load branch's c, m·F̄, q·F̄), the stack compliance ratio k_s,configured/k_s
when the replayed load's path is a column, then one coefficient per linear effect column (in the effect's
own unit), then the twin's zero (µm), which is a constant added to the reading.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose import kernels as DK
from rtloop.diagnose.memo import BANKS
from rtloop.diagnose.replay import Replay
from rtloop.hysteresis import HysteresisModel, RateDependentPI
from rtloop.identify.fit import _h1_from_theta
from sim_backends import creep as crp
from sim_backends import mechanics as mec
from sim_backends import sensor as sen
from sim_backends.amplifier import Amplifier
from sim_backends.config import (
    BoucWenParams,
    CrpiParams,
    LoadActuatorParams,
    PlantConfig,
    SensorDelayParams,
)
from sim_backends.effects import EFFECTS, effect
from sim_backends.hysteresis import load_crpi

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LINEAR_EFFECTS: tuple[str, ...] = tuple(n for n, e in EFFECTS.items() if any(f.linear for f in e.fit))
"""Effects with a parameter the output is linear in (``FitParam.linear``): solved as a column."""


def linear_param(name: str) -> str:
    """The field of effect ``name`` the plant's output is linear in."""
    fields = [f.name for f in effect(name).fit if f.linear]
    if len(fields) != 1:
        raise KeyError(f"{name} has no single linear parameter")
    return fields[0]


# ===================================================================================== the post chain
@dataclass
class PostChain:
    """The post-hysteresis chain per internal step, packed for :func:`rtloop.diagnose.kernels.design_run`
    (see :func:`rtloop.diagnose.kernels.post_layout`)."""

    packed: FloatArray
    n: int

    @classmethod
    def probe(cls, config: PlantConfig, drift_column: bool = False) -> PostChain:
        """The chain of ``config`` in replay mode, with noise, quantisation and saturation off. With
        ``drift_column`` the drift is driven by a separate unit-rate input (rate 0 in the constant one)."""
        if drift_column:
            base = config.model_copy(
                update={"thermal_drift": config.thermal_drift.model_copy(update={"enabled": True})}
            )
            zero = _Probe(_with_drift_rate(base, 0.0))
            unit = _Probe(_with_drift_rate(base, 1.0))
        else:
            zero = _Probe(config)
            unit = None
        A, Bz, Bq, B1, C, Dz, Dq, D1 = zero.matrices()
        Bd = np.zeros_like(B1)
        Dd = 0.0
        if unit is not None:
            _, _, _, B1u, _, _, _, D1u = unit.matrices()
            Bd, Dd = B1u - B1, D1u - D1
        Rz, Rq, R1, Ez, Eq, E1 = zero.reset_maps()
        n = A.shape[0]
        rows, cols = np.nonzero(A)
        nnz = rows.size
        lay = DK.post_layout(n, nnz)
        p = np.zeros(int(lay[11]))
        p[DK.L_N], p[DK.L_NNZ] = n, nnz
        p[DK.L_DELAY], p[DK.L_FRAC] = zero.delay_steps, zero.delay_frac
        p[DK.L_DZ], p[DK.L_DQ], p[DK.L_D1], p[DK.L_DD] = Dz, Dq, D1, Dd
        p[DK.L_EZ], p[DK.L_EQ], p[DK.L_E1] = Ez, Eq, E1
        p[lay[0] : lay[0] + nnz] = rows
        p[lay[1] : lay[1] + nnz] = cols
        p[lay[2] : lay[2] + nnz] = A[rows, cols]
        for k, vec in enumerate((Bz, Bq, B1, Bd, C, Rz, Rq, R1)):
            p[lay[3 + k] : lay[3 + k] + n] = vec
        return cls(p, n)


def _with_drift_rate(config: PlantConfig, rate: float) -> PlantConfig:
    drift = config.thermal_drift.model_copy(update={"rate_um_per_s": rate, "enabled": True})
    return config.model_copy(update={"thermal_drift": drift})


class _Probe:
    """Calls the creep, mechanics and sensor step/reset kernels of a config on chosen state vectors."""

    def __init__(self, config: PlantConfig) -> None:
        h = config.internal_step_s
        self.creep = crp.Creep(config.creep, config.thermal_drift, h)
        self.mech = mec.Mechanics(config.mechanics, config.resonance, LoadActuatorParams(enabled=False), h)
        quiet = config.sensor.model_copy(
            update={
                "noise_um": 0.0,
                "resolution_um": 0.0,
                "load_noise_n": 0.0,
                "load_resolution_n": 0.0,
                "x_min_um": -math.inf,
                "x_max_um": math.inf,
            }
        )
        self.sensor = sen.Sensor(quiet, SensorDelayParams(enabled=False), config.sensor_gain_offset, False, h)
        self.cp = np.zeros(crp.NP)
        self.creep.pack(self.cp, 0)
        self.mp = np.zeros(mec.NP)
        self.mech.pack(self.mp, 0)
        self.mp[2] = 0.0  # replay mode: the load is an input, not the load actuator's spring
        self.sp = np.zeros(sen.NP)
        self.sensor.pack(self.sp, 0)
        # dynamic entries of each block's state (module docstrings: creep m_1..m_8, drift; mechanics
        # x, ẋ, F; sensor low-pass state, ring index, ...)
        self.creep_idx: list[int] = []
        if config.creep.enabled:
            self.creep_idx += list(range(config.creep.n_modes))
        if config.thermal_drift.enabled:
            self.creep_idx.append(crp.MAX_MODES)
        self.mech_idx = [0, 1] if config.resonance.enabled else []
        self.sensor_idx = [0] if config.sensor.bandwidth_hz is not None else []
        self.n = len(self.creep_idx) + len(self.mech_idx) + len(self.sensor_idx)
        if config.sensor_delay.enabled:
            from sim_backends.discrete import split_steps

            self.delay_steps, self.delay_frac = split_steps(config.sensor_delay.delay_s, h)
        else:
            self.delay_steps, self.delay_frac = 0, 0.0

    def _split(self, sv: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        cs = np.zeros(crp.NS)
        ms = np.zeros(mec.NS)
        ss = np.zeros(self.sensor.ns)
        at = 0
        for arr, idx in ((cs, self.creep_idx), (ms, self.mech_idx), (ss, self.sensor_idx)):
            for i in idx:
                arr[i] = sv[at]
                at += 1
        return cs, ms, ss

    def _gather(self, cs: FloatArray, ms: FloatArray, ss: FloatArray) -> FloatArray:
        return np.array(
            [cs[i] for i in self.creep_idx]
            + [ms[i] for i in self.mech_idx]
            + [ss[i] for i in self.sensor_idx]
        )

    def step(self, sv: FloatArray, z: float, q: float) -> tuple[FloatArray, float]:
        """One internal step from state ``sv`` with free strain ``z`` and load ``q``: (state, reading)."""
        cs, ms, ss = self._split(sv)
        zc = crp.creep_substep(self.cp, 0, cs, 0, z)
        x = mec.mech_substep(self.mp, 0, ms, 0, zc, q)
        y = sen.sensor_substep(self.sp, 0, ss, 0, x, 0.0, 0.0, 0.0)
        return self._gather(cs, ms, ss), float(y)

    def reset(self, z: float, q: float) -> tuple[FloatArray, float]:
        """The rest state with ``z`` and ``q`` held for ever: (state, reading)."""
        cs = np.zeros(crp.NS)
        ms = np.zeros(mec.NS)
        ss = np.zeros(self.sensor.ns)
        zc = crp.creep_reset(self.cp, 0, cs, 0, z)
        x = mec.mech_reset(self.mp, 0, ms, 0, zc, q)
        y = sen.sensor_reset(self.sp, 0, ss, 0, x, q)
        return self._gather(cs, ms, ss), float(y)

    def matrices(
        self,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, float, float, float]:
        """A, Bz, Bq, B1 (state update) and C, Dz, Dq, D1 (reading after the step, from the state
        before it): the step is affine, so unit probes give every column."""
        n = self.n
        zero = np.zeros(n)
        s0, y0 = self.step(zero, 0.0, 0.0)
        A = np.zeros((n, n))
        C = np.zeros(n)
        for j in range(n):
            e = np.zeros(n)
            e[j] = 1.0
            s, y = self.step(e, 0.0, 0.0)
            A[:, j] = s - s0
            C[j] = y - y0
        sz, yz = self.step(zero, 1.0, 0.0)
        sq, yq = self.step(zero, 0.0, 1.0)
        A[np.abs(A) < 1e-300] = 0.0
        return A, sz - s0, sq - s0, s0, C, yz - y0, yq - y0, y0

    def reset_maps(self) -> tuple[FloatArray, FloatArray, FloatArray, float, float, float]:
        """Rz, Rq, R1 (rest state) and Ez, Eq, E1 (rest reading), affine in z0 and q0."""
        s0, y0 = self.reset(0.0, 0.0)
        sz, yz = self.reset(1.0, 0.0)
        sq, yq = self.reset(0.0, 1.0)
        return sz - s0, sq - s0, s0, yz - y0, yq - y0, y0


# ===================================================================================== the layout
@dataclass
class Layout:
    """Which signal is which parameter's regressor; ``n_sig`` signals, the last one with fixed
    coefficients. ``model``: the CRPI-family reference model (None for Bouc–Wen)."""

    family: str
    n_core: int
    knots: int
    columns: list[str]
    col_rate: int = -1
    col_load: int = -1
    col_drift: int = -1
    col_loadpath: int = -1
    model: HysteresisModel | None = None
    linear_effects: tuple[str, ...] = ()
    shape: bool = False
    core_lower: FloatArray = field(default_factory=lambda: np.zeros(0))
    core_upper: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_sig(self) -> int:
        """Signals the kernel writes (the linear columns and the fixed signal)."""
        return len(self.columns) + 1

    @property
    def n_theta(self) -> int:
        """Parameters of θ: the linear columns and the zero."""
        return len(self.columns) + 1

    def effect_column(self, name: str) -> int:
        """The signal index of effect ``name``'s linear column."""
        return {
            "rate_dependence": self.col_rate,
            "load_coupling": self.col_load,
            "thermal_drift": self.col_drift,
        }[name]


def reference_model(config: PlantConfig, base_dir: Path) -> HysteresisModel | None:
    """The CRPI-family model of a ``[plant]`` (None for Bouc–Wen)."""
    if isinstance(config.hysteresis, CrpiParams):
        return load_crpi(config.hysteresis, base_dir)
    return None


def _knots(model: HysteresisModel) -> int:
    lo, hi = model.h1.rate_range
    return 3 if model.kind != "pi" and max(abs(lo), abs(hi)) > 0 else 1


def layout(
    config: PlantConfig,
    model: HysteresisModel | None,
    linear_effects: Sequence[str] = (),
    shape: bool = False,
    load_path: bool = False,
) -> Layout:
    """The signals of ``config``'s design; ``linear_effects``: enabled effects whose linear parameter is
    solved as a column (the others keep their configured value inside the fixed signal); ``shape``: the
    Bouc–Wen shape columns; ``load_path``: the replayed load's elastic path (x = … − q/k_s) as a column whose
    coefficient is k_s(configured)/k_s, so the stack's compliance is refitted with the weights."""
    lin = tuple(n for n in linear_effects if getattr(config, n).enabled)
    for n in lin:
        if n not in LINEAR_EFFECTS:
            raise KeyError(f"{n} has no linear parameter")
    if model is None:
        cols = ["d_um_per_v", "d2_um_per_v2", "alpha_d_um_per_v"]
        lower = [1e-6, -0.05, 0.0]
        upper = [20.0, 0.05, 20.0]
        if shape:
            cols += ["alpha_d_dbeta", "alpha_d_dgamma"]
            lower += [-np.inf, -np.inf]
            upper += [np.inf, np.inf]
        lay = Layout(
            "bouc_wen",
            len(cols),
            1,
            cols,
            core_lower=np.array(lower),
            core_upper=np.array(upper),
            shape=shape,
        )
    else:
        k = _knots(model)
        n1 = model.h1.n
        n2 = model.h2.n if model.h2 is not None else 0
        knot_names = ["W"] if k == 1 else ["W-", "W0", "W+"]
        cols = [f"{kn}[{i}]" for kn in knot_names for i in range(n1)]
        cols += [f"{b}[{i}]" for b in ("c2", "m2F", "q2F") for i in range(n2)] if n2 else []
        lo = np.r_[np.full(k * n1, 0.0), np.full(3 * n2, -np.inf)]  # W ≥ eps is set by the fit
        hi = np.full(k * n1 + 3 * n2, np.inf)
        lay = Layout("crpi", k * n1 + 3 * n2, k, cols, model=model, core_lower=lo, core_upper=hi)
    if load_path:
        lay.col_loadpath = len(lay.columns)
        lay.columns.append("compliance_ratio")
    for name in lin:
        idx = len(lay.columns)
        lay.columns.append(linear_param(name))
        if name == "rate_dependence":
            lay.col_rate = idx
        elif name == "load_coupling":
            lay.col_load = idx
        else:
            lay.col_drift = idx
    lay.linear_effects = lin
    return lay


def linear_bounds(lay: Layout) -> tuple[FloatArray, FloatArray]:
    """Bounds of θ (the zero last, unbounded); CRPI cumulative weights get their positive floor from the
    caller."""
    lo = [lay.core_lower]
    hi = [lay.core_upper]
    if lay.col_loadpath >= 0:
        lo.append(np.array([0.0]))
        hi.append(np.array([20.0]))
    for name in lay.linear_effects:
        f = next(p for p in effect(name).fit if p.linear)
        lo.append(np.array([f.lo]))
        hi.append(np.array([f.hi]))
    lo.append(np.array([-np.inf]))
    hi.append(np.array([np.inf]))
    return np.concatenate(lo), np.concatenate(hi)


# ===================================================================================== evaluation
HYST_CORE: tuple[int, ...] = (DK.K_FAMILY, DK.K_BETA, DK.K_GAMMA, DK.K_H, DK.K_SHAPE, DK.K_DBETA)
HYST_CORE += (DK.K_DGAMMA, DK.K_INIT, DK.K_INIT_A, DK.K_INIT_B)
"""The core header's entries a Bouc–Wen twin's stack voltage and h₁ depend on (with the amplifier's)."""


class TwinDesign:
    """The design kernel's inputs for one ``[plant]`` section (built once per configuration)."""

    def __init__(
        self,
        config: PlantConfig,
        model: HysteresisModel | None,
        linear_effects: Sequence[str] = (),
        shape: bool = False,
        load_path: bool = False,
    ) -> None:
        self.config = config
        self.layout = layout(config, model, linear_effects, shape and model is None, load_path)
        lay = self.layout
        h = config.internal_step_s
        amp = Amplifier.from_config(config)
        self.amp_p = np.zeros(amp.NP)
        amp.pack(self.amp_p, 0)
        core = np.zeros(DK.K_LEN)
        if model is None:
            assert isinstance(config.hysteresis, BoucWenParams)
            core[DK.K_FAMILY] = 0.0
            core[DK.K_BETA] = config.hysteresis.beta_per_v
            core[DK.K_GAMMA] = config.hysteresis.gamma_per_v
            if lay.shape:
                bw = config.hysteresis
                core[DK.K_SHAPE] = 1.0
                core[DK.K_DBETA] = 1e-4 * bw.beta_per_v
                # step γ away from the well-posedness edge |γ| ≤ β
                core[DK.K_DGAMMA] = (-1e-4 if bw.gamma_per_v > 0 else 1e-4) * bw.beta_per_v
            self.mp, self.ms0 = np.zeros(0), np.zeros(0)
        else:
            core[DK.K_FAMILY] = 1.0
            self.mp, self.ms0 = model.pack()
        core[DK.K_KNOTS] = lay.knots
        rd = config.rate_dependence
        if rd.enabled:
            core[DK.K_RATE] = 1.0
            core[DK.K_RATE_C] = rd.half_width_um_per_kv_s
            core[DK.K_RATE_R] = rd.threshold_v
            core[DK.K_RATE_E] = math.exp(-h / rd.rate_tau_s)
        lc = config.load_coupling
        if lc.enabled:
            core[DK.K_LOAD] = 1.0
            core[DK.K_LOAD_G] = lc.gain_change_per_kn / 1000.0
            core[DK.K_LOAD_C] = lc.compliance_um_per_kn
            core[DK.K_LOAD_R] = lc.threshold_n
        ini = config.initial_state
        if ini.enabled:
            core[DK.K_INIT] = 1.0
            core[DK.K_INIT_A] = ini.first_turn_v
            core[DK.K_INIT_B] = ini.last_turn_v
        core[DK.K_INV_H] = 1.0 / h
        core[DK.K_H] = h
        core[DK.K_COL_RATE] = lay.col_rate
        core[DK.K_COL_LOAD] = lay.col_load
        core[DK.K_COL_DRIFT] = lay.col_drift
        core[DK.K_COL_LOADPATH] = lay.col_loadpath
        core[DK.K_NCORE] = lay.n_core
        core[DK.K_NSIG] = lay.n_sig
        self.core = core
        self.post = PostChain.probe(config, drift_column=lay.col_drift >= 0)

    @property
    def bank_key(self) -> bytes:
        """What the signals before the post chain depend on (the amplifier, the hysteresis and the
        layout; not the post chain)."""
        return b"|".join(a.tobytes() for a in (self.amp_p, self.core, self.mp, self.ms0))

    @property
    def hyst_key(self) -> bytes | None:
        """What a Bouc–Wen twin's stack voltage and h₁ depend on (the amplifier, the loop's shape and
        memory; not the rate dependence, the load coupling or the layout); None for the CRPI family."""
        if self.core[DK.K_FAMILY] != 0.0:
            return None
        return self.amp_p.tobytes() + b"|" + self.core[list(HYST_CORE)].tobytes()

    def signals(self, rep: Replay, samples: IntArray) -> FloatArray:
        """The signals at the recorded samples ``samples`` (increasing): rows × n_sig, the fixed signal
        last."""
        rows = np.ascontiguousarray(rep.pick[samples], dtype=np.int64)
        need = rep.needed(samples)
        out = np.zeros((rows.size, self.layout.n_sig))
        key, hyst_key = self.bank_key, self.hyst_key
        mode, bank = BANKS.lookup(rep, key, self.layout.n_sig, hyst_key)
        DK.design_run(
            rep.counts,
            rep.u_v,
            rep.q_n,
            self.amp_p,
            self.core,
            self.mp,
            self.ms0,
            self.post.packed,
            rows,
            need,
            out,
            mode,
            bank,
        )
        if mode == DK.BANK_FILL:
            BANKS.keep(rep, mode, key, bank)
        elif mode == DK.HYST_FILL and hyst_key is not None:
            BANKS.keep(rep, mode, hyst_key, bank)
        return out


# ===================================================================================== θ ↔ config
def theta_of(config: PlantConfig, lay: Layout, zero_um: float = 0.0) -> FloatArray:
    """θ of a configuration (the inverse of :func:`config_of`; for checks)."""
    parts: list[FloatArray] = []
    if lay.model is None:
        bw = config.hysteresis
        assert isinstance(bw, BoucWenParams)
        parts.append(np.array([bw.d_um_per_v, bw.d2_um_per_v2, bw.alpha * bw.d_um_per_v]))
        if lay.shape:
            parts.append(np.zeros(2))
    else:
        m = lay.model
        h1 = m.h1
        if lay.knots == 1:
            parts.append(np.cumsum(h1.weights(0.0)))
        else:
            R = max(abs(h1.rate_range[0]), abs(h1.rate_range[1]))
            parts += [np.cumsum(h1.weights(r)) for r in (-R, 0.0, R)]
        if m.h2 is not None:
            h2 = m.h2
            scale = max(abs(h2.rate_range[0]), abs(h2.rate_range[1]), 1e-12)
            assert h2.q is not None
            parts += [h2.b, h2.k * scale, h2.q * scale]
    if lay.col_loadpath >= 0:
        parts.append(np.array([1.0]))
    for name in lay.linear_effects:
        parts.append(np.array([float(getattr(getattr(config, name), linear_param(name)))]))
    parts.append(np.array([zero_um]))
    return np.concatenate(parts)


def config_of(config: PlantConfig, lay: Layout, theta: FloatArray) -> PlantConfig:
    """``config`` with the hysteresis and the linear effect parameters of ``theta`` (the zero, θ's last
    entry, is the caller's). With the Bouc–Wen shape columns, β and γ take their first-order step
    (clipped to β > 0, |γ| ≤ β)."""
    update: dict[str, object] = {}
    core = theta[: lay.n_core]
    if lay.model is None:
        bw = config.hysteresis
        assert isinstance(bw, BoucWenParams)
        d, d2, ad = float(core[0]), float(core[1]), float(core[2])
        alpha = min(max(ad / d, 0.0), 1.0) if d > 0 else 0.0
        new: dict[str, float] = {"d_um_per_v": d, "d2_um_per_v2": d2, "alpha": alpha}
        if lay.shape and ad > 0:
            beta = min(max(bw.beta_per_v + float(core[3]) / ad, 0.2 * bw.beta_per_v, 1e-9), 10.0)
            beta = min(beta, 5.0 * bw.beta_per_v)
            gamma = min(max(bw.gamma_per_v + float(core[4]) / ad, -0.95 * beta), 0.95 * beta)
            new.update(beta_per_v=beta, gamma_per_v=gamma)
        update["hysteresis"] = bw.model_copy(update=new)
    else:
        model = model_of(lay, core)
        update["hysteresis"] = CrpiParams(parameters=model.to_dict())
    if lay.col_loadpath >= 0:
        ratio = float(theta[lay.col_loadpath])
        ks = config.mechanics.k_s_n_per_um / ratio if ratio > 0 else 1.0e4
        update["mechanics"] = config.mechanics.model_copy(update={"k_s_n_per_um": min(max(ks, 0.1), 1.0e4)})
    for name in lay.linear_effects:
        value = float(theta[lay.effect_column(name)])
        update[name] = getattr(config, name).model_copy(update={linear_param(name): value})
    return config.model_copy(update=update)


def model_of(lay: Layout, core: FloatArray) -> HysteresisModel:
    """The reference model with the weights of ``core`` (θ's hysteresis part)."""
    m = lay.model
    assert m is not None
    h1 = m.h1
    n1 = h1.n
    R = max(abs(h1.rate_range[0]), abs(h1.rate_range[1]))
    kind = "pi" if lay.knots == 1 else m.kind
    rr = h1.rate_range if lay.knots == 1 else (-R, R)
    new_h1 = _h1_from_theta(core[: lay.knots * n1], kind, h1.thresholds, h1.center, h1.rate_tau_s, rr)
    if lay.knots == 1 and m.kind != "pi":  # a static-weight fit of a rate-dependent kind keeps its kind
        new_h1 = RateDependentPI(h1.thresholds, new_h1.b, new_h1.k, h1.center, h1.rate_tau_s, h1.rate_range)
    h2 = None
    if m.h2 is not None:
        o = lay.knots * n1
        n2 = m.h2.n
        scale = max(abs(m.h2.rate_range[0]), abs(m.h2.rate_range[1]), 1e-12)
        c = core[o : o + n2]
        k2 = core[o + n2 : o + 2 * n2] / scale
        q2 = core[o + 2 * n2 : o + 3 * n2] / scale
        h2 = RateDependentPI(m.h2.thresholds, c, k2, m.h2.center, m.h2.rate_tau_s, m.h2.rate_range, q2)
    return HysteresisModel(m.kind, new_h1, m.output, h2, m.coupling, m.offset_um)
