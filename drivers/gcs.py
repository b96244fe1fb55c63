"""The GCS controller driver (``kind = "gcs"``): a piezo controller speaking PI's GCS 2.0 ASCII protocol over
any pyserial URL (``/dev/ttyUSB0``, ``socket://host:port``, ``loop://``, a pseudo-terminal path).

Per tick, one round trip: ``read()`` sends ``POS? <axis>`` and ``VOL? <channel>`` together (and
``TAV? <ai_f_channel>`` when a load-cell amplifier is wired to one of the controller's analog inputs) and
waits for the answers; ``write(volts)`` sends ``SVA <axis> <volts>`` (open-loop voltage, servo off) and
does not wait. GCS set commands do not answer, so errors are only known through ``ERR?``. The driver appends
``ERR?`` to the ``SVA`` every ``err_check_every`` ticks and reads its answer, which the controller sends
before the next tick's position, with that next read: error checking costs no round trip of its own, only
a few bytes, and an error caused by a setpoint surfaces one period later as :class:`DeviceFault`.
Checking every tick (the default) is what a safety-relevant loop wants; a larger value saves the
controller's parse time on slow serial links.

Replies are lines ending in LF; a multi-line reply has a space before the LF of every line but the last.
The parsers (``drivers.protocols.gcs``, which the virtual controller shares) accept exactly
``<id>=<number>`` for values and an integer for ``ERR?``; anything else is a :class:`DeviceReplyError`,
and a missing answer a :class:`DriverTimeout`. Because answers arrive in the order of the requests, a
garbled line still counts as one answer and the stream stays aligned. After a timeout, an overlong line or
a broken reply the driver no longer knows how many stale answers are still on their way, so before its
next request it resynchronises: it discards pending input, sends ``*IDN?`` and drops every line up to the
identification it read at ``open`` (bounded by ``resync_timeout_s``; after a resync that found the
controller silent, by ``timeout_s`` until it answers again, so a dead controller costs the loop one read
timeout a tick, not one resync timeout).

Measured with ``benchmarks/bench_drivers.py`` against the virtual controller in another process, over TCP
on loopback, on a shared 2-CPU VM under SCHED_FIFO (two runs):

- ``read()`` round trip (without ``TAV?``): median 77–91 µs, p99 ≈ 200 µs. That is 1.1–1.2× the bare
  ``POS?`` exchange on the same socket.
- A whole tick (``read()`` + ``write()``): median 97–111 µs.
- Sustained loop rate: 1–2 kHz, depending on the machine's load. At that rate the driver misses no more
  deadlines than a no-op loop does on the same machine.
- No rate runs 10 s without a single overrun on that machine, because the machine itself stalls for
  120–160 ms.

Over RS-232 at 115200 baud, the ~55 bytes of a tick take ~5 ms on the wire alone, so use a period of at
least 10 ms there.

Device-timed playback (``plan_timed``, ``play_timed``: the controller's wave generator plays a table and
its data recorder records it, on the controller's servo clock) is in ``drivers.gcs_timed``.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import time
from typing import Any

import serial
from pydantic import Field, model_validator

from drivers.base import (
    STATUS_NO_LOAD,
    STATUS_OK,
    DeviceFault,
    DeviceReplyError,
    Driver,
    DriverContext,
    DriverSettings,
    DriverTimeout,
    HardwareLimits,
    Measurement,
    OutputRangeSettings,
    TransportError,
)
from drivers.gcs_timed import WAVE_GENERATOR, GcsTimedPlayback
from drivers.protocols.gcs import (
    AXIS_ID,
    E_NO_ERROR,
    GCS_ERRORS,
    SPACE,
    parse_error_code,
    parse_value,
    reply_lines,
)

MAX_REPLY_BYTES = 65536


class ReplyOverflow(DeviceReplyError):
    """A reply grew past ``MAX_REPLY_BYTES`` without its terminator: the stream's alignment is lost."""


