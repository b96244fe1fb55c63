"""The ``[plant]`` section of a rig file: the simulated plant's blocks and effects (pydantic).

The plant is amplifier → hysteresis → creep → mechanics → sensor (DESIGN, Seams: Plant block). Each block
has a sub-section with its base parameters (``[plant.amplifier]``, ``[plant.hysteresis]``,
``[plant.mechanics]``, ``[plant.sensor]``, ``[plant.load_actuator]``), and each unmodelled effect of
DESIGN's vocabulary has one named by it (``[plant.creep]``, ``[plant.resonance]``, ...) with ``enabled``
and its parameters, so ``--set plant.creep.enabled=true`` switches it on. ``sim_backends.effects`` is the
registry that says which block each effect acts in and how a fit may vary it.

This module imports nothing heavy (no numba, no scipy): every ``rtloop`` command loads it with the rig file.

Units: time s, voltage V, displacement µm, force N, stiffness N/µm; every key carries its unit.
Sign convention: a compressive load on the stack is positive and reduces its extension x.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationInfo,
    field_validator,
    model_validator,
)

from rtloop.signals.config import ConstantV, VoltageSpec


class _Params(BaseModel):
    """Base of every plant sub-section: unknown keys are errors, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, defer_build=True)


class EffectParams(_Params):
    """Base of an unmodelled effect's section: ``enabled`` switches it on (off by default)."""

    enabled: bool = Field(False, description="switch the effect on")


# =========================================================================================== amplifier
class AmplifierParams(_Params):
    """The amplifier's base behaviour: u_stack = clamp(gain_ratio · u, [u_min_v, u_max_v]).

    Every rtloop voltage is the stack voltage the controller asks for; ``gain_ratio`` is the amplifier's
    actual gain over its nominal one (1.0 ideal). The rails are the amplifier's output range.
    """

    gain_ratio: float = Field(1.0, ge=0.5, le=1.5, description="actual / nominal amplifier gain (1 = ideal)")
    u_min_v: float = Field(-20.0, ge=-1000.0, le=1000.0, description="lowest output voltage (V)")
    u_max_v: float = Field(120.0, ge=-1000.0, le=1000.0, description="highest output voltage (V)")

    @model_validator(mode="after")
    def _rails(self) -> AmplifierParams:
        if not self.u_max_v > self.u_min_v:
            raise ValueError(f"u_max_v ({self.u_max_v}) must be greater than u_min_v ({self.u_min_v})")
        return self


class AmplifierLowpassParams(EffectParams):
    """``amplifier_lowpass``: the small-signal bandwidth of the amplifier driving the stack capacitance,
    a second-order low-pass ω²/(s² + 2ζωs + ω²) with ω = 2π·bandwidth_hz."""

    bandwidth_hz: float = Field(3000.0, ge=10.0, le=1.0e6, description="-3 dB-class corner ω/2π (Hz)")
    damping_ratio: float = Field(0.7, ge=0.1, le=2.0, description="ζ of the output stage")


class AmplifierSlewParams(EffectParams):
    """``amplifier_slew``: the output current limit I_max into the stack capacitance C limits the voltage
    rate to |du/dt| ≤ I_max / C."""

    current_max_a: float = Field(2.0, ge=1.0e-4, le=100.0, description="I_max, peak output current (A)")
    capacitance_uf: float = Field(6.0, ge=1.0e-3, le=1.0e4, description="C, stack capacitance (µF)")

    @property
    def slew_v_per_s(self) -> float:
        """I_max / C (V/s)."""
        return self.current_max_a / (self.capacitance_uf * 1e-6)


