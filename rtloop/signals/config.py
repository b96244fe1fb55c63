"""Waveform settings: one vocabulary for the rig's ``[reference]`` (µm), the load actuator's and the
excitations' voltage signals (V), and whatever else a rig file or a command plays.

Each kind is one pydantic model written once; the unit is a property of where it is used, and it shows in
the keys: a reference says ``amplitude_um``, ``offset_um``, ``levels_um``; a voltage signal says
``amplitude_v``, ``offset_v``, ``levels_v``. :data:`ReferenceSpec` and :data:`VoltageSpec` are the two
discriminated unions (on ``kind``) that rig files and commands validate against; :func:`waveform_spec`
validates a dict for a unit. Each model's ``build()`` gives the :class:`rtloop.signals.Waveform` the loop
and the plant play.

Kinds: ``constant`` (``offset``), ``sine`` (``amplitude``, ``freq_hz``, ``offset``, ``phase_deg``),
``triangle``, ``multisine`` (per-component ``amplitudes`` at ``freqs_hz``, or one ``amplitude``: equal
components with Schroeder phases scaled so the peak deviation is ``amplitude``), ``chirp`` (linear sweep
``f0_hz`` → ``f1_hz`` over ``sweep_s``), ``tv_sine`` (the paper's time-varying-frequency sine, Figs. 7(a)
and 9: ``f0_hz`` → ``f1_hz`` → ``f0_hz`` every ``period_s``), ``steps`` (``levels[i]`` from ``times_s[i]``
on, ``initial`` before), ``file`` (column ``column`` of a CSV with ``t_s``). Every kind but ``steps``,
``constant`` and ``file`` fades in over ``ramp_s`` (raised cosine). Older spellings stay accepted:
``freq_hz`` for a sweep's ``f0_hz``, ``sweep_s`` for ``tv_sine``'s ``period_s``, ``offset`` for the
``initial`` level of steps.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import (
    AliasChoices,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    TypeAdapter,
    model_validator,
)

from rtloop.signals import waveforms as wf

Unit = Literal["um", "v"]
KINDS = ("constant", "sine", "triangle", "multisine", "chirp", "tv_sine", "steps", "file")
"""Every waveform kind, in the order the help lists them."""

_UNIT_FIELDS = frozenset({"amplitude", "amplitudes", "offset", "levels", "initial"})
"""Fields whose values carry the waveform's unit, and whose keys carry it as a suffix."""

_CONFIG = ConfigDict(
    extra="forbid", validate_assignment=True, populate_by_name=True, serialize_by_alias=True, defer_build=True
)
_UNIT_NAME = {"um": "µm", "v": "V"}


def _amplitude(u: Unit, default: float | None = 10.0) -> Any:
    return Field(
        default, ge=0.0, le=1.0e4, alias=f"amplitude_{u}", description=f"amplitude ({_UNIT_NAME[u]})"
    )


def _offset(u: Unit) -> Any:
    return Field(0.0, ge=-1.0e4, le=1.0e4, alias=f"offset_{u}", description=f"offset ({_UNIT_NAME[u]})")


def _amplitudes(u: Unit) -> Any:
    return Field(None, alias=f"amplitudes_{u}", description=f"per-component amplitudes ({_UNIT_NAME[u]})")


def _levels(u: Unit) -> Any:
    return Field(min_length=1, alias=f"levels_{u}", description=f"level from each time on ({_UNIT_NAME[u]})")


def _initial(u: Unit) -> Any:
    return Field(
        0.0,
        validation_alias=AliasChoices(f"initial_{u}", f"offset_{u}"),
        serialization_alias=f"initial_{u}",
        description=f"level before the first time ({_UNIT_NAME[u]})",
    )


