"""Device-timed playback on a GCS controller, the ``plan_timed`` and ``play_timed`` of
:class:`drivers.gcs.GcsDriver`: the plan read from the controller, the wave table upload, the wave
generator and data recorder set-up, the poll while it plays and the recorder's readout.

The controller's wave generator plays the table and its data recorder records, both on the
controller's servo clock, free of host jitter. The plan reads the servo update time, the wave table
size and the recorder's size from the controller (``SPA?`` of ``0x0E000200``, ``0x13000004``,
``0x16000200``, ``0x16000300``), so a real controller's own figures are used: the wave table rate
(``WTR``, servo cycles per point, linear interpolation between points when above 1) is the smallest
that fits the table, the record table rate (``RTR``) the smallest that fits the recording (or the one
asked for). Playback: ``WGO 1 0``, ``WCL``, the points in ``WAV <t> X|& PNT`` lines of at most
``MAX_LINE`` bytes, ``WSL``, ``WGC 1 1`` (one cycle), ``WTR``, ``DRC`` (table 1: the open-loop control
value, record option 14; table 2: the position, option 2; with a load cell on analog input
``ai_f_channel`` and a third table, table 3: its voltage, option 81), ``DRT 0 0 0``, ``RTR``, ``ERR?``; then
``WGO 1 1`` starts the generator and the recorder at the same servo cycle. While it plays the driver
polls ``POS?``, ``DRL?`` and ``#9`` every ``poll_s`` and hands the position to the caller's watch
(which may stop it: ``WGO 1 0``); then it reads the recorder with ``DRR?`` in chunks.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import (
    DeviceFault,
    DeviceReplyError,
    DriverError,
    DriverTimeout,
    HardwareLimits,
    TimedGrid,
    TimedRecord,
    TransportError,
    Watch,
)
from drivers.protocols.gcs import (
    E_NO_ERROR,
    GCS_ERRORS,
    INTERP_LINEAR,
    INTERP_NONE,
    P_DATA_REC_CHAN_NUMBER,
    P_DATA_REC_MAX_POINTS,
    P_MAX_WAVE_POINTS,
    P_SERVO_UPDATE_TIME,
    REC_ANALOG_INPUT,
    REC_OPENLOOP_CONTROL,
    REC_REAL_POSITION,
    parse_error_code,
    parse_gcs_array,
    parse_int,
    parse_param,
    parse_value,
)

MAX_LINE = 256  # a request line longer than this is too long for PI's controllers (error 3)
WAVE_TABLE = 1  # the wave table and generator the driver plays through
WAVE_GENERATOR = 1
DRR_CHUNK = 2000  # points per DRR? request of two columns (fewer of three): inside gcs.MAX_REPLY_BYTES

if TYPE_CHECKING:
    from drivers.gcs import GcsSettings, ReplyReader


class GcsTimedPlayback:
    """The wave generator and data recorder of :class:`drivers.gcs.GcsDriver` (see the module docstring).
    A mixin: the driver provides the port, the settings and the plumbing declared here."""

    s: GcsSettings
    port: Any
    reader: ReplyReader | None
    _limits: HardwareLimits
    _axis: bytes
    _desync: bool
    _wave_running: bool

    if TYPE_CHECKING:

        def _send(self, data: bytes) -> None: ...
        def query(self, command: str, timeout_s: float | None = None) -> bytes: ...
        def identity(self) -> str: ...

    def _q(self, command: str, timeout_s: float | None = None) -> bytes:
        """A set-up query with the generous open timeout (replies that carry data take longer)."""
        return self.query(command, self.s.open_timeout_s if timeout_s is None else timeout_s)

    def _param(self, param: int) -> float:
        return parse_param(self._q(f"SPA? 1 0x{param:08X}"), b"1", param)

    def _check(self, what: str) -> None:
        code = parse_error_code(self._q("ERR?"))
        if code != E_NO_ERROR:
            text = GCS_ERRORS.get(code, "see the controller manual")
            raise DeviceFault(f"{self.s.url}: {what}: controller error {code} ({text})")

    def plan_timed(self, duration_s: float, rate_hz: float | None = None) -> TimedGrid:
        """The wave and record table rates that fit ``duration_s`` into the controller's memory (see the
        module docstring); ``rate_hz`` caps the record rate (None: as fast as the recorder allows)."""
        if self.port is None:
            raise TransportError(f"{self.s.url}: plan before open")
        servo = self._param(P_SERVO_UPDATE_TIME)
        max_wave = int(self._param(P_MAX_WAVE_POINTS))
        tables = int(self._param(P_DATA_REC_CHAN_NUMBER))
        per_table = int(self._param(P_DATA_REC_MAX_POINTS)) // max(tables, 1)
        if not (servo > 0 and max_wave > 1 and tables >= 2 and per_table > 1):
            raise DeviceReplyError(
                f"{self.s.url}: the controller reports no usable wave generator or data recorder "
                f"(servo {servo:g} s, {max_wave} wave points, {tables} tables of {per_table} points)"
            )
        load_table = self.s.ai_f_channel is not None and tables >= 3
        ticks = max(2, math.ceil(duration_s / servo - 1e-9))
        wtr = max(1, math.ceil(ticks / max_wave))
        n_points = math.ceil(ticks / wtr)
        ticks = n_points * wtr
        rtr = max(1, math.ceil(ticks / per_table))
        if rate_hz is not None:
            rtr = max(rtr, round(1.0 / (rate_hz * servo)))
        n_records = min(per_table, math.ceil(ticks / rtr))
        return TimedGrid(
            servo_period_s=servo,
            points_per_s=1.0 / (servo * wtr),
            n_points=n_points,
            record_period_s=servo * rtr,
            n_records=n_records,
            interpolation="linear" if wtr > 1 else "hold",
            info={
                "device": self.identity(),
                "servo_period_s": servo,
                "wave_table_rate": wtr,
                "record_table_rate": rtr,
                "max_wave_points": max_wave,
                "record_points_per_table": per_table,
                "load_record_table": 3 if load_table else 0,  # the table play_timed records f_n in (0: none)
                "load_cell": (
                    f"analog input {self.s.ai_f_channel}, record table 3"
                    if load_table
                    else "not recorded: the controller has 2 record tables"
                    if self.s.ai_f_channel is not None
                    else "none wired"
                ),
            },
        )

    def _upload(self, u_v: Any) -> None:
        """The points into wave table 1 in ``WAV`` lines that each fit ``MAX_LINE``."""
        values = [b"%.4f" % self._limits.clamp(float(v)) for v in u_v]
        lines: list[bytes] = []
        i = 0
        while i < len(values):
            head = b"WAV %d %s PNT %d " % (WAVE_TABLE, b"X" if i == 0 else b"&", i + 1)
            room = MAX_LINE - len(head) - 8  # the count field and the LF
            j, used = i, 0
            while j < len(values) and used + len(values[j]) + 1 <= room:
                used += len(values[j]) + 1
                j += 1
            lines.append(head + b"%d " % (j - i) + b" ".join(values[i:j]) + b"\n")
            i = j
        for k in range(0, len(lines), 200):  # in bursts, each checked, so an error names its place
            self._send(b"".join(lines[k : k + 200]))
            self._check(f"wave table upload (line {k + 1} of {len(lines)})")

    def play_timed(self, u_v: Any, grid: TimedGrid, watch: Watch | None = None) -> TimedRecord:
        """Play ``u_v`` through the wave generator and return what the data recorder recorded (see the
        module docstring). A ``watch`` reason stops the generator where it is (the output stays there;
        the caller ramps it down); what was recorded up to then is returned. The recorder is read in whole
        ``DRR?`` chunks as they fill, so a failure mid-playback carries the points read so far
        (``DriverError.partial``)."""
        if self.port is None:
            raise TransportError(f"{self.s.url}: play before open")
        info = grid.info
        wtr, rtr = int(info["wave_table_rate"]), int(info["record_table_rate"])
        axb = self._axis
        ai_f = self.s.ai_f_channel
        load_table = ai_f is not None and int(info.get("load_record_table", 0)) == 3
        drc = b"DRC 1 %s %d 2 %s %d" % (axb, REC_OPENLOOP_CONTROL, axb, REC_REAL_POSITION)
        if load_table and ai_f is not None:
            drc += b" 3 %d %d" % (ai_f, REC_ANALOG_INPUT)
        cols = 3 if load_table else 2
        self._send(b"WGO %d 0\nWCL %d\n" % (WAVE_GENERATOR, WAVE_TABLE))
        self._check("wave generator stop and wave table clear (WGO, WCL)")
        self._upload(u_v)
        n = int(parse_param(self._q(f"WAV? {WAVE_TABLE} 1"), str(WAVE_TABLE).encode(), 1))
        if n != len(u_v):
            raise DeviceReplyError(f"{self.s.url}: wave table holds {n} points, {len(u_v)} were sent")
        interp = INTERP_LINEAR if grid.interpolation == "linear" else INTERP_NONE
        self._send(
            b"".join(
                (
                    b"WSL %d %d\n" % (WAVE_GENERATOR, WAVE_TABLE),
                    b"WGC %d 1\n" % WAVE_GENERATOR,
                    b"WTR %d %d %d\n" % (WAVE_GENERATOR, wtr, interp),
                    drc + b"\n",
                    b"DRT 0 0 0\n",
                    b"RTR %d\n" % rtr,
                )
            )
        )
        self._check("wave generator and data recorder set-up")
        self._send(b"WGO %d 1\n" % WAVE_GENERATOR)
        self._wave_running = True
        self._check("wave generator start (WGO)")
        stopped_by = ""
        poll = b"POS? %s\nDRL? 1\n\x09" % axb
        t_start = time.monotonic()
        deadline = t_start + grid.duration_s * 2.0 + 10.0  # a controller that stops recording
        recorded = 0
        rows: list[list[float]] = []
        tables = " ".join(str(t) for t in range(1, cols + 1))
        chunk_n = DRR_CHUNK * 2 // cols

        def fetch(upto: int) -> None:
            """Read the recorder's points after those in ``rows`` up to point ``upto`` (1-based)."""
            while len(rows) < upto:
                start = len(rows) + 1
                count = min(chunk_n, upto - len(rows))
                header, chunk = parse_gcs_array(self._q(f"DRR? {start} {count} {tables}", 5.0))
                if len(chunk) != count or (chunk and len(chunk[0]) != cols):
                    raise DeviceReplyError(
                        f"{self.s.url}: DRR? {start} {count} answered {len(chunk)} rows "
                        f"(NDATA {header.get('NDATA')}, DIM {header.get('DIM')})"
                    )
                rows.extend(chunk)

        try:
            while True:
                self._send(poll)
                limit = time.monotonic() + self.s.open_timeout_s
                assert self.reader is not None
                try:
                    x = parse_value(self.reader.read_reply(limit), self._axis)
                    recorded = int(parse_value(self.reader.read_reply(limit), b"1"))
                    running = parse_int(self.reader.read_reply(limit), "#9") & 1
                except (DriverTimeout, DeviceReplyError):
                    self._desync = True
                    raise
                done = recorded >= grid.n_records and not running
                self._wave_running = bool(running)
                if watch is not None and not done:
                    reason = watch(time.monotonic() - t_start, x, min(1.0, recorded / grid.n_records))
                    if reason:
                        self._send(b"WGO %d 0\n" % WAVE_GENERATOR)
                        self._wave_running = False
                        stopped_by = reason
                        recorded = int(parse_value(self._q("DRL? 1"), b"1"))
                        break
                if done:
                    break
                if time.monotonic() > deadline:
                    raise DriverTimeout(
                        f"{self.s.url}: the data recorder holds {recorded} of {grid.n_records} points "
                        f"{time.monotonic() - t_start:.1f} s after WGO"
                    )
                # whole chunks as they fill, so that a device that stops answering leaves them on the host
                fetch(len(rows) + (min(recorded, grid.n_records) - len(rows)) // chunk_n * chunk_n)
                time.sleep(self.s.poll_s)
            fetch(min(recorded, grid.n_records))
        except DriverError as exc:
            exc.partial = self._timed_record(rows, cols, load_table, grid, "driver_error")
            raise
        return self._timed_record(rows, cols, load_table, grid, stopped_by)

    def _timed_record(
        self, rows: list[list[float]], cols: int, load_table: bool, grid: TimedGrid, stopped_by: str
    ) -> TimedRecord:
        """The recorder's ``rows`` (output V, position µm, and the load input V with ``load_table``) as a
        record on ``grid``."""
        data = np.asarray(rows, dtype=float).reshape(-1, cols)
        k = data.shape[0]
        s = self.s
        f_n = s.f_n_per_v * data[:, 2] + s.f_offset_n if load_table else np.full(k, math.nan)
        return TimedRecord(
            t_s=np.arange(k, dtype=float) * grid.record_period_s,
            u_v=data[:, 0].copy(),
            x_um=data[:, 1].copy(),
            f_n=f_n,
            complete=not stopped_by and k >= grid.n_records,
            stopped_by=stopped_by,
            info=dict(grid.info),
        )
