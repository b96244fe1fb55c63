"""The Driver seam: the one interface every kind of rig hardware is reached through.

A driver is a context manager. ``open()`` acquires the transport, ``read()`` returns the latest
:class:`Measurement`, ``write(volts)`` commands the amplifier input (or the controller's voltage),
``safe_state()`` drives the output to the safe voltage as far as the transport allows, ``close()`` releases
everything and is idempotent. ``limits`` are the hardware's own ranges; every driver clamps what it writes
to them itself (defence in depth behind the safety supervisor). ``identity()`` names the device (its own
answer where it has one: GCS ``*IDN?``, the comedi board name), ``transport`` says how it is reached.

Device-timed playback (optional, ``device_timed = True``): a device that can time a waveform itself (a
controller's wave generator and data recorder, the simulated plant's own fine grid) plans its grid
(``plan_timed``: how many output points at what rate, how many recorded samples), plays a table the host
computed for that grid and returns what it recorded (``play_timed``), free of host jitter.

Hot-path contract: ``read`` and ``write`` are called once per tick. They must not allocate beyond what the
transport needs: ``read`` updates and returns the same :class:`Measurement` object each time (valid until
the next call). Failures raise the typed errors below, never a bare exception.
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

# Measurement.status bit flags.
STATUS_OK = 0
STATUS_STALE = 1  # the device returned its previous sample again (no new conversion)
STATUS_SATURATED = 2  # a sensor reading at the end of its range
STATUS_DEVICE_ERROR = 4  # the device reported an error with this sample
STATUS_NO_LOAD = 8  # this rig has no load sensor: f_n is nan


class DriverError(Exception):
    """A driver failure during a run (exit status 3 when it ends one). ``partial``: what a device-timed
    playback had recorded before the failure (``play_timed`` reads the device's recorder as it plays, so
    a device that stops answering leaves the samples read so far), None when there is none."""

    partial: TimedRecord | None = None


class DriverTimeout(DriverError, TimeoutError):
    """The device did not answer within the driver's timeout.

    Also a builtin :class:`TimeoutError`, as python-can's timeouts are, so code that handles timeouts of
    any kind handles this one (and, since ``TimeoutError`` is an ``OSError``, so does ``except OSError``)."""


class TransportError(DriverError):
    """The transport failed: port closed, socket reset, bus off, library call failed."""


class DeviceReplyError(DriverError):
    """The device answered, but not with what the protocol allows (garbled, partial, wrong field)."""


class DeviceFault(DriverError):
    """The device reported an error of its own (an error code, an error frame)."""


@dataclass(slots=True)
class Measurement:
    """One sample from the rig.

    ``t_s``: time of the sample on the loop's clock (s); ``x_um``: displacement (µm); ``f_n``: external load
    (N, nan when the rig has no load sensor); ``status``: OR of the ``STATUS_*`` flags.
    """

    t_s: float = 0.0
    x_um: float = 0.0
    f_n: float = math.nan
    status: int = STATUS_OK


@dataclass(frozen=True, slots=True)
class HardwareLimits:
    """What the hardware can take and report: output voltage range (V) and sensor range (µm)."""

    u_min_v: float
    u_max_v: float
    x_min_um: float = -math.inf
    x_max_um: float = math.inf

    def clamp(self, volts: float) -> float:
        """``volts`` clamped into [u_min_v, u_max_v]; nan becomes the lower bound's side of zero."""
        if volts != volts:  # nan: the only value not equal to itself
            return min(max(0.0, self.u_min_v), self.u_max_v)
        return min(max(volts, self.u_min_v), self.u_max_v)


class DriverSettings(BaseModel):
    """Base of each driver's ``[driver]`` section model; ``kind`` is consumed by the registry."""

    model_config = ConfigDict(extra="forbid", defer_build=True)

    timeout_s: float = 0.05


class OutputRangeSettings(DriverSettings):
    """Settings of a device that takes its voltage range from the rig file (a controller that amplifies
    itself: GCS, CAN); ``limits`` is that range."""

    u_min_v: float = Field(-20.0, description="the device's output voltage range, low end (V)")
    u_max_v: float = Field(120.0, description="the device's output voltage range, high end (V)")

    @model_validator(mode="after")
    def _output_range(self) -> OutputRangeSettings:
        if not self.u_max_v > self.u_min_v:
            raise ValueError(f"u_max_v ({self.u_max_v}) must be greater than u_min_v ({self.u_min_v})")
        return self

    def limits(self) -> HardwareLimits:
        """The output range as the driver clamps to it."""
        return HardwareLimits(self.u_min_v, self.u_max_v)


@runtime_checkable
class SimulatedPlant(Protocol):
    """A plant that stands in for the hardware behind a simulated or emulated back-end (the simulated
    plant of ``sim_backends``, or a test double): stepped with a held stack voltage, read back."""

    @property
    def x_um(self) -> float:
        """Latest sensor displacement (µm)."""
        ...

    @property
    def f_n(self) -> float:
        """Latest load-cell force (N), nan without a load sensor."""
        ...

    @property
    def u_stack_v(self) -> float:
        """Actual stack voltage (V)."""
        ...

    @property
    def u_range_v(self) -> tuple[float, float]:
        """Amplifier output range (V)."""
        ...

    def step(self, u_v: float, dt_s: float) -> None:
        """Advance ``dt_s`` seconds with the stack-voltage command ``u_v`` held."""
        ...


