"""The DAQ-card driver (``kind = "pci1716"``): a PCI-1716-class card under Linux comedi, with the piezo
amplifier on an analog output and the displacement sensor and load cell on analog inputs.

All rtloop voltages are stack volts. The card outputs ``stack_v / amp_gain_v_per_v`` on its AO channel, and
the amplifier multiplies it back; the sensors are read as x = x_um_per_v·V + x_offset_um and
F = f_n_per_v·V + f_offset_n. The driver clamps every command to the card's AO range times the gain and to
the amplifier's own output range (defence in depth behind the safety supervisor), and flags a sample whose
code sits at either end of its AI range as saturated.

``backend`` names what answers the libcomedi calls (:class:`~drivers.protocols.comedi.ComediBackend`), from a
small registry (:data:`BACKENDS`): the built-in ``comedi`` makes the real calls through ctypes
(``drivers.comedi``); other back-ends are plug-ins of the entry point group ``rtloop.comedi_backends``, each a
factory ``(settings, context) -> ComediBackend`` (:data:`BackendFactory`). ``sim_backends`` registers
``emulated`` there: the card emulator of ``sim_backends.virtual.daq`` in front of the rig's ``[plant]``,
advanced on the loop's clock. Only those calls differ: subdevice and range lookup, scaling, quantization,
clamping and error handling are this module's, on every back-end. This module never imports a back-end it does
not use.

How to run it on a real card: ``docs/hardware-pci1716.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal, cast

from pydantic import BaseModel, ConfigDict, Field, JsonValue, field_validator, model_validator

from drivers.base import (
    STATUS_NO_LOAD,
    STATUS_OK,
    STATUS_SATURATED,
    Driver,
    DriverContext,
    DriverSettings,
    HardwareLimits,
    Measurement,
    TransportError,
)
from drivers.pci1716_io import DaqIO, ao_code
from drivers.protocols.comedi import (
    AREFS,
    COMEDI_SUBD_AI,
    COMEDI_SUBD_AO,
    UNIT_VOLT,
    ComediBackend,
    ComediRange,
    to_phys,
)
from drivers.registry import Plugins, UnknownPlugin

Span = tuple[float, float]
BackendFactory = Callable[["Pci1716Settings", DriverContext], ComediBackend]

BACKEND_GROUP = "rtloop.comedi_backends"
BACKENDS = Plugins(BACKEND_GROUP, {"comedi": ("drivers.comedi", "libcomedi_backend")}, "comedi back-end")
"""The back-ends ``driver.backend`` may name: ``comedi`` built in, the others installed through
``[project.entry-points."rtloop.comedi_backends"]`` (e.g. ``emulated =
"sim_backends.virtual.daq:emulated_backend"``)."""


def _backend_schema(schema: dict[str, JsonValue]) -> None:
    """``driver.backend`` in the rig file's JSON schema: one of the back-ends installed here."""
    schema["enum"] = list(BACKENDS.names())


class EmulatorSettings(BaseModel):
    """``[driver.emulator]``: fault injection in the card emulator (``backend = "emulated"`` only)."""

    model_config = ConfigDict(extra="forbid")

    fault_at_s: float | None = Field(
        None, ge=0.0, description="from this time on the loop's clock (s), the call below fails"
    )
    fault_call: Literal["data_read", "data_write"] = Field(
        "data_read", description="which libcomedi call fails: comedi_data_read or comedi_data_write"
    )
    fault_errno: int = Field(5, ge=1, description="errno the failing call reports (5: EIO)")


def _ordered(name: str, span: Span) -> None:
    if not span[1] > span[0]:
        raise ValueError(f"{name} must be [low, high] with high > low, got {list(span)}")


