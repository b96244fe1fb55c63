"""The virtual GCS controller's state and its servo clock: the settings (:class:`ServoSettings`), the wave
generator's and the data recorder's state, the servo cycle that samples, outputs and records, and the
argument parsing the command modules share.

Time: the controller runs a servo cycle every ``servo_period_s`` (10 kHz, an E-709-class rate) on its own
clock (``now``). Each cycle samples the sensor (what ``POS?``, ``VOL?`` and the data recorder report),
computes the output (the open-loop value, the wave generator's point, or the integral servo in closed
loop) and holds it for the cycle, so a command takes effect at the next cycle. Before each request the
controller runs the cycles that are due; while the wave generator runs or the recorder records, the
server's ticker thread keeps them running between requests, so the waveform and the recording advance on
the device's clock whatever the client does. While nothing plays, cycles of a constant output are run as
one plant step, and a silence longer than ``max_gap_s`` advances the plant by that much only.

Memory (E-709/E-727-class figures, queried through ``SPA?``): one wave generator, two wave tables of
65536 points (``0x13000004``), two data recorder tables sharing 65536 points (``0x16000200``,
``0x16000300``: 32768 each). ``WGO`` always triggers the recorder (as on PI's piezo controllers), at the
generator's first cycle; ``DRT 0 1 0`` also triggers it with ``SVA``/``MOV``, ``DRT 0 2 0`` with the next
command.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.protocols.gcs import (
    E_INVALID_AXIS,
    E_PARAM_SYNTAX,
    E_WAVE_GENERATOR_INDEX,
    INTERP_LINEAR,
    INTERP_NONE,
    REC_ANALOG_INPUT,
    REC_NOTHING,
    REC_OPENLOOP_CONTROL,
    REC_PIEZO_VOLTAGE,
    REC_POSITION_ERROR,
    REC_REAL_POSITION,
    REC_TARGET_POSITION,
    TRIG_DEFAULT,
    TRIG_NEXT_COMMAND,
    multiline,
    parse_number,
)
from sim_backends.virtual.plant_link import PlantLike

AXIS = "1"
CHANNEL = "1"
ANALOG_INPUTS = ("2",)  # the controller's analog input (TAV?): where a load-cell amplifier is wired


@dataclass(frozen=True)
class LoadCellInput:
    """A load-cell amplifier wired to analog input ``channel``: F = f_n_per_v·V + f_offset_n, as the
    rig's ``[driver]`` says (``ai_f_channel``, ``f_n_per_v``, ``f_offset_n``)."""

    channel: str = ANALOG_INPUTS[0]
    f_n_per_v: float = 100.0
    f_offset_n: float = 0.0


def _int(text: str) -> int | None:
    """A non-negative integer argument, or None."""
    return int(text) if text.isdigit() and len(text) <= 10 else None


@dataclass
class ServoSettings:
    """The virtual controller's servo cycle, closed loop, travel and memory."""

    servo_period_s: float = 1e-4  # servo update interval (s): 10 kHz, an E-709-class rate
    ki_v_per_um_s: float = 2000.0  # integral gain (V per µm·s): ~100 Hz loop on a 0.3 µm/V stack
    travel_um: tuple[float, float] = (-10.0, 110.0)  # MOV targets outside are error 7
    settle_window_um: float = 0.05  # ONT? window (µm)
    wave_tables: int = 2
    max_wave_points: int = 65536  # points one wave table holds (0x13000004)
    record_tables: int = 3  # data recorder tables (0x16000300, TNR?): control value, position, load cell
    record_max_points: int = 98304  # points of all recorder tables together (0x16000200): 32768 per table
    max_gap_s: float = 1.0  # an idle silence longer than this advances the plant by this much only


@dataclass
class WaveGenerator:
    """One wave generator: its table, cycles, table rate and where it is."""

    table: int = 0  # WSL: 0 none
    cycles: int = 1  # WGC: 0 endless
    rate: int = 1  # WTR: servo cycles per table point
    interpolation: int = INTERP_NONE
    mode: int = 0  # WGO as last set
    running: bool = False
    start_tick: int = 0
    cycles_done: int = 0


@dataclass
class Recorder:
    """The data recorder: per table a (source, option) and a trigger; samples every ``rate`` cycles."""

    config: list[tuple[str, int]] = field(default_factory=list)
    triggers: list[int] = field(default_factory=list)
    rate: int = 1
    data: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    count: int = 0
    recording: bool = False
    start_tick: int = 0