class ReplyReader:
    """The byte stream of a pyserial port: writes, and replies split on the GCS line terminator.

    ``read_reply`` returns one whole reply without its final LF (internal ``" \\n"`` separators kept), or
    raises :class:`DriverTimeout` at its deadline; a reply longer than ``MAX_REPLY_BYTES`` is dropped
    with a :class:`DeviceReplyError`. pyserial opens the port (any URL); when the port has a file
    descriptor (serial devices, pseudo-terminals, ``socket://``), the tick reads and writes that
    descriptor with ``poll`` and ``os.read``/``os.write``: pyserial's own ``read``/``write`` build a
    timeout object and call ``select`` several times per call, which measured 40 µs more per round trip
    on loopback than the exchange itself. Ports without one (``loop://``) go through pyserial.
    """

    def __init__(self, port: Any, where: str) -> None:
        self.port = port
        self.where = where
        self.buf = bytearray()
        self._scan = 0  # bytes of buf already known to hold no final LF
        self.fd: int | None = None
        try:
            fd = port.fileno()
        except (AttributeError, OSError, ValueError, serial.SerialException):
            fd = None
        if isinstance(fd, int) and fd >= 0:
            self.fd = fd
            os.set_blocking(fd, False)
            self._poll_in = select.poll()
            self._poll_in.register(fd, select.POLLIN | select.POLLERR | select.POLLHUP)
            self._poll_out = select.poll()
            self._poll_out.register(fd, select.POLLOUT | select.POLLERR | select.POLLHUP)

    # ---------------------------------------------------------------- writing
    def write(self, data: bytes, timeout_s: float = 0.5) -> None:
        """All of ``data``; :class:`TransportError` when the port fails or stays full for ``timeout_s``."""
        fd = self.fd
        if fd is None:
            try:
                self.port.write(data)
            except (serial.SerialException, OSError) as exc:
                raise TransportError(f"{self.where}: write failed: {exc}") from None
            return
        view = memoryview(data)
        while view:
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                if not self._poll_out.poll(timeout_s * 1000.0):
                    raise TransportError(f"{self.where}: write failed: output stays full") from None
                continue
            except OSError as exc:
                raise TransportError(f"{self.where}: write failed: {exc.strerror or exc}") from None
            view = view[n:]

    # ---------------------------------------------------------------- reading
    def clear(self) -> None:
        """Forget buffered input and whatever the port holds now."""
        self.buf.clear()
        self._scan = 0
        try:
            if self.fd is None:
                self.port.reset_input_buffer()
                return
            while self._poll_in.poll(0):
                if not os.read(self.fd, 65536):
                    raise TransportError(f"{self.where}: connection closed by the other end")
        except BlockingIOError:
            return
        except (serial.SerialException, OSError) as exc:
            raise TransportError(f"{self.where}: {exc}") from None

    def _take(self) -> bytes | None:
        buf = self.buf
        pos = self._scan
        while True:
            i = buf.find(b"\n", pos)
            if i < 0:
                self._scan = max(len(buf) - 1, 0)
                return None
            if i > 0 and buf[i - 1] == SPACE:  # continuation: the reply goes on
                pos = i + 1
                continue
            reply = bytes(buf[:i])
            del buf[: i + 1]
            self._scan = 0
            return reply

    def _fill(self, deadline: float) -> None:
        """Append what arrives before ``deadline`` (maybe nothing)."""
        fd = self.fd
        if fd is None:
            port = self.port
            try:
                n = port.in_waiting
                chunk = port.read(n if n > 0 else 1)
            except (serial.SerialException, OSError) as exc:
                raise TransportError(f"{self.where}: {exc}") from None
        else:
            left_ms = (deadline - time.monotonic()) * 1000.0
            if not self._poll_in.poll(max(left_ms, 0.0)):
                return
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                return
            except OSError as exc:
                raise TransportError(f"{self.where}: read failed: {exc.strerror or exc}") from None
            if not chunk:
                raise TransportError(f"{self.where}: connection closed by the other end")
        if chunk:
            self.buf += chunk

    def read_reply(self, deadline: float) -> bytes:
        """The next reply; :class:`DriverTimeout` at ``deadline`` (time.monotonic), TransportError when
        the port fails."""
        while True:
            reply = self._take()
            if reply is not None:
                return reply
            if len(self.buf) > MAX_REPLY_BYTES:
                self.buf.clear()
                self._scan = 0
                raise ReplyOverflow(f"{self.where}: reply longer than {MAX_REPLY_BYTES} bytes")
            if time.monotonic() >= deadline:
                raise DriverTimeout(f"{self.where}: no complete reply within the timeout")
            self._fill(deadline)