class PlantSource(Protocol):
    """How a simulated or emulated back-end gets its plant: ``build()`` makes a fresh one at rest (the
    app layer passes ``sim_backends``' recipe of the rig's ``[plant]``; a test passes its double)."""

    def build(self) -> SimulatedPlant:
        """A new plant, at rest."""
        ...


@dataclass(slots=True)
class DriverContext:
    """What a driver may use besides its own settings.

    ``now``: the loop's clock in seconds (monotonic, or virtual in tests); ``base_dir``: the rig file's
    folder, for relative paths (DBC file, model file); ``plant``: where the simulated backend and the
    emulated back-ends of hardware drivers get their plant (None: a hardware driver needs none);
    ``seed``: for anything random.
    """

    now: Callable[[], float]
    base_dir: Path = field(default_factory=Path.cwd)
    plant: PlantSource | None = None
    seed: int = 0


FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TimedGrid:
    """How a device will time a waveform itself: ``n_points`` output values at ``points_per_s`` (the
    output changes between them as ``interpolation`` says: ``"hold"`` or ``"linear"``), recorded every
    ``record_period_s`` for ``n_records`` samples; ``servo_period_s`` is the device's own clock.
    ``info``: the device's settings behind the plan (table rates, table lengths), for the recording."""

    servo_period_s: float
    points_per_s: float
    n_points: int
    record_period_s: float
    n_records: int
    interpolation: str = "hold"
    info: dict[str, Any] = field(default_factory=dict)

    def point_times(self) -> FloatArray:
        """The time of each output point (s, from the start)."""
        return np.arange(self.n_points, dtype=float) / self.points_per_s

    @property
    def duration_s(self) -> float:
        """How long the table plays (s)."""
        return self.n_points / self.points_per_s


@dataclass
class TimedRecord:
    """What a device recorded while it timed a waveform: time (s, from the start), the output it
    commanded (V), displacement (µm), load (N, nan without a load sensor), each on the record grid.
    ``complete``: the whole table played and was recorded; ``stopped_by``: why not (empty when complete).
    ``extra``: further columns of the same length (a simulated plant's truths)."""

    t_s: FloatArray
    u_v: FloatArray
    x_um: FloatArray
    f_n: FloatArray
    complete: bool = True
    stopped_by: str = ""
    extra: dict[str, FloatArray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


Watch = Callable[[float, float, float], "str | None"]
"""Called while a device-timed table plays with (time since the start (s), latest x (µm), fraction
done); returning a reason (text) stops the playback there."""


class Driver(ABC):
    """Abstract rig driver. Subclasses set ``kind`` and ``Settings`` and implement the abstract methods."""

    kind: ClassVar[str] = ""
    Settings: ClassVar[type[DriverSettings]] = DriverSettings
    device_timed: ClassVar[bool] = False
    """True when the device can time a waveform itself (``plan_timed`` and ``play_timed``)."""

    def __init__(self, settings: DriverSettings, context: DriverContext) -> None:
        self.settings = settings
        self.context = context
        self.measurement = Measurement()
        self.is_open = False

    @property
    @abstractmethod
    def limits(self) -> HardwareLimits:
        """The hardware's voltage and sensor ranges."""

    @property
    def timeout_s(self) -> float:
        """Seconds ``read`` waits for the device before raising :class:`DriverTimeout`."""
        return float(self.settings.timeout_s)

    @abstractmethod
    def open(self) -> None:
        """Acquire the transport and bring the device to a known state (output at the safe voltage)."""

    @abstractmethod
    def close(self) -> None:
        """Release the transport. Idempotent; never raises for a transport that is already gone."""

    @abstractmethod
    def read(self) -> Measurement:
        """The latest sample; raises DriverTimeout, TransportError, DeviceReplyError or DeviceFault."""

    @abstractmethod
    def write(self, volts: float) -> None:
        """Command ``volts`` (V), clamped to ``limits`` by the driver itself."""

    def safe_state(self, safe_v: float = 0.0) -> None:
        """Drive the output to ``safe_v`` (V) at once, as far as the transport allows; never raises."""
        with contextlib.suppress(DriverError):
            self.write(safe_v)

    @property
    def transport(self) -> str:
        """How the device is reached, for messages (a URL, a bus and channel, a device file)."""
        return self.kind

    def identity(self) -> str:
        """The device's name as it gives it (after ``open``); by default the driver's kind."""
        return self.kind

    def plan_timed(self, duration_s: float, rate_hz: float | None = None) -> TimedGrid:
        """The grid on which the (open) device would time ``duration_s`` seconds of output itself, and
        record it (at ``rate_hz`` or as fast as its memory allows). Moves nothing."""
        raise NotImplementedError(f"the {self.kind} driver cannot time a waveform itself")

    def play_timed(self, u_v: FloatArray, grid: TimedGrid, watch: Watch | None = None) -> TimedRecord:
        """Play ``u_v`` (V, one value per point of ``grid``) timed by the device and return what it
        recorded. The device ends at the table's last value. Raises the typed errors of ``read``."""
        raise NotImplementedError(f"the {self.kind} driver cannot time a waveform itself")

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