class Pci1716Settings(DriverSettings):
    """``[driver]`` of a DAQ-card rig (``kind = "pci1716"``)."""

    backend: str = Field(
        "comedi",
        description="who answers the libcomedi calls: comedi, the real library on a real card; emulated, "
        "the card emulator in front of [plant] (sim_backends); or another rtloop.comedi_backends plug-in",
        json_schema_extra=_backend_schema,
    )
    device: str = Field("/dev/comedi0", description="comedi device file")
    ao_subdevice: int | None = Field(None, ge=0, description="AO subdevice; none: the first of its type")
    ai_subdevice: int | None = Field(None, ge=0, description="AI subdevice; none: the first of its type")
    ao_channel: int = Field(0, ge=0, description="AO channel wired to the amplifier input")
    ao_range_v: Span = Field((0.0, 10.0), description="card output range to select (V at the card)")
    ai_x_channel: int = Field(0, ge=0, description="AI channel of the displacement sensor")
    ai_x_range_v: Span = Field((-10.0, 10.0), description="AI range for the displacement sensor (V)")
    ai_f_channel: int | None = Field(
        None, ge=0, description="AI channel of the load cell; left out: no load cell wired"
    )
    ai_f_range_v: Span = Field((-10.0, 10.0), description="AI range for the load cell (V)")
    ai_aref: Literal["ground", "common", "diff", "other"] = Field(
        "ground", description="analog reference of the AI channels (diff: even channels only)"
    )
    amp_gain_v_per_v: float = Field(10.0, gt=0.0, description="amplifier gain: stack V per card V")
    amp_u_min_v: float = Field(-20.0, description="amplifier output, low end (stack V)")
    amp_u_max_v: float = Field(120.0, description="amplifier output, high end (stack V)")
    x_um_per_v: float = Field(3.0, description="displacement sensor scaling (µm per V)")
    x_offset_um: float = Field(0.0, description="displacement at 0 V sensor output (µm)")
    f_n_per_v: float = Field(100.0, description="load cell scaling (N per V)")
    f_offset_n: float = Field(0.0, description="load at 0 V load-cell output (N)")
    emulator: EmulatorSettings = Field(default_factory=EmulatorSettings)

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, name: str) -> str:
        names = BACKENDS.names()
        if name not in names:
            raise ValueError(f"expected a comedi back-end, one of {', '.join(names)}")
        return name

    @model_validator(mode="after")
    def _check(self) -> Pci1716Settings:
        _ordered("ao_range_v", self.ao_range_v)
        _ordered("ai_x_range_v", self.ai_x_range_v)
        _ordered("ai_f_range_v", self.ai_f_range_v)
        if not self.amp_u_max_v > self.amp_u_min_v:
            raise ValueError("amp_u_max_v must be greater than amp_u_min_v")
        if self.x_um_per_v == 0.0 or self.f_n_per_v == 0.0:
            raise ValueError("x_um_per_v and f_n_per_v must not be 0")
        if self.ai_f_channel is not None and self.ai_f_channel == self.ai_x_channel:
            raise ValueError("ai_f_channel must differ from ai_x_channel")
        if self.ai_aref == "diff":
            for name, ch in (("ai_x_channel", self.ai_x_channel), ("ai_f_channel", self.ai_f_channel)):
                if ch is not None and ch % 2:
                    raise ValueError(f"{name} = {ch}: differential inputs are even channels")
        return self


def _limits(ao: ComediRange | Span, s: Pci1716Settings) -> HardwareLimits:
    """Stack-voltage limits: the card range through the amplifier, within the amplifier's own range;
    displacement limits: the x channel's AI range through the sensor scaling."""
    lo, hi = (ao.min, ao.max) if isinstance(ao, ComediRange) else ao
    u_lo = max(lo * s.amp_gain_v_per_v, s.amp_u_min_v)
    u_hi = min(hi * s.amp_gain_v_per_v, s.amp_u_max_v)
    if not u_hi > u_lo:
        raise TransportError(
            f"card output [{lo:g}, {hi:g}] V times gain {s.amp_gain_v_per_v:g} does not overlap the "
            f"amplifier range [{s.amp_u_min_v:g}, {s.amp_u_max_v:g}] V"
        )
    xa = s.x_um_per_v * s.ai_x_range_v[0] + s.x_offset_um
    xb = s.x_um_per_v * s.ai_x_range_v[1] + s.x_offset_um
    return HardwareLimits(u_lo, u_hi, min(xa, xb), max(xa, xb))


class _Channel:
    """One resolved channel: subdevice, channel, range index, the range itself and maxdata."""

    __slots__ = ("channel", "maxdata", "range", "range_index", "subdevice")

    def __init__(self, subdevice: int, channel: int, range_index: int, rng: ComediRange, maxdata: int):
        self.subdevice = subdevice
        self.channel = channel
        self.range_index = range_index
        self.range = rng
        self.maxdata = maxdata


