"""The one registry of the unmodelled effects of DESIGN's vocabulary.

Each :class:`Effect` says: its name (the ``[plant.<name>]`` section and the ``diagnose`` vocabulary), its
parameter model (units and physical ranges, in ``sim_backends.config``), the block it acts in, the data
columns a recording needs for the effect to be identifiable (``load_coupling`` needs ``f_n``), a sampler
of random physically plausible parameters (``sample(rng)``), and the parameters a fit may vary, with bounds
and whether to search them on a log scale.

The samplers draw values a typical excitation (sines of 5–100 Hz at tens of volts, multisines, steps) at a
typical sampling rate (≥ 5 kHz) over a typical record (≥ 10 s) reveals, and that the effects do not mimic
each other: the amplifier's low-pass is second order with a visible corner, the slew limit bites on fast
large signals only, the delay is a pure shift, creep acts on seconds after a change, drift is independent
of the input, rate dependence widens the loop with the rate only, the sensor's gain and offset are static,
the initial state is the memory of an earlier drive, which the recorded drive wipes out as it travels.

Helpers: :func:`with_effect` (a config with one effect switched on with given parameters),
:func:`noise_free` (all noise off, for deterministic twins), :func:`without_effects`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from sim_backends.config import (
    EFFECT_NAMES,
    AmplifierLowpassParams,
    AmplifierSlewParams,
    CreepParams,
    EffectParams,
    InitialStateParams,
    LoadCouplingParams,
    PlantConfig,
    RateDependenceParams,
    ResonanceParams,
    SensorDelayParams,
    SensorGainOffsetParams,
    ThermalDriftParams,
)

Block = Literal["amplifier", "hysteresis", "creep", "mechanics", "sensor"]
BASE_COLUMNS: tuple[str, ...] = ("t_s", "u_v", "x_um")
DRIVE_MARGIN = 0.5


@dataclass(frozen=True)
class FitParam:
    """One parameter a fit may vary: its field name, bounds (in its unit), whether to search in log, and
    whether the plant's output is linear in it given every other parameter (``linear``: a fit solves it by
    bounded least squares with the hysteresis weights instead of searching it)."""

    name: str
    lo: float
    hi: float
    log: bool = False
    linear: bool = False
    drive_relative: bool = False
    """A voltage the fit bounds by the recorded stack voltage (:meth:`for_drive`), within ``lo``–``hi``."""
    families: tuple[str, ...] | None = None
    """The hysteresis families (``[plant.hysteresis] kind``) whose fits vary it (None: all); a fit of
    another family holds it at the configured value, because that family's state cannot tell it apart."""
    polish_only: bool = False
    """Held at the configured value while the others are searched, then refined with them by the local
    polish only: a parameter that matters to the last few per cent but would triple a grid (creep's τ_max)."""

    def for_drive(self, lo_v: float, hi_v: float) -> FitParam:
        """This parameter with a drive-relative voltage bounded to the recorded stack voltage's range
        ``lo_v``–``hi_v`` widened by ``DRIVE_MARGIN`` of its span each side (and kept within ``lo``–``hi``):
        a turning point far beyond the recorded drive leaves the same memory as one at its edge."""
        if not self.drive_relative:
            return self
        span = max(hi_v - lo_v, 1.0)
        lo = max(self.lo, lo_v - DRIVE_MARGIN * span)
        hi = min(self.hi, hi_v + DRIVE_MARGIN * span)
        return FitParam(self.name, lo, hi, self.log, self.linear, False, self.families) if hi > lo else self

    def to_unit(self, value: float) -> float:
        """``value`` mapped to [0, 1] over the bounds (log-scaled when ``log``)."""
        if self.log:
            return (math.log(value) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (value - self.lo) / (self.hi - self.lo)

    def from_unit(self, x: float) -> float:
        """The inverse of :meth:`to_unit` (``x`` clipped to [0, 1])."""
        x = min(max(float(x), 0.0), 1.0)
        if self.log:
            return math.exp(math.log(self.lo) + x * (math.log(self.hi) - math.log(self.lo)))
        return self.lo + x * (self.hi - self.lo)


Sampler = Callable[[np.random.Generator], dict[str, float]]


@dataclass(frozen=True)
class Effect:
    """One registry entry (see the module docstring)."""

    name: str
    params: type[EffectParams]
    block: Block
    needs: tuple[str, ...]
    fit: tuple[FitParam, ...]
    sampler: Sampler
    description: str
    absorbed_by_calibration: bool = False
    """The effect's parameters are a reparameterisation of a twin's own gain and zero: a twin whose
    hysteresis is refitted (its weights and zero) reproduces the effect exactly, so the effect can only be
    told apart from the twin as configured, never from a calibrated one."""

    def sample(self, rng: np.random.Generator) -> EffectParams:
        """Random physically plausible parameters, switched on."""
        return self.params(enabled=True, **self.sampler(rng))

    def default(self) -> EffectParams:
        """The model's default parameters, switched on."""
        return self.params(enabled=True)

    def identifiable(self, columns: Sequence[str]) -> bool:
        """Whether data with these columns can reveal the effect."""
        return all(c in columns for c in self.needs)

    def fit_vector(self, params: EffectParams) -> NDArray[np.float64]:
        """The fit parameters' values of ``params``, in the order of ``fit``."""
        return np.array([float(getattr(params, f.name)) for f in self.fit])

    def with_fit_vector(self, values: Sequence[float], base: EffectParams | None = None) -> EffectParams:
        """``base`` (default: the defaults) with the fit parameters set to ``values``, switched on."""
        if len(values) != len(self.fit):
            raise ValueError(f"{self.name}: expected {len(self.fit)} values, got {len(values)}")
        b = base if base is not None else self.default()
        update: dict[str, Any] = {f.name: float(v) for f, v in zip(self.fit, values, strict=True)}
        return self.params.model_validate({**b.model_dump(), **update, "enabled": True})


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _signed(rng: np.random.Generator, lo: float, hi: float, log: bool = True) -> float:
    mag = _log_uniform(rng, lo, hi) if log else float(rng.uniform(lo, hi))
    return mag if rng.random() < 0.5 else -mag


def _rate_dependence(rng: np.random.Generator) -> dict[str, float]:
    return {
        # 0.05–0.3 µm per kV/s: 1–6 µm extra half-width at the paper's 50 V, 100 Hz (20 kV/s mean)
        "half_width_um_per_kv_s": _log_uniform(rng, 0.05, 0.3),
        "threshold_v": _log_uniform(rng, 1.0, 10.0),
        "rate_tau_s": _log_uniform(rng, 1e-3, 1e-2),
    }


def _load_coupling(rng: np.random.Generator) -> dict[str, float]:
    return {
        # PZT's d33 rises or falls with compressive prestress by a few % per 100 N on a 10 mm stack
        "gain_change_per_kn": _signed(rng, 0.05, 0.3),
        "compliance_um_per_kn": _log_uniform(rng, 1.0, 10.0),
        "threshold_n": _log_uniform(rng, 2.0, 20.0),
    }


def _creep(rng: np.random.Generator) -> dict[str, float]:
    return {
        "gamma_per_decade": _log_uniform(rng, 0.005, 0.03),  # PI: "about 1 % per time decade"
        "tau_min_s": _log_uniform(rng, 0.005, 0.05),
        "tau_max_s": _log_uniform(rng, 20.0, 200.0),
    }


def _amplifier_lowpass(rng: np.random.Generator) -> dict[str, float]:
    return {
        # a piezo amplifier's small-signal bandwidth falls with the load capacitance: 0.2–2 kHz on µF stacks
        "bandwidth_hz": _log_uniform(rng, 200.0, 2000.0),
        "damping_ratio": float(rng.uniform(0.5, 1.0)),
    }


def _amplifier_slew(rng: np.random.Generator) -> dict[str, float]:
    return {
        # 20–100 mA into 4–8 µF: 2.5–25 kV/s, which bites on steps and on the paper's 50 V sines from
        # 8–80 Hz up (peak rate 2π·f·50 V)
        "current_max_a": _log_uniform(rng, 0.02, 0.1),
        "capacitance_uf": float(rng.uniform(4.0, 8.0)),
    }


def _sensor_delay(rng: np.random.Generator) -> dict[str, float]:
    return {"delay_s": _log_uniform(rng, 2e-4, 2e-3)}  # filter group delay, conversion, fieldbus


def _resonance(rng: np.random.Generator) -> dict[str, float]:
    return {
        # a stack carrying a tool holder: first mode 1–3 kHz, Q of 2.5–25
        "f_res_hz": _log_uniform(rng, 1000.0, 3000.0),
        "damping_ratio": _log_uniform(rng, 0.02, 0.2),
    }


def _thermal_drift(rng: np.random.Generator) -> dict[str, float]:
    return {
        "rate_um_per_s": _signed(rng, 0.005, 0.05),  # a mount warming by mK/s
        "tau_s": _log_uniform(rng, 100.0, 1000.0),
    }


def _sensor_gain_offset(rng: np.random.Generator) -> dict[str, float]:
    return {
        "gain_error": _signed(rng, 0.01, 0.05, log=False),
        "offset_um": _signed(rng, 0.1, 2.0, log=False),
    }


def _initial_state(rng: np.random.Generator) -> dict[str, float]:
    # a P-841-class stack (−20 … 120 V) left after earlier work: a past maximum of 40–120 V and a past
    # minimum of −20–0 V, either of them the last reversal, then switched back to 0 V
    top = float(rng.uniform(40.0, 120.0))
    bottom = float(rng.uniform(-20.0, 0.0))
    first, last = (top, bottom) if rng.random() < 0.5 else (bottom, top)
    return {"first_turn_v": first, "last_turn_v": last}


_LOAD_COLUMNS = (*BASE_COLUMNS, "f_n")

EFFECTS: dict[str, Effect] = {
    e.name: e
    for e in (
        Effect(
            "rate_dependence",
            RateDependenceParams,
            "hysteresis",
            BASE_COLUMNS,
            (
                FitParam("half_width_um_per_kv_s", 0.005, 2.0, log=True, linear=True),
                FitParam("threshold_v", 0.2, 50.0, log=True),
                FitParam("rate_tau_s", 1e-4, 0.1, log=True),
            ),
            _rate_dependence,
            "the loop widens with the voltage rate |du/dt|",
        ),
        Effect(
            "load_coupling",
            LoadCouplingParams,
            "hysteresis",
            _LOAD_COLUMNS,
            (
                FitParam("gain_change_per_kn", -0.8, 0.8),
                FitParam("compliance_um_per_kn", 0.05, 100.0, log=True, linear=True),
                FitParam("threshold_n", 0.1, 200.0, log=True),
            ),
            _load_coupling,
            "the load changes the voltage gain and adds a hysteretic load branch",
        ),
        Effect(
            "creep",
            CreepParams,
            "creep",
            BASE_COLUMNS,
            (
                # γ is the effect's size: the reading is close to linear in it, so it is searched on a linear
                # scale (on a log scale its minimum is a notch a coarse grid steps over); τ_max is held at
                # the configured value while they are searched, then polished with them: a slowest mode of
                # 20 s instead of 100 s bends a 20 s record's tail, which a drift would otherwise take
                FitParam("gamma_per_decade", 0.0, 0.1),
                FitParam("tau_min_s", 1e-3, 1.0, log=True),
                FitParam("tau_max_s", 5.0, 1.0e4, log=True, polish_only=True),
            ),
            _creep,
            "slow logarithmic-like growth after a change of voltage",
        ),
        Effect(
            "amplifier_lowpass",
            AmplifierLowpassParams,
            "amplifier",
            BASE_COLUMNS,
            (
                FitParam("bandwidth_hz", 20.0, 2.0e4, log=True),
                FitParam("damping_ratio", 0.2, 1.5),
            ),
            _amplifier_lowpass,
            "the amplifier's small-signal bandwidth (second-order low-pass)",
        ),
        Effect(
            "amplifier_slew",
            AmplifierSlewParams,
            "amplifier",
            BASE_COLUMNS,
            # only I_max / C is visible: the fit varies the current at the configured capacitance
            (FitParam("current_max_a", 1e-3, 10.0, log=True),),
            _amplifier_slew,
            "the voltage rate limit I_max / C of the amplifier's current into the stack",
        ),
        Effect(
            "sensor_delay",
            SensorDelayParams,
            "sensor",
            BASE_COLUMNS,
            (FitParam("delay_s", 0.0, 0.01),),
            _sensor_delay,
            "a transport delay of the displacement reading",
        ),
        Effect(
            "resonance",
            ResonanceParams,
            "mechanics",
            BASE_COLUMNS,
            (
                # the upper bound keeps ≥ 5 internal steps per period at the default 20 µs step
                FitParam("f_res_hz", 200.0, 7000.0, log=True),
                FitParam("damping_ratio", 1e-3, 1.0, log=True),
            ),
            _resonance,
            "the stack's first mechanical resonance (mass-spring-damper)",
        ),
        Effect(
            "thermal_drift",
            ThermalDriftParams,
            "creep",
            BASE_COLUMNS,
            # the rate is solved (linear); τ is searched too: on a 20 s record a τ of 100 s already bends
            # the drift by 10 % of its rise, which a fixed τ of 600 s leaves as a residual
            (FitParam("rate_um_per_s", -0.5, 0.5, linear=True), FitParam("tau_s", 30.0, 3000.0, log=True)),
            _thermal_drift,
            "slow input-independent drift of the displacement",
        ),
        Effect(
            "sensor_gain_offset",
            SensorGainOffsetParams,
            "sensor",
            BASE_COLUMNS,
            (
                FitParam("gain_error", -0.3, 0.3),
                FitParam("offset_um", -20.0, 20.0),
            ),
            _sensor_gain_offset,
            "a gain and offset error of the displacement sensor",
            # x_read = (1 + g)·x + o: the hysteresis weights scale with (1 + g), the zero takes o
            absorbed_by_calibration=True,
        ),
        Effect(
            "initial_state",
            InitialStateParams,
            "hysteresis",
            BASE_COLUMNS,
            (
                FitParam("first_turn_v", -1000.0, 1000.0, drive_relative=True),
                # Bouc–Wen remembers one number, h, and one excursion from rest reaches every h within the
                # rails: the last turning point stays at rest (0 V), so the fit is not degenerate
                FitParam("last_turn_v", -1000.0, 1000.0, drive_relative=True, families=("crpi",)),
            ),
            _initial_state,
            "the hysteresis memory at the start is that of a stack driven before the recording",
        ),
    )
}

if tuple(EFFECTS) != EFFECT_NAMES:  # the registry and PlantConfig's fields are one list
    raise RuntimeError("sim_backends.effects.EFFECTS must list exactly config.EFFECT_NAMES, in order")


def effect(name: str) -> Effect:
    """The registry entry of ``name``; KeyError naming the vocabulary when unknown."""
    try:
        return EFFECTS[name]
    except KeyError:
        raise KeyError(f"unknown effect {name!r}; expected one of {', '.join(EFFECT_NAMES)}") from None


def with_effect(
    config: PlantConfig,
    name: str,
    params: EffectParams | Mapping[str, Any] | None = None,
) -> PlantConfig:
    """A copy of ``config`` with the effect ``name`` switched on, with ``params`` (a params model or a
    mapping of its fields; default: the config's own values of that effect)."""
    entry = effect(name)
    current = getattr(config, name)
    if params is None:
        values: dict[str, Any] = current.model_dump()
    elif isinstance(params, EffectParams):
        values = params.model_dump()
    else:
        values = {**current.model_dump(), **dict(params)}
    values["enabled"] = True
    entry.params.model_validate(values)  # names the effect's own field when a value is out of range
    return _revalidated(config, {name: values})


def without_effects(config: PlantConfig, names: Sequence[str] | None = None) -> PlantConfig:
    """A copy of ``config`` with the effects ``names`` (default: all) switched off."""
    chosen = EFFECT_NAMES if names is None else tuple(names)
    for n in chosen:
        effect(n)
    return _revalidated(config, {n: {**getattr(config, n).model_dump(), "enabled": False} for n in chosen})


def noise_free(config: PlantConfig) -> PlantConfig:
    """A copy of ``config`` with every noise source off (displacement and load-cell noise σ = 0), for
    deterministic twins. Quantization and everything else stay as configured."""
    return _revalidated(
        config, {"sensor": {**config.sensor.model_dump(), "noise_um": 0.0, "load_noise_n": 0.0}}
    )


def _revalidated(config: PlantConfig, update: Mapping[str, Any]) -> PlantConfig:
    """``config`` with whole sections replaced, validated as a rig file's ``[plant]`` is."""
    return PlantConfig.model_validate({**config.model_dump(), **update})