# =========================================================================================== hysteresis
class BoucWenParams(_Params):
    """The Bouc–Wen hysteresis family (classic, n = 1; Low & Guo 2009 form), optionally asymmetric.

    z = d·u + d₂·u² − h,   ḣ = α·d·u̇ − β·|u̇|·h − γ·u̇·|h|   (u the stack voltage in V, z in µm).

    Rate independent; integrated exactly per step (the ODE in h is linear in the voltage travelled while
    the signs of u̇ and h hold). The steady loop width of a large excursion approaches 2·α·d/(β + γ).
    Structurally different from the PI family, so a controller can be tested against a plant that does not
    share its model. Well-posed (bounded h) for β > 0 and |γ| ≤ β.
    """

    kind: Literal["bouc_wen"] = "bouc_wen"
    d_um_per_v: float = Field(1.15, gt=0.0, le=20.0, description="d: large-signal slope of z on u (µm/V)")
    d2_um_per_v2: float = Field(
        0.0, ge=-0.05, le=0.05, description="d₂: quadratic gain term, makes loops asymmetric (µm/V²)"
    )
    alpha: float = Field(0.3, ge=0.0, le=1.0, description="α: share of d that goes into the hysteresis")
    beta_per_v: float = Field(0.02, gt=0.0, le=10.0, description="β: loop shape (1/V)")
    gamma_per_v: float = Field(0.0, ge=-10.0, le=10.0, description="γ: loop asymmetry, |γ| ≤ β (1/V)")

    @model_validator(mode="after")
    def _well_posed(self) -> BoucWenParams:
        if abs(self.gamma_per_v) > self.beta_per_v:
            raise ValueError(f"|gamma_per_v| ({self.gamma_per_v}) must not exceed beta_per_v")
        return self


class CrpiParams(_Params):
    """The CRPI family of ``rtloop.hysteresis`` (paper (1)–(10)): from a model file (JSON, relative to the
    rig file) or inline model parameters as the model file stores them."""

    kind: Literal["crpi"] = "crpi"
    model: str | None = Field(None, description="hysteresis model file (JSON), relative to the rig file")
    parameters: dict[str, Any] | None = Field(
        None, description="inline model: the 'params' object of a model file (kind, h1, output, ...)"
    )

    @model_validator(mode="after")
    def _one_source(self) -> CrpiParams:
        if (self.model is None) == (self.parameters is None):
            raise ValueError("give exactly one of model (a model file) or parameters (inline)")
        return self


def _hysteresis_tag(v: Any) -> str:
    """Bouc–Wen unless ``kind`` says otherwise (so a section without ``kind`` is the default family)."""
    kind = v.get("kind", "bouc_wen") if isinstance(v, dict) else getattr(v, "kind", "bouc_wen")
    return str(kind)


HYSTERESIS_KINDS: tuple[str, ...] = ("bouc_wen", "crpi")
"""The tags of the hysteresis families (dropped from error locations: ``plant.hysteresis.<field>``)."""

HysteresisParams = Annotated[
    Annotated[BoucWenParams, Tag("bouc_wen")] | Annotated[CrpiParams, Tag("crpi")],
    Discriminator(_hysteresis_tag),
]


class RateDependenceParams(EffectParams):
    """``rate_dependence``: the loop widens with the voltage rate (paper (3)–(4): the dynamic weights).

    Acts in the hysteresis block for either family by adding one rate-weighted play operator (1):
    z += c · ρ/1000 · (F_r[u] − u)/r, with ρ = |u̇| low-passed over ``rate_tau_s``. On a monotonic stretch
    (F_r[u] − u) = ∓r, so the loop's half-width grows by ``half_width_um_per_kv_s`` µm per kV/s of rate,
    with rounded corners over 2r after each reversal.
    """

    half_width_um_per_kv_s: float = Field(
        0.1, ge=0.0, le=10.0, description="c: added loop half-width per kV/s of |u̇| (µm/(kV/s))"
    )
    threshold_v: float = Field(5.0, ge=0.01, le=100.0, description="r: play threshold of the added loop (V)")
    rate_tau_s: float = Field(5e-3, ge=1e-5, le=1.0, description="time constant of the |u̇| filter (s)")


