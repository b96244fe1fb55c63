"""Test doubles for the runtime: a first-order "stage" behind the Driver seam, and small controllers."""

from __future__ import annotations

import math

from drivers.base import (
    STATUS_STALE,
    Driver,
    DriverContext,
    DriverSettings,
    DriverTimeout,
    HardwareLimits,
    Measurement,
    TransportError,
)
from rtloop.runtime.clock import VirtualClock


class FakeSettings(DriverSettings):
    gain_um_per_v: float = 0.1
    tau_s: float = 1e-3
    nan_at_s: float | None = None
    stuck_at_s: float | None = None
    stale_at_s: float | None = None
    timeout_at_s: float | None = None
    error_at_s: float | None = None
    x_offset_um: float = 0.0


class FakeStage(Driver):
    """x follows gain·u through a first-order lag with time constant tau_s, advanced by the time elapsed on
    ``context.now()``; faults from the settings. ``slow_s``: each read advances a virtual clock this much
    (a slow device: produces overruns on the virtual clock)."""

    kind = "fake"
    Settings = FakeSettings

    def __init__(
        self,
        settings: FakeSettings | None = None,
        context: DriverContext | None = None,
        clock: VirtualClock | None = None,
    ) -> None:
        clock = clock or VirtualClock()
        super().__init__(settings or FakeSettings(), context or DriverContext(now=clock.now_s))
        self.s: FakeSettings = self.settings  # type: ignore[assignment]
        self.clock = clock
        self.u = 0.0
        self.x = 0.0
        self.t_last = 0.0
        self.writes: list[float] = []
        self.slow_s = 0.0
        self.slow_from_s = 0.0
        self.opened = 0
        self.closed = 0
        self.safe_states: list[float] = []
        self.keep_writes = True

    @property
    def limits(self) -> HardwareLimits:
        return HardwareLimits(-30.0, 150.0)

    def open(self) -> None:
        self.is_open = True
        self.opened += 1

    def close(self) -> None:
        self.is_open = False
        self.closed += 1

    def safe_state(self, safe_v: float = 0.0) -> None:
        self.safe_states.append(safe_v)
        super().safe_state(safe_v)

    def read(self) -> Measurement:
        t = self.context.now()
        s = self.s
        if self.slow_s and t >= self.slow_from_s:
            self.clock.advance(self.slow_s)
        if s.timeout_at_s is not None and t >= s.timeout_at_s:
            raise DriverTimeout(f"no answer within {s.timeout_s} s")
        if s.error_at_s is not None and t >= s.error_at_s:
            raise TransportError("port closed")
        dt = max(t - self.t_last, 0.0)
        self.t_last = t
        a = 1.0 - math.exp(-dt / s.tau_s) if s.tau_s > 0 else 1.0
        self.x += a * (s.gain_um_per_v * self.u - self.x)
        m = self.measurement
        m.t_s = t
        m.status = 0
        m.f_n = 0.0
        if s.nan_at_s is not None and t >= s.nan_at_s:
            m.x_um = math.nan
        elif s.stuck_at_s is not None and t >= s.stuck_at_s:
            pass  # the sensor froze: x_um keeps its last value, bit for bit
        else:
            m.x_um = self.x + s.x_offset_um
        if s.stale_at_s is not None and t >= s.stale_at_s:
            m.status |= STATUS_STALE
        return m

    def write(self, volts: float) -> None:
        self.u = self.limits.clamp(volts)
        if self.keep_writes:
            self.writes.append(self.u)


class Proportional:
    """u = ref / gain + kp·(ref − x): enough of a controller to track the fake stage."""

    def __init__(self, gain_um_per_v: float = 0.1, kp: float = 2.0) -> None:
        self.g = gain_um_per_v
        self.kp = kp
        self.x_m_um = 0.0
        self.e_um = 0.0
        self.steps = 0

    def reset(self) -> None:
        self.x_m_um = 0.0
        self.e_um = 0.0
        self.steps = 0

    def step(self, ref_um: float, measurement: Measurement) -> float:
        self.steps += 1
        self.x_m_um = ref_um
        self.e_um = measurement.x_um - ref_um
        return ref_um / self.g - self.kp * self.e_um


class Scripted:
    """Returns the given outputs one after another (then the last one for ever); raises an exception
    object when it comes to one."""

    def __init__(self, outputs: list[float | BaseException]) -> None:
        self.outputs = outputs
        self.i = 0
        self.x_m_um = 0.0
        self.e_um = 0.0

    def reset(self) -> None:
        self.i = 0

    def step(self, ref_um: float, measurement: Measurement) -> float:
        out = self.outputs[min(self.i, len(self.outputs) - 1)]
        self.i += 1
        if isinstance(out, BaseException):
            raise out
        return out