class WaveformSpec(BaseModel):
    """Base of every waveform kind: ``kind`` and the fade-in."""

    model_config = _CONFIG
    UNIT: ClassVar[Unit] = "um"
    kind: str
    ramp_s: float = Field(0.0, ge=0.0, description="raised-cosine fade-in (s)")

    @model_validator(mode="before")
    @classmethod
    def _one_unit(cls, data: Any) -> Any:
        # a voltage signal must not take µm keys (and the reverse): name the key and the expected one
        if isinstance(data, dict):
            other = "v" if cls.UNIT == "um" else "um"
            for key in data:
                stem, _, suffix = str(key).rpartition("_")
                if suffix == other and stem in _UNIT_FIELDS:
                    raise ValueError(f"{key}: this waveform is in {cls.UNIT}; expected {stem}_{cls.UNIT}")
        return data

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        """The waveform of these settings (``base_dir``: where a file waveform's path is relative to)."""
        raise NotImplementedError

    def max_freq_hz(self) -> float:
        """The highest frequency the waveform holds by design (Hz); 0 for constant, steps and files."""
        return 0.0

    def peak_deviation(self) -> float:
        """The largest distance from ``offset`` the waveform reaches by design (its unit); nan for a file."""
        return 0.0

    def design_frequencies_hz(self) -> list[float]:
        """The frequencies the waveform is made of by design (Hz): its frequency, its components, or a
        sweep's band at a few points; none for constant, steps and files."""
        f = self.max_freq_hz()
        return [f] if f > 0 else []

    def centre(self) -> float:
        """The level the waveform swings about (its unit)."""
        return float(getattr(self, "offset", 0.0))

    def repeat_s(self) -> float:
        """The period (s) after which the waveform repeats exactly, by design; 0 when it does not (a
        constant, steps, a sweep, a multisine, a file)."""
        return 0.0


class ConstantSpec(WaveformSpec):
    """A constant level."""

    kind: Literal["constant"] = "constant"
    offset: float

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        return wf.Steps([0.0], [self.offset], self.offset)


class SineSpec(WaveformSpec):
    """``offset + amplitude·sin(2π·freq_hz·t + phase)``."""

    kind: Literal["sine"] = "sine"
    amplitude: float
    freq_hz: float = Field(5.0, gt=0.0, le=1.0e6, description="frequency (Hz)")
    offset: float
    phase_deg: float = Field(
        0.0, ge=-360.0, le=360.0, description="phase at t = 0 (deg; −90: from the bottom)"
    )

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        phase = math.radians(self.phase_deg)
        return wf.Sine(self.amplitude, self.freq_hz, self.offset, phase, ramp_s=self.ramp_s)

    def max_freq_hz(self) -> float:
        return self.freq_hz

    def peak_deviation(self) -> float:
        return self.amplitude

    def repeat_s(self) -> float:
        return 1.0 / self.freq_hz


class TriangleSpec(WaveformSpec):
    """Symmetric triangle between ``offset ± amplitude`` at ``freq_hz``, from ``offset`` rising."""

    kind: Literal["triangle"] = "triangle"
    amplitude: float
    freq_hz: float = Field(5.0, gt=0.0, le=1.0e6, description="frequency (Hz)")
    offset: float

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        return wf.Triangle(self.amplitude, self.freq_hz, self.offset, ramp_s=self.ramp_s)

    def max_freq_hz(self) -> float:
        return self.freq_hz

    def peak_deviation(self) -> float:
        return self.amplitude

    def repeat_s(self) -> float:
        return 1.0 / self.freq_hz


class MultiSineSpec(WaveformSpec):
    """``offset + Σ a_k·sin(2π f_k t + φ_k)`` with Schroeder phases: per-component ``amplitudes``, or
    equal components scaled so the peak deviation is ``amplitude``."""

    kind: Literal["multisine"] = "multisine"
    freqs_hz: list[Annotated[float, Field(gt=0.0, le=1.0e6)]] = Field(
        min_length=1, description="component frequencies (Hz)"
    )
    amplitudes: list[float] | None
    amplitude: float | None
    offset: float

    @model_validator(mode="after")
    def _amplitudes(self) -> MultiSineSpec:
        u = self.UNIT
        if self.amplitudes is not None:
            if self.amplitude is not None:
                raise ValueError(f"give amplitude_{u} (the peak) or amplitudes_{u} (per component), not both")
            if len(self.amplitudes) != len(self.freqs_hz):
                raise ValueError(f"amplitudes_{u} and freqs_hz must have the same length")
        elif self.amplitude is None:
            raise ValueError(f"multisine needs amplitude_{u} (the peak) or amplitudes_{u} (per component)")
        return self

    def _component_amplitudes(self) -> list[float]:
        if self.amplitudes is not None:
            return list(self.amplitudes)
        unit = wf.MultiSine([1.0] * len(self.freqs_hz), self.freqs_hz)
        # the peak of the unit-amplitude sum over two periods of the lowest frequency, finely sampled
        f_lo, f_hi = min(self.freqs_hz), max(self.freqs_hz)
        n = int(min(2e6, max(1000.0, 40.0 * f_hi / f_lo)))
        peak = float(np.max(np.abs(unit.sample(np.linspace(0.0, 2.0 / f_lo, n)))))
        return [float(self.amplitude or 0.0) / peak] * len(self.freqs_hz)

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        return wf.MultiSine(self._component_amplitudes(), self.freqs_hz, self.offset, ramp_s=self.ramp_s)

    def max_freq_hz(self) -> float:
        return max(self.freqs_hz)

    def design_frequencies_hz(self) -> list[float]:
        return sorted(self.freqs_hz)

    def peak_deviation(self) -> float:
        if self.amplitudes is None:
            return float(self.amplitude or 0.0)
        return float(sum(abs(a) for a in self.amplitudes))  # a bound: the phases may not line up


