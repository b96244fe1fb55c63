"""The data recorder's commands of the virtual GCS controller: ``DRC`` (what each table records),
``DRT`` (its trigger), ``RTR`` (the record table rate), ``DRL?``, ``DRR?`` (the recorded data as a GCS
array), ``TNR?``, ``HDR?`` and their queries. What the recorder samples at each servo cycle is in
``servo.py`` (:meth:`ControllerState._cycle`)."""

from __future__ import annotations

from drivers.protocols.gcs import (
    E_NOT_ENOUGH_RECORDED_DATA,
    E_PARAM_OUT_OF_RANGE,
    E_PARAM_SYNTAX,
    E_RECORD_TABLE_DOES_NOT_EXIST,
    E_SOURCE_DOES_NOT_EXIST,
    P_DATA_REC_TABLE_RATE,
    REC_ANALOG_INPUT,
    REC_NOTHING,
    REC_OPENLOOP_CONTROL,
    REC_PIEZO_VOLTAGE,
    REC_POSITION_ERROR,
    REC_REAL_POSITION,
    REC_TARGET_POSITION,
    TRIG_DEFAULT,
    TRIG_NEXT_COMMAND,
    TRIG_POSITION_CHANGING_COMMAND,
    gcs_array,
    multiline,
)
from sim_backends.virtual.gcs.servo import ControllerState, _int

RECORD_OPTIONS: dict[int, str] = {
    REC_NOTHING: "Nothing is recorded",
    REC_TARGET_POSITION: "Target Position of Axis",
    REC_REAL_POSITION: "Real Position of Axis",
    REC_POSITION_ERROR: "Position Error of Axis",
    REC_PIEZO_VOLTAGE: "Voltage of Piezo Channel",
    REC_OPENLOOP_CONTROL: "Open-Loop Control of Axis",
    REC_ANALOG_INPUT: "Voltage of Analog Input",
}
TRIGGER_OPTIONS: dict[int, str] = {
    TRIG_DEFAULT: "Default setting (recording starts with the wave generator, WGO)",
    TRIG_POSITION_CHANGING_COMMAND: "Any command changing the output (SVA, MOV) and WGO",
    TRIG_NEXT_COMMAND: "Next command, then back to the default setting",
}