class LoadCouplingParams(EffectParams):
    """``load_coupling``: the load changes the stack's voltage gain and adds a hysteretic load branch
    (paper (8), (10): H2[F] and the cross-coupling Λ[u, F]), for either hysteresis family:

    z = z_u · (1 + g·F/1000) − c/1000 · F_r[F]

    with F the compressive load (N), g ``gain_change_per_kn``, c ``compliance_um_per_kn`` (on top of the
    stack's elastic 1/k_s) and F_r the play operator (1) on the load with threshold ``threshold_n``,
    counted from the load at reset (the sensors are zeroed under it). z_u is the family's output (for a
    CRPI model, its offset included).
    """

    gain_change_per_kn: float = Field(
        -0.05, ge=-0.9, le=0.9, description="g: relative change of the voltage gain per kN of load (1/kN)"
    )
    compliance_um_per_kn: float = Field(
        2.0, ge=0.0, le=1000.0, description="c: hysteretic load-branch compliance (µm/kN)"
    )
    threshold_n: float = Field(10.0, ge=0.0, le=1.0e4, description="r: play threshold of the load branch (N)")


# =========================================================================================== creep
class CreepParams(EffectParams):
    """``creep``: logarithmic-like growth after a step, as PI's x(t) ≈ x₀·(1 + γ·log₁₀(t/t₀)).

    ``n_modes`` first-order modes with time constants log-spaced from ``tau_min_s`` to ``tau_max_s`` act on
    the hysteretic strain z: z_c = z + Σ a·m_i, ṁ_i = (z − m_i)/τ_i, all a = γ·log₁₀(τ_max/τ_min)/(n − 1),
    so a step grows by about γ per decade of time between τ_min and τ_max and settles beyond.
    """

    gamma_per_decade: float = Field(0.01, ge=0.0, le=0.5, description="γ: growth per decade of time")
    tau_min_s: float = Field(0.01, ge=1e-4, le=1.0e3, description="shortest mode's time constant (s)")
    tau_max_s: float = Field(100.0, ge=1e-3, le=1.0e5, description="longest mode's time constant (s)")
    n_modes: int = Field(5, ge=2, le=8, description="number of first-order modes")

    @model_validator(mode="after")
    def _taus(self) -> CreepParams:
        if not self.tau_max_s > self.tau_min_s:
            raise ValueError("tau_max_s must be greater than tau_min_s")
        return self


class ThermalDriftParams(EffectParams):
    """``thermal_drift``: slow, input-independent growth of the free strain as the stage warms up,
    drift(t) = rate·τ·(1 − e^(−t/τ)) from the plant's reset: initial rate ``rate_um_per_s``, settling with
    ``tau_s``."""

    rate_um_per_s: float = Field(0.002, ge=-10.0, le=10.0, description="initial drift rate (µm/s)")
    tau_s: float = Field(600.0, ge=1.0, le=1.0e6, description="thermal time constant τ (s)")


# =========================================================================================== mechanics
class MechanicsParams(_Params):
    """The stack's mechanics (paper (13)–(15)): m·ẍ = k_s·(z − x) − c·ẋ − F, F the compressive load.

    Without ``resonance`` the mass is neglected: x = z − F/k_s, i.e. F = (z − x)·k_s, the paper's (34) seen
    from the stack (free minus actual displacement times stiffness).
    """

    k_s_n_per_um: float = Field(60.0, ge=0.1, le=1.0e4, description="k_s: stack stiffness (N/µm); paper §IV")


class ResonanceParams(EffectParams):
    """``resonance``: the stack's first resonance, from the effective mass m = k_s/(2π·f_res_hz)² (of the
    unloaded stack) and viscous damping ζ. A stiff load path k_l raises it to f_res·√(1 + k_l/k_s)."""

    f_res_hz: float = Field(6500.0, ge=50.0, le=1.0e5, description="first resonance of the stack alone (Hz)")
    damping_ratio: float = Field(0.05, ge=1e-4, le=2.0, description="ζ of the first mode")


