"""The virtual GCS controller's protocol engine: :class:`GcsController` takes one request line and gives
its reply (or nothing), through the command table that maps each mnemonic to its handler; the
identification, axis, servo, motion and parameter commands are here, the wave generator's in
``wave_generator.py``, the data recorder's in ``data_recorder.py``, the state and servo clock they act on
in ``servo.py``.

One axis (``1`` by default) drives the plant's stack through one piezo channel (``1``). Commands
(case-insensitive mnemonics, arguments separated by spaces, one command per line, LF-terminated):

==========  ===========================================================================================
``*IDN?``   identification
``ERR?``    the last error number, then reset to 0 (PI: only the last error is kept)
``CSV?``    GCS syntax version (2.0)
``SAI?``    axis identifiers (``SAI? ALL`` too)
``HLP?``    the command list; ``HPA?`` the parameter list
``SPA?``    parameters (servo update time, wave and data recorder sizes); ``SPA`` sets the table rate
``SVO``     servo (closed loop) on/off: ``SVO 1 1``; ``SVO?`` reads it
``SVA``     open-loop control value (stack volts): ``SVA 1 42.0``, servo off only; ``SVA?`` reads it
``VOL?``    the stack voltage of piezo channel 1 (V)
``POS?``    the sensor position (µm)
``TAV?``    the voltage at analog input 2 (V): the load-cell amplifier's output when the rig wires one
            there (``ai_f_channel``), else 0 V
``MOV``     closed-loop target (µm), servo on only; ``MOV?`` reads it
``ONT?``    on target: servo on and within ``settle_window_um`` of the target
``WAV``     wave table definition: ``PNT`` (points), ``SIN_P`` (one sine period), ``LIN`` (a ramp);
            ``WAV?`` its length; ``WCL`` clears a table
``WSL``     wave table of a generator; ``WGC`` its cycles (0: endless); ``WTR`` its table rate (servo
            cycles per point) and interpolation (0 none, 1 linear); ``WGO`` start (bit 0) / stop (0);
            ``WSL?`` ``WGC?`` ``WTR?`` ``WGO?`` ``WGN?`` (cycles done) ``TWG?`` (generators)
``DRC``     data recorder table: source and record option (``HDR?`` lists them); ``DRC?``
``DRT``     trigger source (table 0: all); ``DRT?``; ``RTR`` / ``RTR?`` record table rate (servo cycles)
``DRL?``    points recorded; ``DRR?`` recorded data (GCS array); ``TNR?`` number of tables
``#5``      (byte 0x05) motion status: bit 0 set while the axis is moving
``#7``      (byte 0x07) ready: answers 0xB1
``#9``      (byte 0x09) wave generator status: bit n set while generator n+1 runs
``#24``     (byte 0x18) stop: stops closed-loop motion and the wave generator, sets error 10
==========  ===========================================================================================

Replies: ``<id>=<value>`` lines; in a multi-line reply every line but the last ends in ``" \\n"``, the last
in ``"\\n"``. Set commands do not answer. A malformed request sets a PI error number read by ``ERR?``
(1 syntax, 2 unknown command, 3 too long, 5 move with servo off, 7 target out of travel, 15 invalid axis,
17 value out of range, 54 unknown parameter, 57 no such record table, 58 no such source, 64 read-only
parameter, 73 not while the wave generator runs, 75 no wave table selected, 77 not that much recorded
data, 79 open-loop value with servo on, 401–406 wave table and generator errors); a query with an error
does not answer; nothing stops the server.

Fault injection: ``mute_at_s`` seconds after the first request (``mute_from="wgo"``: after the wave
generator's first start) the controller stops answering (it keeps running its servo cycles), as a controller
whose interface hangs.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

from drivers.protocols.gcs import (
    E_COMMAND_TOO_LONG,
    E_INVALID_AXIS,
    E_MOVE_WITHOUT_SERVO,
    E_NOT_ALLOWED_WHILE_WAVE_RUNS,
    E_OPENLOOP_VALUE_WHEN_SERVO_ON,
    E_PARAM_OUT_OF_RANGE,
    E_PARAM_READ_ONLY,
    E_PARAM_SYNTAX,
    E_POS_OUT_OF_LIMITS,
    E_STOP,
    E_UNKNOWN_COMMAND,
    E_UNKNOWN_PARAMETER,
    P_DATA_REC_CHAN_NUMBER,
    P_DATA_REC_MAX_POINTS,
    P_DATA_REC_TABLE_RATE,
    P_MAX_WAVE_POINTS,
    P_SERVO_UPDATE_TIME,
    TRIG_NEXT_COMMAND,
    TRIG_POSITION_CHANGING_COMMAND,
    multiline,
)
from sim_backends.virtual.gcs.data_recorder import DataRecorderCommands
from sim_backends.virtual.gcs.servo import _int
from sim_backends.virtual.gcs.wave_generator import WaveGeneratorCommands

MAX_LINE = 256  # longer requests are error 3, command too long
IDN = "rtloop, virtual GCS 2.0 piezo controller (E-709 subset), 0000000001, 0.1.0"

HELP = (
    "The following commands are available:",
    "#5 Request Motion Status",
    "#7 Request Controller Ready Status",
    "#9 Get Wave Generator Status",
    "#24 Stop All Axes",
    "*IDN? Get Device Identification",
    "CSV? Get Current Syntax Version",
    "DRC {<RecTableID> <Source> <RecOption>} Set Data Recorder Configuration",
    "DRC? [{<RecTableID>}] Get Data Recorder Configuration",
    "DRL? [{<RecTableID>}] Get Number Of Recorded Points",
    "DRR? [<StartPoint> <NumberOfPoints> [{<RecTableID>}]] Get Recorded Data Values",
    "DRT {<RecTableID> <TriggerSource> <Value>} Set Data Recorder Trigger Source",
    "DRT? [{<RecTableID>}] Get Data Recorder Trigger Source",
    "ERR? Get Error Number",
    "HDR? Get All Data Recorder Options",
    "HLP? Get List Of Available Commands",
    "HPA? Get List Of Available Parameters",
    "MOV {<AxisID> <Position>} Set Target Position",
    "MOV? [{<AxisID>}] Get Target Position",
    "ONT? [{<AxisID>}] Get On-Target State",
    "POS? [{<AxisID>}] Get Real Position",
    "RTR <RecordTableRate> Set Record Table Rate",
    "RTR? Get Record Table Rate",
    "SAI? [ALL] Get List Of Current Axis Identifiers",
    "SPA {<ItemID> <PamID> <PamValue>} Set Volatile Memory Parameters",
    "SPA? [{<ItemID> <PamID>}] Get Volatile Memory Parameters",
    "SVA {<AxisID> <Amplitude>} Set Open-Loop Control Value",
    "SVA? [{<AxisID>}] Get Open-Loop Control Value",
    "SVO {<AxisID> <ServoState>} Set Servo Mode",
    "SVO? [{<AxisID>}] Get Servo Mode",
    "TAV? [{<AnalogInputID>}] Get Analog Input Voltage",
    "TNR? Get Number Of Record Tables",
    "TWG? Get Number Of Wave Generators",
    "VOL? [{<PiezoChannel>}] Get Voltage Of Output Signal Channel",
    "WAV <WaveTableID> <AppendWave> <WaveType> <WaveTypeParameters> Set Waveform Definition",
    "WAV? [{<WaveTableID> <WaveParameterID>}] Get Waveform Definition",
    "WCL {<WaveTableID>} Clear Wave Table Data",
    "WGC {<WaveGenID> <Cycles>} Set Number Of Wave Generator Cycles",
    "WGC? [{<WaveGenID>}] Get Number Of Wave Generator Cycles",
    "WGN? [{<WaveGenID>}] Get Number Of Finished Wave Generator Cycles",
    "WGO {<WaveGenID> <StartMode>} Set Wave Generator Start/Stop Mode",
    "WGO? [{<WaveGenID>}] Get Wave Generator Start/Stop Mode",
    "WSL {<WaveGenID> <WaveTableID>} Set Connection Of Wave Table To Wave Generator",
    "WSL? [{<WaveGenID>}] Get Connection Of Wave Table To Wave Generator",
    "WTR {<WaveGenID> <WaveTableRate> <InterpolationType>} Set Wave Generator Table Rate",
    "WTR? [{<WaveGenID>}] Get Wave Generator Table Rate",
    "end of help",
)


def _fmt(v: float) -> str:
    return f"{v:.6f}"


class GcsController(WaveGeneratorCommands, DataRecorderCommands):
    """The protocol engine: one request line in, one reply (or nothing) out. Thread-safe."""

    # ---------------------------------------------------------------- requests
    def _muted(self) -> bool:
        t = self.now()
        if self._first_request_t is None:
            self._first_request_t = t
        if self.mute_at_s is None:
            return False
        ref = self._first_request_t if self.mute_from == "request" else self._wgo_t
        return ref is not None and t - ref >= self.mute_at_s

    def handle(self, line: bytes) -> bytes:
        """Execute one request (without its LF); the reply bytes, empty for a set command or an error."""
        with self._lock:
            if self._muted():
                return b""
            self.requests += 1
            self._advance()
            if len(line) > MAX_LINE:
                self._set_error(E_COMMAND_TOO_LONG)
                return b""
            try:
                text = line.decode("ascii").strip()
            except UnicodeDecodeError:
                self._set_error(E_PARAM_SYNTAX)
                return b""
            if not text:
                return b""
            parts = text.split()
            cmd, args = parts[0].upper(), parts[1:]
            handler = self._COMMANDS.get(cmd)
            if handler is None:
                self._set_error(E_UNKNOWN_COMMAND)
                return b""
            if TRIG_NEXT_COMMAND in self.recorder.triggers and cmd not in ("DRT", "DRT?", "ERR?"):
                self._trigger_recording(TRIG_NEXT_COMMAND)
            return handler(self, args)

    def handle_control(self, byte: int) -> bytes:
        """A single-character command (#5, #7, #9, #24)."""
        with self._lock:
            if self._muted():
                return b""
            self.requests += 1
            self._advance()
            if byte == 0x05:
                moving = self.servo_on and not self._on_target()
                return b"%d\n" % (1 if moving else 0)
            if byte == 0x07:
                return b"\xb1\n"
            if byte == 0x09:
                return b"%X\n" % (1 if self.generator.running else 0)
            if byte == 0x18:
                if self.servo_on:
                    self.target_um = self.x_sample_um
                if self.generator.running:
                    self.generator.running = False
                    self.sva_v = self.u_out_v  # the output stays where the generator left it
                self._set_error(E_STOP)
                return b""
            self._set_error(E_UNKNOWN_COMMAND)
            return b""

    def _on_target(self) -> bool:
        return self.servo_on and abs(self.x_sample_um - self.target_um) <= self.servo.settle_window_um

    def _idn(self, args: list[str]) -> bytes:
        return (IDN + "\n").encode("ascii")

    def _err(self, args: list[str]) -> bytes:
        code, self.error = self.error, 0
        return b"%d\n" % code

    def _csv(self, args: list[str]) -> bytes:
        return b"2.0\n"

    def _sai(self, args: list[str]) -> bytes:
        if args and not (len(args) == 1 and args[0].upper() == "ALL"):
            self._set_error(E_PARAM_SYNTAX)
            return b""
        return multiline([self.axis])

    def _hlp(self, args: list[str]) -> bytes:
        return multiline(HELP)

    def _svo(self, args: list[str]) -> bytes:
        pairs = self._pairs(args)
        if pairs is None:
            return b""
        for _, v in pairs:
            if v not in (0.0, 1.0):
                self._set_error(E_PARAM_SYNTAX)
                return b""
        for _, v in pairs:
            on = v == 1.0
            if on and not self.servo_on:
                self.target_um = self.x_sample_um  # bumpless: hold where the stage is
            self.servo_on = on
            if not on:
                self.sva_v = self.u_out_v  # open loop keeps the voltage the servo left
        return b""

    def _svo_q(self, args: list[str]) -> bytes:
        ids = self._axes(args)
        return b"" if ids is None else self._values(ids, lambda _: "1" if self.servo_on else "0")

    def _sva(self, args: list[str]) -> bytes:
        pairs = self._pairs(args)
        if pairs is None:
            return b""
        if self.servo_on:
            self._set_error(E_OPENLOOP_VALUE_WHEN_SERVO_ON)
            return b""
        if self.generator.running:
            self._set_error(E_NOT_ALLOWED_WHILE_WAVE_RUNS)
            return b""
        for _, v in pairs:
            if not self.u_min_v <= v <= self.u_max_v:
                self._set_error(E_PARAM_OUT_OF_RANGE)
                return b""
        self.sva_v = pairs[-1][1]
        self._trigger_recording(TRIG_POSITION_CHANGING_COMMAND)
        return b""

    def _sva_q(self, args: list[str]) -> bytes:
        ids = self._axes(args)
        return b"" if ids is None else self._values(ids, lambda _: _fmt(self.sva_v))

    def _vol_q(self, args: list[str]) -> bytes:
        ids = self._axes(args, (self.channel,))
        if ids is None:
            return b""
        return self._values(ids, lambda _: _fmt(self.vol_sample_v))

    def _tav_q(self, args: list[str]) -> bytes:
        ids = self._axes(args, self.analog_inputs)
        if ids is None:
            return b""
        return self._values(ids, lambda i: _fmt(self.analog_input_v(i)))

    def _pos_q(self, args: list[str]) -> bytes:
        ids = self._axes(args)
        if ids is None:
            return b""
        return self._values(ids, lambda _: _fmt(self.x_sample_um))

    def _mov(self, args: list[str]) -> bytes:
        pairs = self._pairs(args)
        if pairs is None:
            return b""
        if not self.servo_on:
            self._set_error(E_MOVE_WITHOUT_SERVO)
            return b""
        if self.generator.running:
            self._set_error(E_NOT_ALLOWED_WHILE_WAVE_RUNS)
            return b""
        lo, hi = self.servo.travel_um
        for _, v in pairs:
            if not lo <= v <= hi:
                self._set_error(E_POS_OUT_OF_LIMITS)
                return b""
        self.target_um = pairs[-1][1]
        self._trigger_recording(TRIG_POSITION_CHANGING_COMMAND)
        return b""

    def _mov_q(self, args: list[str]) -> bytes:
        ids = self._axes(args)
        return b"" if ids is None else self._values(ids, lambda _: _fmt(self.target_um))

    def _ont_q(self, args: list[str]) -> bytes:
        ids = self._axes(args)
        if ids is None:
            return b""
        return self._values(ids, lambda _: "1" if self._on_target() else "0")

    # ---------------------------------------------------------------- parameters
    def _params(self) -> dict[int, tuple[str, str, str]]:
        """Parameter id → (value as the controller prints it, type, description)."""
        s = self.servo
        return {
            P_SERVO_UPDATE_TIME: (f"{s.servo_period_s:.6e}", "FLOAT", "Servo Update Time [s]"),
            P_MAX_WAVE_POINTS: (str(s.max_wave_points), "INT", "Max Number Of Wave Points"),
            P_DATA_REC_TABLE_RATE: (str(self.recorder.rate), "INT", "Data Recorder Table Rate"),
            P_DATA_REC_MAX_POINTS: (str(s.record_max_points), "INT", "Data Recorder Max Points"),
            P_DATA_REC_CHAN_NUMBER: (str(s.record_tables), "INT", "Data Recorder Channel Number"),
        }

    def _spa_q(self, args: list[str]) -> bytes:
        params = self._params()
        if not args:
            return multiline([f"1 0x{pid:08X}={v[0]}" for pid, v in params.items()])
        if len(args) % 2:
            self._set_error(E_PARAM_SYNTAX)
            return b""
        lines = []
        for i in range(0, len(args), 2):
            if args[i] != "1":
                self._set_error(E_INVALID_AXIS)
                return b""
            try:
                pid = int(args[i + 1], 0)
            except ValueError:
                self._set_error(E_PARAM_SYNTAX)
                return b""
            if pid not in params:
                self._set_error(E_UNKNOWN_PARAMETER)
                return b""
            lines.append(f"1 0x{pid:08X}={params[pid][0]}")
        return multiline(lines)

    def _spa(self, args: list[str]) -> bytes:
        if not args or len(args) % 3:
            self._set_error(E_PARAM_SYNTAX)
            return b""
        params = self._params()
        for i in range(0, len(args), 3):
            try:
                pid = int(args[i + 1], 0)
            except ValueError:
                self._set_error(E_PARAM_SYNTAX)
                return b""
            if args[i] != "1":
                self._set_error(E_INVALID_AXIS)
                return b""
            if pid not in params:
                self._set_error(E_UNKNOWN_PARAMETER)
                return b""
            if pid != P_DATA_REC_TABLE_RATE:
                self._set_error(E_PARAM_READ_ONLY)
                return b""
            rate = _int(args[i + 2])
            if rate is None or rate < 1:
                self._set_error(E_PARAM_OUT_OF_RANGE)
                return b""
            self.recorder.rate = rate
        return b""

    def _hpa_q(self, args: list[str]) -> bytes:
        lines = ["The following parameters are valid:"]
        for pid, (_, kind, text) in self._params().items():
            lines.append(f"0x{pid:08X}=\t0\t1\t{kind}\tsystem\t{text}")
        lines.append("end of help")
        return multiline(lines)

    _COMMANDS: ClassVar[dict[str, Callable[[GcsController, list[str]], bytes]]] = {
        "*IDN?": _idn,
        "ERR?": _err,
        "CSV?": _csv,
        "SAI?": _sai,
        "HLP?": _hlp,
        "HPA?": _hpa_q,
        "SPA": _spa,
        "SPA?": _spa_q,
        "SVO": _svo,
        "SVO?": _svo_q,
        "SVA": _sva,
        "SVA?": _sva_q,
        "VOL?": _vol_q,
        "POS?": _pos_q,
        "TAV?": _tav_q,
        "MOV": _mov,
        "MOV?": _mov_q,
        "ONT?": _ont_q,
        "WAV": WaveGeneratorCommands._wav,
        "WAV?": WaveGeneratorCommands._wav_q,
        "WCL": WaveGeneratorCommands._wcl,
        "WSL": WaveGeneratorCommands._wsl,
        "WSL?": WaveGeneratorCommands._wsl_q,
        "WGC": WaveGeneratorCommands._wgc,
        "WGC?": WaveGeneratorCommands._wgc_q,
        "WTR": WaveGeneratorCommands._wtr,
        "WTR?": WaveGeneratorCommands._wtr_q,
        "WGO": WaveGeneratorCommands._wgo,
        "WGO?": WaveGeneratorCommands._wgo_q,
        "WGN?": WaveGeneratorCommands._wgn_q,
        "TWG?": WaveGeneratorCommands._twg_q,
        "DRC": DataRecorderCommands._drc,
        "DRC?": DataRecorderCommands._drc_q,
        "DRT": DataRecorderCommands._drt,
        "DRT?": DataRecorderCommands._drt_q,
        "RTR": DataRecorderCommands._rtr,
        "RTR?": DataRecorderCommands._rtr_q,
        "TNR?": DataRecorderCommands._tnr_q,
        "DRL?": DataRecorderCommands._drl_q,
        "DRR?": DataRecorderCommands._drr_q,
        "HDR?": DataRecorderCommands._hdr_q,
    }