class ChirpSpec(WaveformSpec):
    """Linear sweep ``f0_hz`` → ``f1_hz`` over ``sweep_s`` about ``offset``, then ``f1_hz``."""

    kind: Literal["chirp"] = "chirp"
    amplitude: float
    f0_hz: float = Field(
        5.0, gt=0.0, le=1.0e6, validation_alias=AliasChoices("f0_hz", "freq_hz"), description="start (Hz)"
    )
    f1_hz: float = Field(100.0, gt=0.0, le=1.0e6, description="end frequency (Hz)")
    sweep_s: float = Field(2.0, gt=0.0, description="sweep length (s)")
    offset: float

    def design_frequencies_hz(self) -> list[float]:
        return np.geomspace(min(self.f0_hz, self.f1_hz), max(self.f0_hz, self.f1_hz), 8).tolist()

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        return wf.Chirp(self.amplitude, self.f0_hz, self.f1_hz, self.sweep_s, self.offset, ramp_s=self.ramp_s)

    def max_freq_hz(self) -> float:
        return max(self.f0_hz, self.f1_hz)

    def peak_deviation(self) -> float:
        return self.amplitude


class TvSineSpec(WaveformSpec):
    """The paper's time-varying-frequency sine (Figs. 7(a), 9): ``f0_hz`` → ``f1_hz`` → ``f0_hz`` every
    ``period_s`` (see :class:`rtloop.signals.TimeVaryingSine`)."""

    kind: Literal["tv_sine"] = "tv_sine"
    amplitude: float
    f0_hz: float = Field(
        5.0, gt=0.0, le=1.0e6, validation_alias=AliasChoices("f0_hz", "freq_hz"), description="lowest (Hz)"
    )
    f1_hz: float = Field(100.0, gt=0.0, le=1.0e6, description="highest frequency (Hz)")
    period_s: float = Field(
        2.0,
        gt=0.0,
        validation_alias=AliasChoices("period_s", "sweep_s"),
        description="one sweep f0→f1→f0 (s)",
    )
    offset: float

    def design_frequencies_hz(self) -> list[float]:
        return np.geomspace(min(self.f0_hz, self.f1_hz), max(self.f0_hz, self.f1_hz), 8).tolist()

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        return wf.TimeVaryingSine(
            self.amplitude, self.f0_hz, self.f1_hz, self.period_s, self.offset, ramp_s=self.ramp_s
        )

    def max_freq_hz(self) -> float:
        return max(self.f0_hz, self.f1_hz)

    def peak_deviation(self) -> float:
        return self.amplitude


class StepsSpec(WaveformSpec):
    """Piecewise constant: ``levels[i]`` from ``times_s[i]`` on, ``initial`` before the first."""

    kind: Literal["steps"] = "steps"
    times_s: list[float] = Field(min_length=1, description="switching times (s)")
    levels: list[float]
    initial: float

    @model_validator(mode="after")
    def _lengths(self) -> StepsSpec:
        if len(self.times_s) != len(self.levels):
            raise ValueError(f"times_s and levels_{self.UNIT} must have the same length")
        if any(b <= a for a, b in zip(self.times_s, self.times_s[1:], strict=False)):
            raise ValueError("times_s must be strictly increasing")
        return self

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        return wf.Steps(self.times_s, self.levels, self.initial)

    def peak_deviation(self) -> float:
        return max(abs(v - self.initial) for v in self.levels)

    def centre(self) -> float:
        return self.initial


class FileSpec(WaveformSpec):
    """Column ``column`` of a CSV file with a ``t_s`` column, linearly interpolated (held at its ends)."""

    kind: Literal["file"] = "file"
    path: str = Field(description="CSV file (relative to the rig file)")
    column: str | None = Field(None, description="the column to play (default x_um for µm, u_v for V)")

    def build(self, base_dir: Path | None = None) -> wf.Waveform:
        from rtloop.telemetry.tables import read_table  # only a file waveform reads a file

        p = Path(self.path).expanduser()
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        column = self.column or ("x_um" if self.UNIT == "um" else "u_v")
        table = read_table(p, required=("t_s", column))
        return wf.Tabulated(table["t_s"], table[column])

    def peak_deviation(self) -> float:
        return math.nan


