"""The in-process simulated backend (``kind = "sim"``): the rig file's ``[plant]`` behind the Driver seam.

A plug-in like any third-party driver: this package registers it through the entry point group
``rtloop.drivers`` (``sim = "sim_backends.driver:SimDriver"`` in ``pyproject.toml``), and
``drivers.registry`` finds it there; the drivers package knows nothing of it.

Each ``read()`` advances the plant by the time that really elapsed on the loop's clock
(``context.now()``) since the previous read, with the last written voltage held, so loop jitter and
overruns reach the plant as they would on a rig. ``write()`` clamps to the amplifier's range and stores
the command. The plant's noise comes from ``[plant] seed`` (``context.seed`` is not used, so a run and
``rtloop simulate`` of the same rig see the same noise).

Fault injection (for the runtime's safety-supervisor tests; off unless set): from ``inject_*_at_s`` seconds
after ``open()`` on, for ``inject_duration_s`` (default: until close), ``read`` reports a nan displacement
(``inject_nan_at_s``), a displacement frozen bit for bit while the plant moves on (``inject_stuck_at_s``),
or raises :class:`DriverTimeout` at once without blocking (``inject_timeout_at_s``; the plant still
advances).

Device-timed playback: the simulated device plays a table as a function generator would, on the plant's
own fine grid (points no longer than ``[plant] internal_step_s``, ``sim_backends.synthetic``), from rest,
and records every ``oversample``-th point at ``timed_rate_hz`` (or the rate asked for): exactly what
``rtloop simulate`` records.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from pydantic import Field

from drivers.base import (
    STATUS_NO_LOAD,
    STATUS_OK,
    STATUS_SATURATED,
    Driver,
    DriverContext,
    DriverSettings,
    DriverTimeout,
    HardwareLimits,
    Measurement,
    TimedGrid,
    TimedRecord,
    TransportError,
    Watch,
)
from sim_backends.config import PlantConfig
from sim_backends.virtual.plant_link import PlantRecipe, plant_config

if TYPE_CHECKING:  # the plant (numba) is imported at open(), so `config check` of a sim rig stays light
    from drivers.base import FloatArray
    from sim_backends.compiled_io import SimIO
    from sim_backends.plant import Plant


class SimSettings(DriverSettings):
    """``[driver]`` of a simulated rig: the timeout and fault injection; the plant is in ``[plant]``."""

    inject_nan_at_s: float | None = Field(
        None, ge=0.0, description="fault injection: x reads nan from this time after open (s)"
    )
    inject_stuck_at_s: float | None = Field(
        None, ge=0.0, description="fault injection: x freezes from this time after open (s)"
    )
    inject_timeout_at_s: float | None = Field(
        None, ge=0.0, description="fault injection: read times out from this time after open (s)"
    )
    inject_duration_s: float | None = Field(
        None, gt=0.0, description="how long an injected fault lasts (s); none: until close"
    )
    timed_rate_hz: float = Field(
        10000.0, gt=0.0, description="device-timed playback: record rate when none is asked for (Hz)"
    )


class SimDriver(Driver):
    """Driver for the simulated plant (see the module docstring)."""

    kind = "sim"
    Settings = SimSettings
    device_timed = True

    def __init__(self, settings: DriverSettings, context: DriverContext) -> None:
        super().__init__(settings, context)
        self.plant_config: PlantConfig = plant_config(context.plant)
        s = self.plant_config.sensor
        a = self.plant_config.amplifier
        self._limits = HardwareLimits(a.u_min_v, a.u_max_v, s.x_min_um, s.x_max_um)
        self._sim = settings if isinstance(settings, SimSettings) else SimSettings()
        self.plant: Plant | None = None
        self._u_v = 0.0
        self._t_open = 0.0
        self._t_last = 0.0
        self._stuck_x: float | None = None

    @property
    def limits(self) -> HardwareLimits:
        return self._limits

    @property
    def transport(self) -> str:
        return "in-process simulated plant"

    def identity(self) -> str:
        """The simulated stack: its hysteresis kind and the effects that are on."""
        cfg = self.plant_config
        effects = ", ".join(cfg.enabled_effects()) or "no effects"
        return f"rtloop simulated plant ({cfg.hysteresis.kind} hysteresis; {effects})"

    def open(self) -> None:
        """Build the plant (at rest, 0 V) and start its clock at ``context.now()``."""
        from sim_backends.plant import Plant

        if self.is_open:
            return
        source = self.context.plant
        plant = source.build() if isinstance(source, PlantRecipe) else Plant(self.plant_config)
        self.plant = plant
        self._u_v = self._limits.clamp(0.0)
        self._t_open = self._t_last = float(self.context.now())
        self._stuck_x = None
        self.measurement.t_s = self._t_open
        self.measurement.x_um = plant.x_um
        self.measurement.f_n = plant.f_n
        self.measurement.status = STATUS_OK if plant.has_load_sensor else STATUS_NO_LOAD
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        self.plant = None

    def _active(self, at_s: float | None, since_open_s: float) -> bool:
        if at_s is None or since_open_s < at_s:
            return False
        d = self._sim.inject_duration_s
        return d is None or since_open_s < at_s + d

    def read(self) -> Measurement:
        """Advance the plant by the time elapsed since the last read (the last command held); the sample."""
        plant = self.plant
        if plant is None:
            raise TransportError("sim: read() on a driver that is not open")
        now = float(self.context.now())
        dt = now - self._t_last
        if dt > 0.0:
            plant.step(self._u_v, dt)
            self._t_last = now
        since = now - self._t_open
        s = self._sim
        if self._active(s.inject_timeout_at_s, since):
            raise DriverTimeout(f"sim: injected timeout at {since:.6f} s after open")
        m = self.measurement
        m.t_s = now
        x = plant.x_um
        if self._active(s.inject_stuck_at_s, since):
            if self._stuck_x is None:
                self._stuck_x = m.x_um  # the last value reported keeps being reported
            x = self._stuck_x
        else:
            self._stuck_x = None
        if self._active(s.inject_nan_at_s, since):
            x = math.nan
        m.x_um = x
        m.f_n = plant.f_n
        status = STATUS_OK
        if not plant.has_load_sensor:
            status |= STATUS_NO_LOAD
        if plant.saturated:
            status |= STATUS_SATURATED
        m.status = status
        return m

    def write(self, volts: float) -> None:
        """Command ``volts`` (V), clamped to the amplifier's range; held until the next write."""
        if not self.is_open:
            raise TransportError("sim: write() on a driver that is not open")
        self._u_v = self._limits.clamp(volts)

    # ------------------------------------------------------------------ device-timed playback
    def plan_timed(self, duration_s: float, rate_hz: float | None = None) -> TimedGrid:
        """The plant's fine grid for ``duration_s`` recorded at ``rate_hz`` (default ``timed_rate_hz``)."""
        from sim_backends.synthetic import oversampling

        rate = float(rate_hz if rate_hz is not None else self._sim.timed_rate_hz)
        m = oversampling(rate, self.plant_config.internal_step_s)
        n = max(2, round(duration_s * rate))
        return TimedGrid(
            servo_period_s=1.0 / (rate * m),
            points_per_s=rate * m,
            n_points=n * m,
            record_period_s=1.0 / rate,
            n_records=n,
            interpolation="hold",
            info={"device": self.identity(), "rate_hz": rate, "oversample": m},
        )

    def play_timed(self, u_v: FloatArray, grid: TimedGrid, watch: Watch | None = None) -> TimedRecord:
        """The table on the plant's fine grid, from rest (``Plant.simulate`` resets the plant); the
        watch sees the recorded samples afterwards (a reason cuts the record there)."""
        from sim_backends.synthetic import record_on_grid

        plant = self.plant
        if plant is None:
            raise TransportError("sim: play_timed() on a driver that is not open")
        u = np.asarray(u_v, dtype=float)
        if u.shape[0] != grid.n_points:
            raise ValueError(f"expected {grid.n_points} points, got {u.shape[0]}")
        every = int(grid.info["oversample"])
        res = record_on_grid(plant, grid.point_times(), u, every)
        n = res["t_s"].shape[0]
        stop, why = n, ""
        if watch is not None:
            for i in range(n):
                reason = watch(float(res["t_s"][i]), float(res["x_um"][i]), (i + 1) / n)
                if reason:
                    stop, why = i + 1, reason
                    break
        self._u_v = self._limits.clamp(float(u[every * (stop - 1)]))
        cut = {k: v[:stop] for k, v in res.items()}
        return TimedRecord(
            t_s=cut["t_s"],
            u_v=cut["u_v"],
            x_um=cut["x_um"],
            f_n=cut["f_n"],
            complete=not why,
            stopped_by=why,
            extra={k: cut[k] for k in ("z_um", "x_true_um", "u_stack_v")},
            info=dict(grid.info),
        )

    # ------------------------------------------------------------------------------ the compiled tick
    def compiled_io_unavailable(self) -> str:
        """Why the compiled tick cannot run this driver (``rtloop.runtime.compiled``), or "" when it can:
        open, no fault injection (that stays in Python, where the tests put it) and a load signal with a
        compiled form."""
        from rtloop.signals.compiled import pack

        s = self._sim
        injected = (s.inject_nan_at_s, s.inject_stuck_at_s, s.inject_timeout_at_s)
        if self.plant is None:
            return "the simulated driver is not open"
        if any(v is not None for v in injected):
            return "the simulated driver injects faults"
        if pack(self.plant._load_wave) is None:
            return "the simulated load signal has no compiled form"
        return ""

    def compiled_io(self, scratch: bool = False) -> SimIO:
        """The plant's arrays and this driver's figures for :mod:`sim_backends.compiled_io` (``scratch``:
        copies, to compile the kernel on without touching the plant)."""
        from sim_backends.compiled_io import SimIO

        if self.plant is None:
            raise TransportError("sim: compiled_io() on a driver that is not open")
        return SimIO(self, self.plant, scratch=scratch)
