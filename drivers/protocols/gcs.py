"""PI's GCS 2.0 ASCII protocol as both ends see it: the controller error codes ``ERR?`` reports, the reply
framing, the grammar of numbers and axis ids, the parameter ids, record and trigger options of the wave
generator and data recorder, and the GCS array format of ``DRR?``.

Used by the GCS driver (``drivers.gcs``) to parse what a controller answers and by the virtual GCS
controller (``sim_backends.virtual.gcs``) to parse requests and frame its replies, so both accept exactly
the same numbers.

Framing: a reply is one or more lines; every line but the last ends in ``" \\n"`` (a space before the LF),
the last in ``"\\n"``. Numbers: an optional sign, digits with an optional fraction (or a bare fraction),
an optional exponent; finite, at most ``MAX_NUMBER_BYTES`` characters; no underscores, no ``nan``/``inf``
words (unlike Python's ``float``).

GCS array (the reply to ``DRR?``, PI's SM146E format as pipython's ``qDRR`` reads it): header lines
``# KEY = VALUE`` (``VERSION``, ``TYPE``, ``SEPARATOR`` = 32 for a space, ``DIM`` = number of columns,
``SAMPLE_TIME`` in s, ``NDATA`` = rows, ``NAME0``…), a ``#`` line, ``# END_HEADER``, then one row per
line with the columns separated by the separator; as in every multi-line reply, each line but the last
ends in ``" \n"``.
"""

from __future__ import annotations

import math
import re

from drivers.base import DeviceReplyError

# PI's GCS 2.0 controller error codes (the numbers ERR? reports) used by rtloop and its virtual device.
E_NO_ERROR = 0
E_PARAM_SYNTAX = 1
E_UNKNOWN_COMMAND = 2
E_COMMAND_TOO_LONG = 3
E_MOVE_WITHOUT_SERVO = 5
E_POS_OUT_OF_LIMITS = 7
E_STOP = 10
E_INVALID_AXIS = 15
E_PARAM_OUT_OF_RANGE = 17
E_UNKNOWN_PARAMETER = 54
E_PARAM_READ_ONLY = 64
E_RECORD_TABLE_DOES_NOT_EXIST = 57
E_SOURCE_DOES_NOT_EXIST = 58
E_NO_MEMORY_FOR_WAVE = 67
E_NOT_ALLOWED_WHILE_WAVE_RUNS = 73
E_NO_WAVE_TABLE_SELECTED = 75
E_NOT_ENOUGH_RECORDED_DATA = 77
E_OPENLOOP_VALUE_WHEN_SERVO_ON = 79
E_WAVE_GENERATOR_INDEX = 400
E_WAVE_TABLE_NOT_DEFINED = 401
E_WAVE_TYPE_NOT_SUPPORTED = 402
E_WAVE_LENGTH_EXCEEDS_LIMIT = 403
E_WAVE_PARAMETER_NUMBER = 404
E_WAVE_PARAMETER_OUT_OF_RANGE = 405
E_WGO_BIT_NOT_SUPPORTED = 406

GCS_ERRORS: dict[int, str] = {
    E_NO_ERROR: "no error",
    E_PARAM_SYNTAX: "parameter syntax error",
    E_UNKNOWN_COMMAND: "unknown command",
    E_COMMAND_TOO_LONG: "command too long",
    E_MOVE_WITHOUT_SERVO: "move attempted with servo off",
    E_POS_OUT_OF_LIMITS: "position out of limits",
    E_STOP: "controller was stopped by command",
    E_INVALID_AXIS: "invalid axis identifier",
    E_PARAM_OUT_OF_RANGE: "parameter out of range",
    E_UNKNOWN_PARAMETER: "unknown parameter",
    E_PARAM_READ_ONLY: "parameter is read-only",
    E_RECORD_TABLE_DOES_NOT_EXIST: "data record table does not exist",
    E_SOURCE_DOES_NOT_EXIST: "source does not exist",
    E_NO_MEMORY_FOR_WAVE: "not enough memory available for requested wave curve",
    E_NOT_ALLOWED_WHILE_WAVE_RUNS: "motion commands are not allowed when the wave generator is active",
    E_NO_WAVE_TABLE_SELECTED: "generator started (WGO) without having selected a wave table (WSL)",
    E_NOT_ENOUGH_RECORDED_DATA: "data record table does not hold enough recorded data",
    E_OPENLOOP_VALUE_WHEN_SERVO_ON: "open-loop value set while servo is on",
    E_WAVE_GENERATOR_INDEX: "wave generator index error",
    E_WAVE_TABLE_NOT_DEFINED: "wave table not defined",
    E_WAVE_TYPE_NOT_SUPPORTED: "wave type not supported",
    E_WAVE_LENGTH_EXCEEDS_LIMIT: "wave length exceeds limit",
    E_WAVE_PARAMETER_NUMBER: "wave parameter number error",
    E_WAVE_PARAMETER_OUT_OF_RANGE: "wave parameter out of range",
    E_WGO_BIT_NOT_SUPPORTED: "WGO command bit not supported",
}