class GcsSettings(OutputRangeSettings):
    """``[driver]`` of a GCS controller rig (``kind = "gcs"``)."""

    url: str = Field(
        "socket://127.0.0.1:50000", description="pyserial URL: /dev/ttyUSB0, socket://host:port, loop://"
    )
    baudrate: int = Field(115200, gt=0, description="serial baud rate (ignored by socket://)")
    axis: str = Field("1", description="GCS axis id of the stage (POS?, SVA, SVO)")
    channel: int = Field(1, ge=1, description="piezo output channel (VOL?)")
    err_check_every: int = Field(
        1, ge=0, description="ERR? piggybacked on every n-th setpoint; 0: only at open and close"
    )
    resync_timeout_s: float = Field(0.5, gt=0.0, description="time allowed to resynchronise the stream (s)")
    open_timeout_s: float = Field(
        1.0, gt=0.0, description="time the controller has for each reply at open (s)"
    )
    poll_s: float = Field(
        0.02, gt=0.0, le=1.0, description="device-timed playback: how often the driver polls POS?/DRL? (s)"
    )
    # the paper's CRPI model and its load branch need the load force f_n: with a load cell on the stage,
    # its amplifier's output goes to an analog input of the controller, which TAV? reads
    ai_f_channel: int | None = Field(
        None, ge=1, description="analog input (TAV?) of the load-cell amplifier; none: no load cell wired"
    )
    f_n_per_v: float = Field(100.0, description="load cell scaling at that input (N per V)")
    f_offset_n: float = Field(0.0, description="load at 0 V load-cell output (N)")

    @model_validator(mode="after")
    def _check(self) -> GcsSettings:
        if AXIS_ID.fullmatch(self.axis) is None:
            raise ValueError(f"axis must be 1-16 letters, digits or _, got {self.axis!r}")
        if self.f_n_per_v == 0.0:
            raise ValueError("f_n_per_v must not be 0")
        return self