class Pci1716Driver(Driver):
    """PCI-1716-class DAQ card + amplifier + displacement sensor + load cell, through comedi."""

    kind = "pci1716"
    Settings = Pci1716Settings

    def __init__(self, settings: DriverSettings, context: DriverContext) -> None:
        super().__init__(settings, context)
        assert isinstance(settings, Pci1716Settings)
        self.s: Pci1716Settings = settings
        self.backend: ComediBackend | None = None
        self.board = ""
        self._ao: _Channel | None = None
        self._ax: _Channel | None = None
        self._af: _Channel | None = None
        self._aref = AREFS[settings.ai_aref]
        self._status = STATUS_OK  # the status bits of the sample being read
        self._limits = _limits(settings.ao_range_v, settings)
        self.u_written_v = math.nan  # the stack voltage the last code stands for (after quantization)

    @property
    def limits(self) -> HardwareLimits:
        return self._limits

    @property
    def transport(self) -> str:
        return f"comedi {self.s.device} ({self.s.backend} back-end)"

    def identity(self) -> str:
        """The board name comedi reports (``comedi_get_board_name``) and its device file."""
        return f"{self.board or 'comedi board'} on {self.s.device} ({self.s.backend})"

    # ------------------------------------------------------------------ lifecycle
    def _make_backend(self) -> ComediBackend:
        try:
            factory = BACKENDS.load(self.s.backend)
        except UnknownPlugin as exc:
            raise TransportError(f"{self.s.device}: {exc}") from None
        if not callable(factory):
            raise TransportError(f"comedi back-end {self.s.backend!r} does not name a factory")
        return cast(BackendFactory, factory)(self.s, self.context)

    def _error(self, call: str) -> TransportError:
        be = self.backend
        if be is None:
            return TransportError(f"{self.s.device}: {call}: device is not open")
        n = be.errno()
        return TransportError(f"{self.s.device}: {call} failed: {be.strerror(n)} (comedi errno {n})")

    def _subdevice(self, wanted: int | None, subdevice_type: int, what: str) -> int:
        be = self.backend
        assert be is not None
        subd = wanted if wanted is not None else be.find_subdevice_by_type(subdevice_type, 0)
        if subd < 0:
            raise TransportError(f"{self.s.device} ({self.board}): the card has no {what} subdevice")
        return subd

    def _channel(self, subd: int, channel: int, span: Span, key: str) -> _Channel:
        be = self.backend
        assert be is not None
        n = be.get_n_channels(subd)
        if n < 0:
            raise self._error(f"comedi_get_n_channels(subdevice {subd})")
        if channel >= n:
            raise TransportError(
                f"{self.s.device} ({self.board}): driver.{key} = {channel}, "
                f"but subdevice {subd} has channels 0..{n - 1}"
            )
        idx = be.find_range(subd, channel, UNIT_VOLT, span[0], span[1])
        if idx < 0:
            offered = []
            for i in range(max(be.get_n_ranges(subd, channel), 0)):
                r = be.get_range(subd, channel, i)
                if r is not None and r.unit == UNIT_VOLT:
                    offered.append(f"[{r.min:g}, {r.max:g}]")
            raise TransportError(
                f"{self.s.device} ({self.board}): no range of subdevice {subd} channel {channel} contains "
                f"[{span[0]:g}, {span[1]:g}] V (driver.{key}); the card offers {', '.join(offered)} V"
            )
        rng = be.get_range(subd, channel, idx)
        if rng is None:
            raise self._error(f"comedi_get_range(subdevice {subd}, channel {channel}, range {idx})")
        maxdata = be.get_maxdata(subd, channel)
        if maxdata == 0:
            raise self._error(f"comedi_get_maxdata(subdevice {subd}, channel {channel})")
        return _Channel(subd, channel, idx, rng, maxdata)

    def open(self) -> None:
        if self.is_open:
            return
        be = self._make_backend()
        if not be.open(self.s.device):
            n = be.errno()
            raise TransportError(
                f"{self.s.device}: cannot open the comedi device: {be.strerror(n)}; is the kernel driver "
                "loaded (modprobe adv_pci1710; comedi_config on old comedi)? See docs/hardware-pci1716.md"
            )
        self.backend = be
        try:
            self.board = be.get_board_name()
            s = self.s
            ao = self._subdevice(s.ao_subdevice, COMEDI_SUBD_AO, "analog output")
            ai = self._subdevice(s.ai_subdevice, COMEDI_SUBD_AI, "analog input")
            self._ao = self._channel(ao, s.ao_channel, s.ao_range_v, "ao_channel")
            self._ax = self._channel(ai, s.ai_x_channel, s.ai_x_range_v, "ai_x_channel")
            if s.ai_f_channel is not None:
                self._af = self._channel(ai, s.ai_f_channel, s.ai_f_range_v, "ai_f_channel")
            self._limits = _limits(self._ao.range, s)
            self.is_open = True
            self.write(self._limits.clamp(0.0))  # a known output before the loop starts
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        be, self.backend = self.backend, None
        self.is_open = False
        if be is not None:
            be.close()

    # ------------------------------------------------------------------ hot path
    def _sample_v(self, ch: _Channel) -> float:
        """One conversion on ``ch`` (V at the card); flags a code at either end of the range."""
        be = self.backend
        assert be is not None
        code = be.data_read(ch.subdevice, ch.channel, ch.range_index, self._aref)
        if code < 0:
            raise self._error(f"comedi_data_read(subdevice {ch.subdevice}, channel {ch.channel})")
        if code == 0 or code == ch.maxdata:
            self._status |= STATUS_SATURATED
        return to_phys(code, ch.range, ch.maxdata)

    def read(self) -> Measurement:
        cx = self._ax
        if self.backend is None or cx is None:
            raise TransportError(f"{self.s.device}: read before open")
        m = self.measurement
        m.t_s = self.context.now()  # the sampling instant: conversions start right after
        self._status = STATUS_OK
        s = self.s
        m.x_um = s.x_um_per_v * self._sample_v(cx) + s.x_offset_um
        cf = self._af
        if cf is None:
            m.f_n = math.nan
            self._status |= STATUS_NO_LOAD
        else:
            m.f_n = s.f_n_per_v * self._sample_v(cf) + s.f_offset_n
        m.status = self._status
        return m

    def write(self, volts: float) -> None:
        be, co = self.backend, self._ao
        if be is None or co is None:
            raise TransportError(f"{self.s.device}: write before open")
        lim = self._limits
        gain = self.s.amp_gain_v_per_v
        code = ao_code(volts, lim.u_min_v, lim.u_max_v, gain, co.range.min, co.range.max, co.maxdata)
        if be.data_write(co.subdevice, co.channel, co.range_index, 0, code) < 0:
            raise self._error(f"comedi_data_write(subdevice {co.subdevice}, channel {co.channel})")
        self.u_written_v = to_phys(code, co.range, co.maxdata) * gain

    # ------------------------------------------------------------------ the compiled tick
    def compiled_io_unavailable(self) -> str:
        """Why the compiled tick cannot run this card (``rtloop.runtime.compiled``), or "" when it can:
        open, on a back-end whose calls have C addresses (the real library: ``drivers.comedi.Libcomedi``).
        The card emulator answers in Python, so it keeps the Python loop."""
        if not self.is_open:
            return "the DAQ card is not open"
        if not callable(getattr(self.backend, "compiled_calls", None)):
            return f"the DAQ card's back-end {self.s.backend!r} answers in Python, not through libcomedi"
        return ""

    def compiled_io(self, scratch: bool = False) -> DaqIO:
        """The card's figures for ``rtloop.runtime.daq_io`` (``scratch``: a copy that calls nothing, to
        compile the kernels on)."""
        be = self.backend
        calls = getattr(be, "compiled_calls", None)
        if be is None or self._ao is None or not callable(calls):
            raise TransportError(f"{self.s.device}: compiled_io() on a card that is not open on libcomedi")
        return DaqIO(self, calls(), scratch=scratch)

    # ------------------------------------------------------------------ introspection
    def describe(self) -> dict[str, object]:
        """The resolved card set-up (board, subdevices, channels, ranges, maxdata, limits), for people."""
        out: dict[str, object] = {"device": self.s.device, "backend": self.s.backend, "board": self.board}
        for name, ch in (("ao", self._ao), ("ai_x", self._ax), ("ai_f", self._af)):
            if ch is not None:
                out[name] = {
                    "subdevice": ch.subdevice,
                    "channel": ch.channel,
                    "range_v": [ch.range.min, ch.range.max],
                    "maxdata": ch.maxdata,
                }
        lim = self._limits
        out["u_range_v"] = [lim.u_min_v, lim.u_max_v]
        out["x_range_um"] = [lim.x_min_um, lim.x_max_um]
        return out
