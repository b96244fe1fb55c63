"""The MRAC of section III (18)–(26) with inverse-CRPI compensation, and its open-loop feedforward baseline.

The law is derived for a design model ẍ = a(x, ẋ, F) + b·w by backstepping: with e = x − x_m (18),
α = −k e + ẋ_m and e1 = ẋ − α (20), choosing

    w = (ẍ_m − a + (k² − 1)·e − (k + s)·e1) / b                                        (24), general

gives ė1 = −e − s·e1 (30) and V̇₂ = −k e² − s e1² ≤ 0 (31), so e and e1 → 0 (32)–(33). The voltage is
u = H_u⁻¹[H; F] (25): the CRPI inverse (27)–(29) at the current rate, with the load branch H2[F] and the
coupling term Λ[u, F] compensated inside it (Λ's dependence on u resolved by fixed-point iteration from
the previous u: see ``rtloop.hysteresis.kernels.crpi_inverse_step``). (26), the load inverse, is not used:
rtloop treats F as a measured disturbance, not a command.

Sign convention: x, H and e are positive in the extension direction of the stack (µm); a compressive load
F > 0 (N) pushes x down. Presets of the design model (``preset``):

- ``"paper"``: the paper's (17), a = F/m, b = −K_E = −k_s/m, H = w. Exactly (24)–(25). Its model has no
  spring on x, so on a real stage (quasi-static below resonance, x ≈ H) this law acts as a weak
  proportional controller with a wrong-signed acceleration feedforward; kept for reference.
- ``"stage"``: a mass–spring–damper, a = −(k_s x + c ẋ + F)/m, b = k_s/m, H = w. Exact cancellation of the
  stage's dynamics; with gains of the paper's size (k·s ≪ k_s/m) the static error grows as
  (k_s/m)/(1 + k s) times the inverse's error, so it needs k, s of the order of the resonance.
- ``"quasistatic"`` (default): below its first resonance the stage is x = H − F/k_s (the load term only
  when the hysteresis model has no load branch of its own). The design model is this map dynamically
  extended twice, ẍ = Ḧ − F̈/k_s, i.e. a = −F̈/k_s, b = 1 with w = Ḧ; integrating the law twice gives

      H = x_m(t + τ) + F/k_s − (k + s)·∫e dt − (1 + k s)·∬e dt²,

  whose error obeys (30) exactly for that design model (ë + (k+s)ė + (1+ks)e = 0). The lead τ is the
  model's identified input delay (amplifier, sensor and conversion lag) plus half a period (the hold)
  plus ``lag_s`` (which may be negative: an identified delay that also absorbed loop widening; τ ≥ 0);
  x_m(t + τ) ≈ x_m + τ ẋ_m + τ²/2 ẍ_m (``lead = false`` drops it: a reference that jumps,
  such as a step, has no derivatives to lead with). The integrators are held while the output is
  beyond the voltage limits (conditional integration), so they never wind up against the clamp.

Delay compensation (``delay_compensation = "smith"``; not in the paper, which has no delay in (13)–(24)):
x(t) answers the command of τ_p ago (τ_p: the model's input delay + half a period + ``delay_lag_s``),
which sets the crossover of the integrating law and makes it amplify the inverse's error near it. The
quasistatic law's correction c = (k + s)∫ê + (1 + k s)∬ê is then applied as c_a = c + τ_p ċ (it leads by
the delay, as x_m does; ċ = (k + s) ê + (1 + k s)∫ê, no differentiation; the ê in it through a one-pole
low-pass of ``delay_filter_s``, 0: none, since it passes ê with a gain τ_p (k + s) ≈ 1 up to the stage's
resonance, which a low, sharp one answers; with ``delay_filter_taps = 2`` also averaged over the last two
ticks, (1 + z⁻¹)/2, a zero at the Nyquist frequency for half a tick of delay: a resonance near half the
loop rate aliases there, and the one-pole low-pass that reaches as far down costs 25° at 500 Hz against
9°), and the integrators take the
error a Smith predictor gives, ê = e − c(t) + c_a(t − τ_p), the error of the design model without the
delay (a disturbance d on x gives ê = d − c whatever τ_p, and x − x_m = d − c_a(t − τ_p)). With it off the
law is bit for bit the one above. History: the applied corrections of the last τ_p (a ring in the state,
linear between ticks); retuning k, s rescales ∬ê so that c is kept.

Repetitive correction (``repetitive = "reference"``; not in the paper): for a periodic reference (a sine
or a triangle; period N T, N ticks) the quasistatic law tracks x_m + q, where q learns over the periods
the error the model leaves at the reference's harmonics, q(t) = Q[q(t − N T) − g e(t − N T)] with
e = x − x_m and Q = (z⁻¹ + 2 + z)/4 zero-phase about t − N T, and the feedforward leads by q's value m
ticks ahead (m: τ_p with the delay compensation, else the feedforward's lead τ, in ticks). Its
harmonics 5–11 at 100 Hz lie past the integrators' bandwidth, where behind the loop's delay any feedback
amplifies them (|1 − e^{−jωτ_p}| > 1 above 1/(6τ_p)); a correction from the period before at the same
phase does not need the bandwidth. It learns once the reference has repeated for a whole period
(r(t) = r(t − N T) within ``repetitive_tol_um`` and the interpolation's error at every tick of it; until
then it schedules 0, so the error of a start is never learnt, a live change of reference is learnt
afresh, and one of another period never) and not while the output is at a voltage limit;
|q| ≤ ``repetitive_max_um``.
With it off the law is bit for bit the one above.

The rate-dependent inverse weights (27)–(29) are taken "at the current rate": by default the rate of the
planned voltage, i.e. of a second inverse that follows the feedforward target alone (``inverse_rate =
"planned"``); with ``"output"`` the rate of the voltage actually sent. The first keeps the feedback out of
the weights: a correction that changes u changes u̇, hence the weights, hence u again, a loop through the
rate estimate that drove the simulated bench unstable above k ≈ 1500 with it and not with the planned
rate.

ẋ is estimated from the sampled x by a backward difference through a one-pole low-pass of time constant
``xdot_tau_s`` (exactly discretised for each tick's measured dt); the ``quasistatic`` law does not need it
(its integrals replace ẋ), it is used for e1 (recorded) and by the other presets. With the ``trajectory``
reference, ẋ_m and ẍ_m are the derivatives of the cubic through the last four reference samples.
dt is the time between successive measurements, so the controller sees the jitter that really happened;
the reference model is advanced at the nominal period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from drivers.base import Measurement
from rtloop.control import kernels as CK
from rtloop.control.reference import PAPER_DEN, PAPER_NUM, discretise
from rtloop.hysteresis.model import HysteresisModel

FloatArray = NDArray[np.float64]
Preset = Literal["quasistatic", "stage", "paper", "feedforward"]
_PRESETS = {
    "quasistatic": CK.PRESET_QUASISTATIC,
    "stage": CK.PRESET_STAGE,
    "paper": CK.PRESET_PAPER,
    "feedforward": CK.PRESET_FEEDFORWARD,
}


@dataclass
class MracSettings:
    """Gains k, s (1/s); k_s (N/µm), m (kg), c (N·s/µm) of the design model; extra lead (s); ẋ filter (s);
    the reference model (transfer function num/den, or the trajectory itself); period T (s); voltage
    limits (V) for anti-windup; whether to add the compliance term F/k_s (None: when the model has no
    load branch); the delay compensation of the quasistatic law (``"smith"``; not in the paper)."""

    preset: Preset = "quasistatic"
    k: float = 21.0
    s: float = 2.8
    k_s_n_per_um: float = 60.0
    mass_kg: float = 0.06
    damping_n_s_per_um: float = 0.0
    lag_s: float = 0.0
    lead: bool = True
    inverse_rate: Literal["planned", "output"] = "planned"
    xdot_tau_s: float = 2e-4
    reference_kind: Literal["transfer_function", "trajectory"] = "transfer_function"
    num: list[float] = field(default_factory=lambda: list(PAPER_NUM))
    den: list[float] = field(default_factory=lambda: list(PAPER_DEN))
    period_s: float = 1e-3
    u_min_v: float = -1e9
    u_max_v: float = 1e9
    load_compliance: bool | None = None
    delay_compensation: Literal["none", "smith"] = "none"
    delay_lag_s: float = 0.0
    delay_filter_s: float = 0.0
    delay_filter_taps: int = 1
    repetitive_period_s: float = 0.0
    repetitive_gain: float = 0.5
    repetitive_max_um: float = 5.0
    repetitive_tol_um: float = 0.05


class MracController:
    """The MRAC with inverse-CRPI compensation behind the Controller seam (``step(ref_um, m) -> V``)."""

    def __init__(self, model: HysteresisModel, settings: MracSettings) -> None:
        model.check_invertible()
        self.model = model
        self.settings = settings
        st = settings
        if st.preset not in _PRESETS:
            raise ValueError(f"unknown preset {st.preset!r}; expected one of {', '.join(_PRESETS)}")
        if not (st.k > 0 and st.s > 0):
            raise ValueError("gains k and s must be > 0")
        smith = st.delay_compensation != "none"
        if smith and st.preset not in ("quasistatic", "feedforward"):
            raise ValueError("delay compensation is for the quasistatic preset (the law that integrates e)")
        # the repetitive correction: its lead is the loop's delay in ticks, the delay compensation's τ_p
        # when it is on (tuned with it), else the feedforward's lead; it needs a period longer than that
        # lead and the filter's tap after it
        rc_n = st.repetitive_period_s / st.period_s if st.preset == "quasistatic" else 0.0
        rc_delay = model.input_delay_s + 0.5 * st.period_s + (st.delay_lag_s if smith else st.lag_s)
        rc_lead = max(0, round(rc_delay / st.period_s))
        if rc_n > 0.0 and rc_n < rc_lead + 3:
            raise ValueError(
                f"repetitive correction: a period of {st.repetitive_period_s:g} s is under {rc_lead + 3} "
                f"ticks (the loop's delay and the filter's tap)"
            )
        if rc_n > 0.0 and not 0.0 < st.repetitive_gain <= 1.0:
            raise ValueError(f"repetitive gain {st.repetitive_gain:g}: expected 0 < g <= 1")
        ref = discretise(st.num, st.den, st.period_s) if st.reference_kind == "transfer_function" else None
        n = ref.order if ref is not None else 0
        # the lead of the feedforward: the model's input delay (identified with the hysteresis), half a
        # period (the zero-order hold applies u over the coming period) and any lag the user adds
        self.lead_s = max(0.0, model.input_delay_s + 0.5 * st.period_s + st.lag_s) if st.lead else 0.0
        cp = np.zeros(CK.C_HEADER + n * n + 4 * n)
        cp[CK.C_PRESET] = _PRESETS[st.preset]
        cp[CK.C_K], cp[CK.C_S] = st.k, st.s
        cp[CK.C_KE] = st.k_s_n_per_um * 1e6 / st.mass_kg
        cp[CK.C_CM] = st.damping_n_s_per_um * 1e6 / st.mass_kg
        cp[CK.C_FM] = 1e6 / st.mass_kg
        cp[CK.C_KS] = st.k_s_n_per_um
        cp[CK.C_LEAD] = self.lead_s
        cp[CK.C_RATE_PLANNED] = 1.0 if (st.inverse_rate == "planned" and model.h1.is_rate_dependent) else 0.0
        cp[CK.C_TAUD] = st.xdot_tau_s
        compliance = st.load_compliance if st.load_compliance is not None else model.h2 is None
        cp[CK.C_LOADCOMP] = 1.0 if compliance else 0.0
        cp[CK.C_SMITH] = 1.0 if smith else 0.0
        cp[CK.C_SP_DELAY] = max(0.0, model.input_delay_s + 0.5 * st.period_s + st.delay_lag_s)
        cp[CK.C_SP_TAUF] = st.delay_filter_s
        cp[CK.C_SP_AVG] = 1.0 if st.delay_filter_taps == 2 else 0.0
        cp[CK.C_RC_N] = rc_n
        cp[CK.C_RC_GAIN] = st.repetitive_gain
        cp[CK.C_RC_LEAD] = rc_lead
        cp[CK.C_RC_MAX] = st.repetitive_max_um
        cp[CK.C_RC_TOL] = st.repetitive_tol_um
        cp[CK.C_REFKIND] = CK.REF_TRANSFER_FUNCTION if ref is not None else CK.REF_TRAJECTORY
        cp[CK.C_NREF] = n
        cp[CK.C_T] = st.period_s
        cp[CK.C_UMIN], cp[CK.C_UMAX] = st.u_min_v, st.u_max_v
        if ref is not None:
            o = CK.C_HEADER
            for arr in (ref.Ad.reshape(-1), ref.Bd, ref.C, ref.CA, ref.CA2):
                cp[o : o + arr.size] = arr
                o += arr.size
            cp[CK.C_CAB] = ref.CAB
        self._cp = cp
        self._n_ref = n
        # the reference model's state at rest for a unit input: a controller that takes over from one of
        # another family starts its reference model at rest at the present reference (no allocation);
        # ``_aux`` holds the model's input delay (for a change of lead) and that state after it
        self._rest = ref.initial_state(1.0) if ref is not None else np.zeros(0)
        self._aux = np.concatenate([[model.input_delay_s], np.asarray(self._rest, dtype=np.float64)])
        # the applied correction's history of the delay compensation: its delay in ticks, and a margin
        n_hist = math.ceil(cp[CK.C_SP_DELAY] / st.period_s) + 3 if smith else 0
        # and the repetitive correction's three rings (outputs, errors, references) of a period and the
        # filter's taps: tick numbers down to j − N − 1 are read while j is written
        # (sized from the period whether this preset uses them or not: the feedforward baseline keeps the
        # MRAC's shapes, so that a switch between the two copies the state as it did without them)
        rc_ticks = st.repetitive_period_s / st.period_s
        n_rc = math.ceil(rc_ticks) + 4 if rc_ticks > 0.0 else 0
        cp[CK.C_RC_O] = CK.X_HEADER + 2 * self._n_ref + 2 * n_hist
        self._cs = np.zeros(CK.X_HEADER + 2 * self._n_ref + 2 * n_hist + 3 * n_rc)
        self._hp, self._hs = self.model.pack()
        self._hs_ff = self._hs.copy()
        self.reset()

    def reset(self) -> None:
        """Back to rest: reference model at zero, integrators empty, inverse operators virgin. In place:
        the arrays stay the same objects (the compiled tick and the control plane hold them)."""
        self._cs.fill(0.0)
        hp, hs = self.model.pack()
        self._hp[:] = hp
        self._hs[:] = hs
        self._hs_ff[:] = hs

    def bank_arrays(self) -> tuple[Any, ...]:
        """Its arrays for ``rtloop.control.bank``: parameters, state, the inverse's parameters and states,
        the input delay and the reference model's state at rest."""
        return (self._cp, self._cs, self._hp, self._hs, self._hs_ff, self._aux)

    def retune(
        self,
        k: float,
        s: float,
        lag_s: float,
        lead: bool,
        kp: float,
        ki: float,
        kd: float,
        active: bool,
    ) -> None:
        """New gains k, s (1/s) and lead (``lag_s`` s beyond the model's delay and the half-period hold;
        ``lead`` False: none) at a tick boundary, without allocating. When ``active``, the quasistatic law
        keeps its output: its second integrator is rescaled so that H = H_ff − (k+s)∫e − (1+ks)∬e is the
        same before and after (a bumpless change of gains, and of the lead through H_ff). PID gains
        (``kp``, ``ki``, ``kd``) are not this controller's."""
        CK.mrac_retune(
            self._cp, self._cs, self._aux, float(k), float(s), float(lag_s), bool(lead), bool(active)
        )
        self.lead_s = float(self._cp[CK.C_LEAD])

    def take_over(self, other: object, u_prev_v: float, ref_um: float, measurement: Measurement) -> None:
        """Become the running controller in place of ``other`` (at a tick boundary, no allocation).

        From a controller of the same family (MRAC ↔ feedforward on the same model and reference model)
        the reference model, the ẋ filter and the inverse's operator memory are copied, and a law that
        integrates starts with empty integrators: the feedforward → MRAC switch is exactly bumpless, the
        other way the correction is faded out by the caller's blend. From another kind (a PID) the
        reference model starts at rest at the present reference and the inverse keeps its own memory."""
        same = isinstance(other, MracController)
        o = other if isinstance(other, MracController) else self
        CK.mrac_take_over(
            self._cp, self._cs, self._hs, self._hs_ff, self._aux,
            o._cp, o._cs, o._hs, o._hs_ff, same, float(ref_um),
        )  # fmt: skip

    def step(self, ref_um: float, measurement: Measurement) -> float:
        """The raw control voltage (V) for this tick."""
        return float(
            CK.mrac_step(
                self._cp,
                self._cs,
                self._hp,
                self._hs,
                self._hs_ff,
                ref_um,
                measurement.x_um,
                measurement.f_n,
                measurement.t_s,
            )
        )

    @property
    def x_m_um(self) -> float:
        """Reference-model output x_m (µm) of the last step."""
        return float(self._cs[CK.X_XM])

    @property
    def e_um(self) -> float:
        """Tracking error e = x − x_m (µm) of the last step (18)."""
        return float(self._cs[CK.X_E])

    @property
    def e_integrated_um(self) -> float:
        """The error the integrators took in the last step (µm): e, or with delay compensation the
        predicted error ê = e − c(t) + c(t − τ_p)."""
        return float(self._cs[CK.X_EP])

    @property
    def e1_um_per_s(self) -> float:
        """e1 = ẋ − α (µm/s) of the last step (20)."""
        return float(self._cs[CK.X_E1])

    @property
    def h_um(self) -> float:
        """Commanded hysteresis output H (µm) of the last step (24)."""
        return float(self._cs[CK.X_H])


class FeedforwardController(MracController):
    """Baseline: the open-loop inverse-CRPI feedforward alone, u = H⁻¹[x_m + τ ẋ_m (+ F/k_s); F]."""

    def __init__(self, model: HysteresisModel, settings: MracSettings) -> None:
        st = MracSettings(**{**settings.__dict__, "preset": "feedforward"})
        super().__init__(model, st)