class GcsDriver(GcsTimedPlayback, Driver):
    """Open-loop voltage control of one axis of a GCS 2.0 controller (see the module docstring)."""

    kind = "gcs"
    Settings = GcsSettings
    device_timed = True

    def __init__(self, settings: DriverSettings, context: DriverContext) -> None:
        super().__init__(settings, context)
        assert isinstance(settings, GcsSettings)
        self.s: GcsSettings = settings
        self._limits = settings.limits()
        self.port: Any = None
        self.reader: ReplyReader | None = None
        self.idn = b""
        self.u_measured_v = math.nan  # VOL? of the last read (V)
        self._axis = settings.axis.encode()
        self._channel = str(settings.channel).encode()
        self._query = b"POS? %s\nVOL? %s\n" % (self._axis, self._channel)
        self._force = str(settings.ai_f_channel).encode() if settings.ai_f_channel is not None else b""
        if self._force:
            self._query += b"TAV? %s\n" % self._force
        self._err_pending = 0  # ERR? answers owed before this tick's POS?/VOL?
        self._ticks = 0
        self._desync = False
        self._silent = False  # the last resync found no controller answering
        self._wave_running = False  # this driver started the wave generator and has not seen it stop

    @property
    def limits(self) -> HardwareLimits:
        return self._limits

    @property
    def transport(self) -> str:
        return self.s.url

    def identity(self) -> str:
        """The controller's ``*IDN?`` answer (read at ``open``)."""
        return self.idn.decode("ascii", errors="replace").strip() or self.kind

    # ------------------------------------------------------------------ plumbing
    def _send(self, data: bytes) -> None:
        assert self.reader is not None
        try:
            self.reader.write(data, max(self.s.timeout_s, 0.5))
        except TransportError:
            self._desync = True
            raise

    def _reply(self, timeout_s: float) -> bytes:
        assert self.reader is not None
        try:
            return self.reader.read_reply(time.monotonic() + timeout_s)
        except (DriverTimeout, DeviceReplyError):
            self._desync = True
            raise

    def query(self, command: str, timeout_s: float | None = None) -> bytes:
        """Send one query and return its reply (for set-up and tools, not for the tick)."""
        if self.port is None:
            raise TransportError(f"{self.s.url}: not open")
        self._send(command.encode("ascii") + b"\n")
        return self._reply(self.s.timeout_s if timeout_s is None else timeout_s)

    def check_error(self) -> None:
        """``ERR?``; raises :class:`DeviceFault` when the controller reports an error."""
        _raise_gcs_error(self.s.url, parse_error_code(self.query("ERR?")))

    def resync(self) -> None:
        """Discard stale answers: flush, ``*IDN?``, drop every reply up to the identification.

        Bounded by ``resync_timeout_s``; once a resync has found the controller silent, the next ones
        wait only ``timeout_s`` until it answers again, so a loop ramping a dead controller to its safe
        voltage ticks at the read timeout rather than at the resync timeout."""
        assert self.reader is not None
        self.reader.clear()
        self._send(b"*IDN?\n")
        wait = self.s.timeout_s if self._silent else self.s.resync_timeout_s
        deadline = time.monotonic() + wait
        while True:
            try:
                reply = self.reader.read_reply(deadline)
            except DeviceReplyError:
                continue
            except DriverTimeout:
                self._silent = True
                raise
            if reply == self.idn:
                break
        self._err_pending = 0
        self._desync = False
        self._silent = False

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        if self.is_open:
            return
        s = self.s
        try:
            port = serial.serial_for_url(
                s.url, baudrate=s.baudrate, timeout=s.timeout_s, write_timeout=max(s.timeout_s, 0.5)
            )
        except (serial.SerialException, ValueError, OSError) as exc:
            raise TransportError(f"{s.url}: cannot open: {exc}") from None
        sock = getattr(port, "_socket", None)  # pyserial's socket:// handler leaves Nagle on
        if isinstance(sock, socket.socket):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.port = port
        self.reader = ReplyReader(port, s.url)
        try:
            self.reader.clear()
            t_open = s.open_timeout_s
            self.idn = self.query("*IDN?", t_open)
            if not self.idn.strip():
                raise DeviceReplyError(f"{s.url}: empty reply to *IDN?")
            if self.idn.strip() == b"*IDN?":
                raise DeviceReplyError(
                    f"{s.url}: the port echoes what is sent (loop:// or a terminal in echo mode); "
                    "no controller answers"
                )
            self.query("ERR?", t_open)  # clears an error left from before; its value is history
            axes = [a.strip() for a in reply_lines(self.query("SAI?", t_open))]
            if s.axis not in axes:
                raise DeviceFault(f"{s.url}: axis {s.axis!r} is not among the controller's axes {axes}")
            self._send(b"SVO %s 0\n" % self._axis)  # open loop: SVA drives the voltage
            self._send(b"SVA %s %.4f\n" % (self._axis, self._limits.clamp(0.0)))
            _raise_gcs_error(s.url, parse_error_code(self.query("ERR?", t_open)))
            self._desync = False
            self._err_pending = 0
            self.is_open = True
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._wave_running and self.port is not None:  # never leave a table playing behind
            with contextlib.suppress(TransportError, serial.SerialException, OSError):
                self._send(b"WGO %d 0\n" % WAVE_GENERATOR)
            self._wave_running = False
        port, self.port = self.port, None
        self.reader = None
        self.is_open = False
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()

    # ------------------------------------------------------------------ hot path
    def read(self) -> Measurement:
        if self.port is None:
            raise TransportError(f"{self.s.url}: read before open")
        if self._desync:
            self.resync()
        m = self.measurement
        self._send(self._query)
        deadline = time.monotonic() + self.s.timeout_s
        assert self.reader is not None
        failure: DeviceReplyError | None = None
        fault = 0
        x_um = u_v = f_v = math.nan
        try:
            while self._err_pending:
                self._err_pending -= 1
                try:
                    fault = fault or parse_error_code(self.reader.read_reply(deadline))
                except DeviceReplyError as exc:
                    failure = failure or exc
            try:
                x_um = parse_value(self.reader.read_reply(deadline), self._axis)
            except DeviceReplyError as exc:
                failure = failure or exc
            try:
                u_v = parse_value(self.reader.read_reply(deadline), self._channel)
            except DeviceReplyError as exc:
                failure = failure or exc
            if self._force:
                try:
                    f_v = parse_value(self.reader.read_reply(deadline), self._force)
                except DeviceReplyError as exc:
                    failure = failure or exc
        except DriverTimeout:
            self._desync = True
            asked = "POS?/VOL?/TAV?" if self._force else "POS?/VOL?"
            raise DriverTimeout(f"{self.s.url}: no reply to {asked} within {self.s.timeout_s:g} s") from None
        if failure is not None:
            if isinstance(failure, ReplyOverflow):
                self._desync = True  # a garbled line still counts as one answer; an endless one does not
            raise DeviceReplyError(f"{self.s.url}: {failure}")
        _raise_gcs_error(self.s.url, fault)
        # dated when the answer is in: the controller samples as it answers, so after a stalled round trip
        # the request time would date a fresh sample to the start of the stall
        m.t_s = self.context.now()
        m.x_um = x_um
        if self._force:
            m.f_n = self.s.f_n_per_v * f_v + self.s.f_offset_n  # as the PCI-1716's load cell
            m.status = STATUS_OK
        else:
            m.f_n = math.nan
            m.status = STATUS_NO_LOAD
        self.u_measured_v = u_v
        return m

    def write(self, volts: float) -> None:
        if self.port is None:
            raise TransportError(f"{self.s.url}: write before open")
        v = self._limits.clamp(volts)
        self._ticks += 1
        every = self.s.err_check_every
        if every and self._ticks % every == 0 and not self._desync:
            self._send(b"SVA %s %.4f\nERR?\n" % (self._axis, v))
            self._err_pending += 1
        else:
            self._send(b"SVA %s %.4f\n" % (self._axis, v))

    def safe_state(self, safe_v: float = 0.0) -> None:
        """``SVA`` the safe voltage at once, without ``ERR?``: there is no one left to act on an error."""
        if self.port is None:
            return
        with contextlib.suppress(TransportError, serial.SerialException, OSError):
            if self._wave_running:  # SVA is refused (error 73) while the generator plays: stop it first
                self._send(b"WGO %d 0\n" % WAVE_GENERATOR)
                self._wave_running = False
            self._send(b"SVA %s %.4f\n" % (self._axis, self._limits.clamp(safe_v)))
            self.port.flush()  # a serial line: wait until the bytes are out


def _raise_gcs_error(where: str, code: int) -> None:
    if code != E_NO_ERROR:
        text = GCS_ERRORS.get(code, "see the controller manual")
        raise DeviceFault(f"{where}: controller error {code} ({text})")