class LoadActuatorParams(_Params):
    """The loading actuator of the paper's rig (Fig. 5; eq. (34)): a second stack, commanded by its own
    voltage signal, pressing on the tested stack through a load cell.

    Its free stroke is x_l = gain_um_per_v · u_l; the tested stack pushes it back by its own extension, so
    its actual displacement is x_a = −x, and the force is (34): F = preload_n + (x_l − x_a)·k_l. F is
    compressive-positive and reduces x; the sensors are zeroed with the preload applied (x = 0 at
    x_l = 0). The two are bonded through the load cell, so F may go below zero (tension).
    """

    enabled: bool = Field(False, description="a load actuator (and its load cell) is mounted")
    gain_um_per_v: float = Field(0.133, ge=0.0, le=20.0, description="free stroke of the load stack (µm/V)")
    k_l_n_per_um: float = Field(5.0, ge=0.0, le=1.0e4, description="k_l: stiffness of the load path (N/µm)")
    preload_n: float = Field(0.0, ge=0.0, le=1.0e4, description="static preload (N)")
    signal: VoltageSpec = Field(
        default_factory=ConstantV, description="the load stack's voltage command (rtloop.signals.config)"
    )


# =========================================================================================== sensor
class SensorParams(_Params):
    """The displacement sensor and the load cell, with the converter that reads them.

    x channel: low-pass (first order, ``bandwidth_hz``; none: off), noise σ = ``noise_um`` (white, per
    internal step), quantization to ``resolution_um`` (the ADC step; 0: none), saturation at the converter's
    range [x_min_um, x_max_um]. Load cell: noise ``load_noise_n``, step ``load_resolution_n``.
    """

    bandwidth_hz: float | None = Field(None, gt=0.0, le=1.0e6, description="sensor low-pass corner (Hz)")
    noise_um: float = Field(0.0, ge=0.0, le=100.0, description="σ of the displacement noise (µm)")
    resolution_um: float = Field(0.0, ge=0.0, le=100.0, description="ADC step of the displacement (µm)")
    x_min_um: float = Field(-math.inf, description="lowest displacement the converter reads (µm)")
    x_max_um: float = Field(math.inf, description="highest displacement the converter reads (µm)")
    load_noise_n: float = Field(0.0, ge=0.0, le=1.0e4, description="σ of the load-cell noise (N)")
    load_resolution_n: float = Field(0.0, ge=0.0, le=1.0e4, description="ADC step of the load (N)")

    @model_validator(mode="after")
    def _range(self) -> SensorParams:
        if not self.x_max_um > self.x_min_um:
            raise ValueError("x_max_um must be greater than x_min_um")
        return self


class SensorDelayParams(EffectParams):
    """``sensor_delay``: transport delay of the displacement reading (conversion, filtering, bus), exact
    at multiples of the internal step and linearly interpolated between."""

    delay_s: float = Field(1e-4, ge=0.0, le=0.05, description="transport delay (s)")


class SensorGainOffsetParams(EffectParams):
    """``sensor_gain_offset``: calibration error of the displacement sensor,
    x_read = (1 + gain_error)·x + offset_um."""

    gain_error: float = Field(0.005, ge=-0.5, le=0.5, description="relative gain error")
    offset_um: float = Field(0.05, ge=-100.0, le=100.0, description="offset (µm)")


class InitialStateParams(EffectParams):
    """``initial_state``: the hysteresis memory at t = 0 is that of a stack driven before the recording.

    Before the plant's reset the stack voltage went, slowly (no rate effect), from the rest voltage
    (the reset's, 0 V commanded) to ``first_turn_v``, then to ``last_turn_v``, then back to rest; the
    hysteresis family starts from the memory this leaves (Bouc–Wen's h; the play operators (1) of a CRPI
    model's voltage branch). Turning points on opposite sides of the rest voltage are a past maximum and
    minimum, the last one the last reversal; on the same side only the farther one is a turning point (the
    operators remember the extremes of a path, not the path). The added play operator of
    ``rate_dependence`` and the load branch start virgin (at rest neither remembers the drive).
    """

    first_turn_v: float = Field(
        100.0, ge=-1000.0, le=1000.0, description="the earlier turning point of the earlier drive (V)"
    )
    last_turn_v: float = Field(
        0.0, ge=-1000.0, le=1000.0, description="its last turning point, the last reversal (V)"
    )

    @property
    def past_max_v(self) -> float:
        """The highest voltage of the earlier drive, counted from a rest at 0 V (V)."""
        return max(self.first_turn_v, self.last_turn_v, 0.0)

    @property
    def past_min_v(self) -> float:
        """The lowest voltage of the earlier drive, counted from a rest at 0 V (V)."""
        return min(self.first_turn_v, self.last_turn_v, 0.0)