class ControllerState:
    """What :class:`~sim_backends.virtual.gcs.controller.GcsController` holds and runs between requests:
    its state, the servo clock, and the argument parsing its commands share."""

    def __init__(
        self,
        plant: PlantLike,
        now: Callable[[], float] = time.monotonic,
        servo: ServoSettings | None = None,
        axis: str = AXIS,
        channel: str = CHANNEL,
        mute_at_s: float | None = None,
        load_cell: LoadCellInput | None = None,
        mute_from: str = "request",
    ) -> None:
        self.plant = plant
        self.now = now
        self.axis = axis
        self.channel = channel
        self.load_cell = load_cell
        inputs = ANALOG_INPUTS if load_cell is None else (load_cell.channel,)
        self.analog_inputs = tuple(dict.fromkeys(inputs + ANALOG_INPUTS))
        self.servo = servo or ServoSettings()
        s = self.servo
        lo, hi = plant.u_range_v
        self.u_min_v, self.u_max_v = float(lo), float(hi)
        self.error = 0
        self.servo_on = False
        self.sva_v = 0.0  # open-loop control value (V)
        self.target_um = 0.0
        self.requests = 0
        self.mute_at_s = mute_at_s
        self.mute_from = mute_from  # "request": after the first request; "wgo": after the first WGO
        self._first_request_t: float | None = None
        self._wgo_t: float | None = None
        self._lock = threading.Lock()
        # the servo clock: cycle k runs at t0 + k·h; ``tick`` is the next cycle to run
        self.t0 = float(now())
        self.tick = 0
        self.u_out_v = 0.0  # output held during the current cycle (V)
        self.x_sample_um = plant.x_um  # sensor sample of the last cycle (µm)
        self.vol_sample_v = plant.u_stack_v  # stack voltage sample of the last cycle (V)
        self.f_sample_n = plant.f_n  # load-cell sample of the last cycle (N; nan: the plant has none)
        self.wave_tables: dict[int, list[float]] = {i: [] for i in range(1, s.wave_tables + 1)}
        self.generator = WaveGenerator()
        per_table = s.record_max_points // s.record_tables
        self.recorder = Recorder(
            config=[(axis, REC_REAL_POSITION)] + [(axis, REC_NOTHING)] * (s.record_tables - 1),
            triggers=[TRIG_DEFAULT] * s.record_tables,
            data=np.zeros((s.record_tables, per_table)),
        )

    # ---------------------------------------------------------------- the servo clock
    @property
    def busy(self) -> bool:
        """The wave generator runs or the recorder records: every servo cycle counts."""
        return self.generator.running or self.recorder.recording

    def _advance(self) -> None:
        """Run every servo cycle due by now (see the module docstring)."""
        h = self.servo.servo_period_s
        due = math.floor((self.now() - self.t0) / h + 1e-9) + 1  # cycles with t_k <= now
        n = due - self.tick
        if n <= 0:
            return
        if self.busy or self.servo_on:
            cap = max(1, round(self.servo.max_gap_s / h))
            if n > cap:  # the process was stopped for longer than max_gap_s: that time is lost
                self.tick += n - cap
                self.generator.start_tick += n - cap
                self.recorder.start_tick += n - cap
                n = cap
            for _ in range(n):
                self._cycle()
            return
        # open loop, nothing playing: a constant output; the sample is the one of the last cycle
        steps = min(n, max(1, round(self.servo.max_gap_s / h)))
        plant = self.plant
        u = self.u_out_v = self.sva_v
        if steps > 1:
            plant.step(u, (steps - 1) * h)
        self.x_sample_um, self.vol_sample_v, self.f_sample_n = plant.x_um, plant.u_stack_v, plant.f_n
        plant.step(u, h)
        self.tick = due

    def _wave_value(self, k: int) -> float:
        """The wave generator's output at cycle ``k`` (it stops, holding its last point, after its
        cycles)."""
        g = self.generator
        points = self.wave_tables.get(g.table, [])
        n = len(points)
        pos = k - g.start_tick
        i, frac = divmod(pos, g.rate)
        cycle, i = divmod(i, n)
        if g.cycles and cycle >= g.cycles:
            g.running = False
            g.cycles_done = g.cycles
            self.sva_v = points[-1]
            return points[-1]
        g.cycles_done = cycle
        v = points[i]
        if g.interpolation == INTERP_LINEAR and frac and i + 1 < n:
            v += (points[i + 1] - v) * (frac / g.rate)
        return v

    def _cycle(self) -> None:
        """One servo cycle: sample, output, record, then the plant runs the cycle with the output held."""
        plant, h = self.plant, self.servo.servo_period_s
        k = self.tick
        x = plant.x_um
        self.x_sample_um, self.vol_sample_v, self.f_sample_n = x, plant.u_stack_v, plant.f_n
        g = self.generator
        wave = self._wave_value(k) if g.running else None
        if self.servo_on:
            target = wave if wave is not None else self.target_um
            u = self.u_out_v + self.servo.ki_v_per_um_s * (target - x) * h
            u = min(max(u, self.u_min_v), self.u_max_v)  # anti-windup: the integrator stops at the rails
            if wave is not None:
                self.target_um = wave
        else:
            u = wave if wave is not None else self.sva_v
            u = min(max(u, self.u_min_v), self.u_max_v)
        r = self.recorder
        if r.recording and (k - r.start_tick) % r.rate == 0:
            j = r.count
            for t, (source, option) in enumerate(r.config):
                r.data[t, j] = self._record_value(option, source, x, u)
            r.count = j + 1
            if r.count >= r.data.shape[1]:
                r.recording = False
        plant.step(u, h)
        self.u_out_v = u
        self.tick = k + 1

    def _record_value(self, option: int, source: str, x: float, u: float) -> float:
        if option == REC_REAL_POSITION:
            return x
        if option == REC_TARGET_POSITION:
            return self.target_um
        if option == REC_POSITION_ERROR:
            return self.target_um - x
        if option == REC_PIEZO_VOLTAGE:
            return self.vol_sample_v
        if option == REC_OPENLOOP_CONTROL:
            return u
        if option == REC_ANALOG_INPUT:
            return self.analog_input_v(source)
        return 0.0

    def analog_input_v(self, channel: str) -> float:
        """The voltage at analog input ``channel`` (V): the load-cell amplifier's output where it is
        wired, 0 V at an open input."""
        lc, f = self.load_cell, self.f_sample_n
        if lc is None or channel != lc.channel or not math.isfinite(f):
            return 0.0
        return (f - lc.f_offset_n) / lc.f_n_per_v

    def tick_if_busy(self) -> None:
        """Run the due servo cycles when something plays (the server's ticker calls this)."""
        with self._lock:
            if self.busy:
                self._advance()

    def _trigger_recording(self, cause: int) -> None:
        """Start recording at the next cycle when a table's trigger source is ``cause`` (WGO: always)."""
        r = self.recorder
        if cause != TRIG_DEFAULT and cause not in r.triggers:
            return
        r.recording = any(option != REC_NOTHING for _, option in r.config)
        r.count = 0
        r.start_tick = self.tick
        if cause == TRIG_NEXT_COMMAND:
            r.triggers = [TRIG_DEFAULT if t == TRIG_NEXT_COMMAND else t for t in r.triggers]

    def _set_error(self, code: int) -> None:
        self.error = code

    def _axes(self, args: list[str], ids: tuple[str, ...] | None = None) -> list[str] | None:
        """Ids of a query (all when none are given); None (error 15) for an unknown one."""
        ids = ids or (self.axis,)
        if not args:
            return list(ids)
        for a in args:
            if a not in ids:
                self._set_error(E_INVALID_AXIS)
                return None
        return args

    def _pairs(self, args: list[str]) -> list[tuple[str, float]] | None:
        """``{<id> <value>}`` pairs of a set command; None when the syntax or an id is bad."""
        if not args or len(args) % 2:
            self._set_error(E_PARAM_SYNTAX)
            return None
        out = []
        for i in range(0, len(args), 2):
            if args[i] != self.axis:
                self._set_error(E_INVALID_AXIS)
                return None
            v = parse_number(args[i + 1].encode("ascii"))  # the grammar the driver parses
            if v is None:
                self._set_error(E_PARAM_SYNTAX)
                return None
            out.append((args[i], v))
        return out

    def _int_pairs(self, args: list[str], width: int, ids: range) -> list[list[int]] | None:
        """Groups of ``width`` non-negative integers whose first is one of ``ids``; None on an error."""
        if not args or len(args) % width:
            self._set_error(E_PARAM_SYNTAX)
            return None
        out = []
        for i in range(0, len(args), width):
            group = [_int(a) for a in args[i : i + width]]
            if any(v is None for v in group):
                self._set_error(E_PARAM_SYNTAX)
                return None
            values = [v for v in group if v is not None]
            if values[0] not in ids:
                self._set_error(E_WAVE_GENERATOR_INDEX)
                return None
            out.append(values)
        return out

    def _ids(self, args: list[str], ids: range, error: int) -> list[int] | None:
        """Integer ids of a query (all when none are given); None (``error``) for a bad one."""
        if not args:
            return list(ids)
        out = []
        for a in args:
            v = _int(a)
            if v is None or v not in ids:
                self._set_error(error)
                return None
            out.append(v)
        return out

    def _values(self, ids: list[str], value: Callable[[str], str]) -> bytes:
        return multiline([f"{i}={value(i)}" for i in ids])