# ---------------------------------------------------------------------------------- the two units
class ConstantUm(ConstantSpec):
    UNIT = "um"
    offset: float = Field(0.0, alias="offset_um", description="the level (µm)")


class SineUm(SineSpec):
    UNIT = "um"
    amplitude: float = _amplitude("um")
    offset: float = _offset("um")


class TriangleUm(TriangleSpec):
    UNIT = "um"
    amplitude: float = _amplitude("um")
    offset: float = _offset("um")


class MultiSineUm(MultiSineSpec):
    UNIT = "um"
    amplitudes: list[float] | None = _amplitudes("um")
    amplitude: float | None = _amplitude("um", None)
    offset: float = _offset("um")


class ChirpUm(ChirpSpec):
    UNIT = "um"
    amplitude: float = _amplitude("um")
    offset: float = _offset("um")


class TvSineUm(TvSineSpec):
    UNIT = "um"
    amplitude: float = _amplitude("um")
    offset: float = _offset("um")


class StepsUm(StepsSpec):
    UNIT = "um"
    levels: list[float] = _levels("um")
    initial: float = _initial("um")


class FileUm(FileSpec):
    UNIT = "um"


class ConstantV(ConstantSpec):
    UNIT = "v"
    offset: float = Field(0.0, alias="offset_v", description="the level (V)")


class SineV(SineSpec):
    UNIT = "v"
    amplitude: float = _amplitude("v")
    offset: float = _offset("v")


class TriangleV(TriangleSpec):
    UNIT = "v"
    amplitude: float = _amplitude("v")
    offset: float = _offset("v")


class MultiSineV(MultiSineSpec):
    UNIT = "v"
    amplitudes: list[float] | None = _amplitudes("v")
    amplitude: float | None = _amplitude("v", None)
    offset: float = _offset("v")


class ChirpV(ChirpSpec):
    UNIT = "v"
    amplitude: float = _amplitude("v")
    offset: float = _offset("v")


class TvSineV(TvSineSpec):
    UNIT = "v"
    amplitude: float = _amplitude("v")
    offset: float = _offset("v")


class StepsV(StepsSpec):
    UNIT = "v"
    levels: list[float] = _levels("v")
    initial: float = _initial("v")


class FileV(FileSpec):
    UNIT = "v"


ReferenceSpec = Annotated[
    ConstantUm | SineUm | TriangleUm | MultiSineUm | ChirpUm | TvSineUm | StepsUm | FileUm,
    Field(discriminator="kind"),
]
"""A position waveform (µm): the rig's ``[reference]``."""


def _voltage_kind(value: Any) -> str | None:
    # a voltage signal without a kind is a sine, as it always was in rig files
    if isinstance(value, dict):
        return str(value.get("kind", "sine"))
    return getattr(value, "kind", None)


VoltageSpec = Annotated[
    Annotated[ConstantV, Tag("constant")]
    | Annotated[SineV, Tag("sine")]
    | Annotated[TriangleV, Tag("triangle")]
    | Annotated[MultiSineV, Tag("multisine")]
    | Annotated[ChirpV, Tag("chirp")]
    | Annotated[TvSineV, Tag("tv_sine")]
    | Annotated[StepsV, Tag("steps")]
    | Annotated[FileV, Tag("file")],
    Discriminator(_voltage_kind),
]
"""A voltage waveform (V): the load actuator's command, an excitation (``kind`` defaults to sine)."""

_ADAPTERS: dict[str, TypeAdapter[Any]] = {}


def waveform_spec(data: dict[str, Any], unit: Unit) -> WaveformSpec:
    """``data`` validated as a waveform in ``unit`` (raises pydantic's ValidationError)."""
    if unit not in _ADAPTERS:
        _ADAPTERS[unit] = TypeAdapter(ReferenceSpec if unit == "um" else VoltageSpec)
    spec: WaveformSpec = _ADAPTERS[unit].validate_python(data)
    return spec


def spec_fields(kind: str) -> tuple[str, ...]:
    """The unit-free field names a waveform of ``kind`` takes (for commands that build one from options)."""
    cls = {c.model_fields["kind"].default: c for c in WaveformSpec.__subclasses__()}[kind]
    return tuple(name for name in cls.model_fields if name != "kind")