# =========================================================================================== plant
EFFECT_NAMES: tuple[str, ...] = (
    "rate_dependence",
    "load_coupling",
    "creep",
    "amplifier_lowpass",
    "amplifier_slew",
    "sensor_delay",
    "resonance",
    "thermal_drift",
    "sensor_gain_offset",
    "initial_state",
)
"""DESIGN's vocabulary of unmodelled effects: each is a field of :class:`PlantConfig` of the same name."""


class PlantConfig(BaseModel):
    """The simulated plant: internal step, the blocks' base parameters, and one section per effect.

    The defaults are an ideal plant (no effect, no noise, no load actuator) with a P-841-class stack;
    ``configs/sim.toml`` describes a realistic bench.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, defer_build=True)

    seed: int = Field(0, ge=0, description="seed of every noise source in the plant")
    internal_step_s: float = Field(
        2e-5, ge=1e-7, le=1e-2, description="fixed internal step h; any dt is sub-stepped in h (s)"
    )
    amplifier: AmplifierParams = Field(default_factory=AmplifierParams)
    hysteresis: HysteresisParams = Field(default_factory=BoucWenParams)
    mechanics: MechanicsParams = Field(default_factory=MechanicsParams)
    sensor: SensorParams = Field(default_factory=SensorParams)
    load_actuator: LoadActuatorParams = Field(default_factory=LoadActuatorParams)

    rate_dependence: RateDependenceParams = Field(default_factory=RateDependenceParams)
    load_coupling: LoadCouplingParams = Field(default_factory=LoadCouplingParams)
    creep: CreepParams = Field(default_factory=CreepParams)
    amplifier_lowpass: AmplifierLowpassParams = Field(default_factory=AmplifierLowpassParams)
    amplifier_slew: AmplifierSlewParams = Field(default_factory=AmplifierSlewParams)
    sensor_delay: SensorDelayParams = Field(default_factory=SensorDelayParams)
    resonance: ResonanceParams = Field(default_factory=ResonanceParams)
    thermal_drift: ThermalDriftParams = Field(default_factory=ThermalDriftParams)
    sensor_gain_offset: SensorGainOffsetParams = Field(default_factory=SensorGainOffsetParams)
    initial_state: InitialStateParams = Field(default_factory=InitialStateParams)

    @field_validator("resonance")
    @classmethod
    def _resolvable(cls, v: ResonanceParams, info: ValidationInfo) -> ResonanceParams:
        h = info.data.get("internal_step_s")
        # ≥ 5 internal steps per period of the (possibly load-stiffened) first mode
        if v.enabled and h is not None and v.f_res_hz * h > 0.2 / math.sqrt(2.0):
            raise ValueError(
                f"f_res_hz ({v.f_res_hz:g}) needs internal_step_s ≤ {0.2 / math.sqrt(2.0) / v.f_res_hz:.3g} s"
                f" (it is {h:g} s)"
            )
        return v

    def enabled_effects(self) -> list[str]:
        """The names of the effects switched on, in DESIGN's order."""
        return [name for name in EFFECT_NAMES if getattr(self, name).enabled]

    @property
    def has_load_sensor(self) -> bool:
        """A load cell is mounted (with the load actuator)."""
        return self.load_actuator.enabled