# parameter ids (SPA?/SPA) both ends use
P_SERVO_UPDATE_TIME = 0x0E000200  # servo cycle (s)
P_MAX_WAVE_POINTS = 0x13000004  # points one wave table can hold
P_DATA_REC_TABLE_RATE = 0x16000000  # data recorder rate in servo cycles (RTR)
P_DATA_REC_MAX_POINTS = 0x16000200  # points of all data recorder tables together
P_DATA_REC_CHAN_NUMBER = 0x16000300  # number of data recorder tables (TNR?)

# data recorder record options (DRC) and trigger sources (DRT)
REC_NOTHING = 0
REC_TARGET_POSITION = 1  # target of the axis (µm): MOV target, or the wave generator's output in closed loop
REC_REAL_POSITION = 2  # sensor position of the axis (µm), as POS? reports it
REC_POSITION_ERROR = 3  # target − position (µm)
REC_PIEZO_VOLTAGE = 7  # output voltage of a piezo channel (V), as VOL? reports it
REC_OPENLOOP_CONTROL = 14  # open-loop control value of the axis (V): SVA or the wave generator's output
REC_ANALOG_INPUT = 81  # voltage at an analog input (V), as TAV? reports it (pipython's ANALOG_INPUT_81)
TRIG_DEFAULT = 0  # recording starts with the wave generator (WGO)
TRIG_POSITION_CHANGING_COMMAND = 1  # ... or with any command that changes the output (SVA, MOV)
TRIG_NEXT_COMMAND = 2  # ... or with the next command, then back to the default

# wave generator start mode bits (WGO) and table-rate interpolation (WTR)
WGO_START_IMMEDIATELY = 0x1
INTERP_NONE = 0
INTERP_LINEAR = 1

LF = 0x0A
SPACE = 0x20