class DataRecorderCommands(ControllerState):
    """The data recorder's command handlers (the controller's command table names them)."""

    def _tables(self) -> range:
        return range(1, self.servo.record_tables + 1)

    def _drc(self, args: list[str]) -> bytes:
        if not args or len(args) % 3:
            self._set_error(E_PARAM_SYNTAX)
            return b""
        new = list(self.recorder.config)
        for i in range(0, len(args), 3):
            table, source, option = _int(args[i]), args[i + 1], _int(args[i + 2])
            if table is None or table not in self._tables():
                self._set_error(E_RECORD_TABLE_DOES_NOT_EXIST)
                return b""
            if option is None or option not in RECORD_OPTIONS:
                self._set_error(E_PARAM_OUT_OF_RANGE)
                return b""
            valid = (
                (self.channel,)
                if option == REC_PIEZO_VOLTAGE
                else self.analog_inputs
                if option == REC_ANALOG_INPUT
                else (self.axis,)
            )
            if option != REC_NOTHING and source not in valid:
                self._set_error(E_SOURCE_DOES_NOT_EXIST)
                return b""
            new[table - 1] = (source, option)
        self.recorder.config = new
        self.recorder.count = 0  # PI: a new configuration empties the table
        self.recorder.recording = False
        return b""

    def _drc_q(self, args: list[str]) -> bytes:
        ids = self._ids(args, self._tables(), E_RECORD_TABLE_DOES_NOT_EXIST)
        if ids is None:
            return b""
        config = self.recorder.config
        return multiline([f"{t}={config[t - 1][0]} {config[t - 1][1]}" for t in ids])

    def _drt(self, args: list[str]) -> bytes:
        if not args or len(args) % 3:
            self._set_error(E_PARAM_SYNTAX)
            return b""
        triggers = list(self.recorder.triggers)
        for i in range(0, len(args), 3):
            table, source = _int(args[i]), _int(args[i + 1])
            if table is None or (table != 0 and table not in self._tables()):
                self._set_error(E_RECORD_TABLE_DOES_NOT_EXIST)
                return b""
            if source not in TRIGGER_OPTIONS:
                self._set_error(E_PARAM_OUT_OF_RANGE)
                return b""
            for t in self._tables() if table == 0 else (table,):
                triggers[t - 1] = source
        self.recorder.triggers = triggers
        return b""

    def _drt_q(self, args: list[str]) -> bytes:
        ids = self._ids(args, self._tables(), E_RECORD_TABLE_DOES_NOT_EXIST)
        if ids is None:
            return b""
        return multiline([f"{t}={self.recorder.triggers[t - 1]} 0" for t in ids])

    def _rtr(self, args: list[str]) -> bytes:
        rate = _int(args[0]) if len(args) == 1 else None
        if rate is None or rate < 1:
            self._set_error(E_PARAM_OUT_OF_RANGE if rate == 0 else E_PARAM_SYNTAX)
            return b""
        self.recorder.rate = rate
        return b""

    def _rtr_q(self, args: list[str]) -> bytes:
        return b"%d\n" % self.recorder.rate

    def _tnr_q(self, args: list[str]) -> bytes:
        return b"%d\n" % self.servo.record_tables

    def _drl_q(self, args: list[str]) -> bytes:
        ids = self._ids(args, self._tables(), E_RECORD_TABLE_DOES_NOT_EXIST)
        if ids is None:
            return b""
        r = self.recorder
        return multiline([f"{t}={r.count if r.config[t - 1][1] != REC_NOTHING else 0}" for t in ids])

    def _drr_q(self, args: list[str]) -> bytes:
        r = self.recorder
        if not args:
            start, n = 1, r.count
            tables = [t for t in self._tables() if r.config[t - 1][1] != REC_NOTHING]
        else:
            if len(args) < 2:
                self._set_error(E_PARAM_SYNTAX)
                return b""
            start_i, n_i = _int(args[0]), _int(args[1])
            if start_i is None or n_i is None or start_i < 1 or n_i < 1:
                self._set_error(E_PARAM_OUT_OF_RANGE)
                return b""
            start, n = start_i, n_i
            picked = self._ids(args[2:], self._tables(), E_RECORD_TABLE_DOES_NOT_EXIST)
            if picked is None:
                return b""
            tables = [t for t in picked if r.config[t - 1][1] != REC_NOTHING]
        if not tables or start > r.count:
            self._set_error(E_NOT_ENOUGH_RECORDED_DATA)
            return b""
        stop = min(start - 1 + n, r.count)
        header = [
            ("VERSION", "1"),
            ("TYPE", "1"),
            ("SEPARATOR", "32"),
            ("DIM", str(len(tables))),
            ("SAMPLE_TIME", f"{r.rate * self.servo.servo_period_s:.6f}"),
            ("NDATA", str(stop - start + 1)),
        ]
        for c, t in enumerate(tables):
            source, option = r.config[t - 1]
            header.append((f"NAME{c}", f"{RECORD_OPTIONS[option]} {source}"))
        rows = r.data[[t - 1 for t in tables], start - 1 : stop].T
        return gcs_array(header, rows.tolist(), len(tables))

    def _hdr_q(self, args: list[str]) -> bytes:
        s = self.servo
        lines = ["#RecordOptions"]
        lines += [f"{k}={v}" for k, v in RECORD_OPTIONS.items()]
        lines += ["#TriggerOptions"]
        lines += [f"{k}={v}" for k, v in TRIGGER_OPTIONS.items()]
        lines += [
            "#Parameters to be set with SPA",
            f"0x{P_DATA_REC_TABLE_RATE:08X}=Data Recorder Table Rate (also RTR)",
            "#Additional information",
            f"{s.record_max_points // s.record_tables} datapoints per table",
            f"{s.record_tables} data recorder tables",
            "end of help",
        ]
        return multiline(lines)