# unambiguous (each digit can belong to one place only), so a long run of digits cannot make it backtrack
NUMBER = re.compile(rb"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
MAX_NUMBER_BYTES = 40  # a GCS number is a few dozen characters at most
INTEGER = re.compile(rb"[+-]?\d{1,10}")
AXIS_ID = re.compile(r"[A-Za-z0-9_]{1,16}")


def show(data: bytes, limit: int = 60) -> str:
    """``data`` for an error message: its repr, cut after ``limit`` bytes."""
    text = repr(bytes(data[:limit]))
    return text + ("…" if len(data) > limit else "")


def is_number(text: bytes) -> bool:
    """Whether ``text`` (no spaces around it) is a number in GCS's grammar (finite or not)."""
    return len(text) <= MAX_NUMBER_BYTES and NUMBER.fullmatch(text) is not None


def parse_number(text: bytes) -> float | None:
    """The finite number ``text`` spells in GCS's grammar (no spaces around it), or None."""
    if not is_number(text):
        return None
    value = float(text)
    return value if math.isfinite(value) else None


def parse_value(reply: bytes, ident: bytes) -> float:
    """The number of a one-line reply ``<ident>=<number>`` (spaces and a CR around it allowed).

    Raises :class:`DeviceReplyError` for anything else: another id, no ``=``, more than one line, a
    malformed or non-finite number."""
    eq = reply.find(b"=")
    if eq < 0:
        raise DeviceReplyError(f"expected '{ident.decode()}=<number>', got {show(reply)}")
    if reply.find(b"\n") >= 0:
        raise DeviceReplyError(f"expected a one-line reply, got {show(reply)}")
    if reply[:eq].strip() != ident:
        raise DeviceReplyError(f"expected an answer for '{ident.decode()}', got {show(reply)}")
    text = reply[eq + 1 :].strip()
    if not is_number(text):
        raise DeviceReplyError(f"expected a number after '{ident.decode()}=', got {show(reply)}")
    value = float(text)
    if not math.isfinite(value):
        raise DeviceReplyError(f"number out of range in {show(reply)}")
    return value


def parse_error_code(reply: bytes) -> int:
    """The integer of an ``ERR?`` reply; :class:`DeviceReplyError` for anything else."""
    text = reply.strip()
    if INTEGER.fullmatch(text) is None:
        raise DeviceReplyError(f"expected an error number in reply to ERR?, got {show(reply)}")
    return int(text)


def multiline(lines: list[str] | tuple[str, ...]) -> bytes:
    """A reply framed for the wire: ``" \\n"`` after every line but the last, ``"\\n"`` after the last."""
    return (" \n".join(lines) + "\n").encode("ascii")


def reply_lines(reply: bytes) -> list[str]:
    """The lines of a (multi-line) reply, continuation spaces removed."""
    return [ln.rstrip(" \r") for ln in reply.decode("ascii", errors="replace").split("\n")]


def parse_int(reply: bytes, what: str) -> int:
    """The integer of a reply that is one bare integer (``TNR?``, ``RTR?``, ``#9``)."""
    text = reply.strip()
    if INTEGER.fullmatch(text) is None:
        raise DeviceReplyError(f"expected an integer in reply to {what}, got {show(reply)}")
    return int(text)


def parse_param(reply: bytes, item: bytes, param: int) -> float:
    """The value of a one-line ``SPA?`` reply ``<item> <param>=<number>`` for ``param`` (the id in any
    case, decimal or 0x-hex)."""
    eq = reply.find(b"=")
    if eq < 0 or reply.find(b"\n") >= 0:
        raise DeviceReplyError(f"expected '<item> <param>=<value>', got {show(reply)}")
    ids = reply[:eq].split()
    try:
        ok = len(ids) == 2 and ids[0] == item and int(ids[1], 0) == param
    except ValueError:
        ok = False
    if not ok:
        raise DeviceReplyError(f"expected an answer for '{item.decode()} 0x{param:08X}', got {show(reply)}")
    text = reply[eq + 1 :].strip()
    value = parse_number(text)
    if value is None:
        raise DeviceReplyError(f"expected a number in {show(reply)}")
    return value


def gcs_array(header: list[tuple[str, str]], rows: list[list[float]] | None, columns: int) -> bytes:
    """A GCS array reply: ``# KEY = VALUE`` header lines, ``# END_HEADER``, then ``rows`` (each
    ``columns`` numbers, ``%.6f``, space-separated), framed as a multi-line reply."""
    lines = ["#"] + [f"# {k} = {v}" for k, v in header] + ["#", "# END_HEADER"]
    for row in rows or ():
        lines.append(" ".join(f"{v:.6f}" for v in row[:columns]))
    return multiline(lines)


def parse_gcs_array(reply: bytes) -> tuple[dict[str, str], list[list[float]]]:
    """The header (``KEY`` → text) and the rows of a GCS array reply; :class:`DeviceReplyError` for a
    reply without ``# END_HEADER``, rows of unequal width or numbers outside GCS's grammar."""
    header: dict[str, str] = {}
    rows: list[list[float]] = []
    in_header = True
    width = -1
    for raw in reply.split(b"\n"):
        line = raw.strip(b" \r")
        if in_header:
            if not line.startswith(b"#"):
                raise DeviceReplyError(f"expected a '#' header line of a GCS array, got {show(raw)}")
            body = line[1:].strip()
            if body.upper() == b"END_HEADER":
                in_header = False
                continue
            key, sep, value = body.partition(b"=")
            if sep:
                header[key.strip().decode("ascii", errors="replace").upper()] = value.strip().decode(
                    "ascii", errors="replace"
                )
            continue
        if not line:
            continue
        values = []
        for text in line.split():
            v = parse_number(text)
            if v is None:
                raise DeviceReplyError(f"expected numbers in a GCS array row, got {show(raw)}")
            values.append(v)
        if width < 0:
            width = len(values)
        elif len(values) != width:
            raise DeviceReplyError(f"GCS array rows of {width} and {len(values)} columns")
        rows.append(values)
    if in_header:
        raise DeviceReplyError("GCS array without '# END_HEADER'")
    return header, rows
