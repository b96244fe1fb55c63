"""What every command shares: the parser with DESIGN's exit status for bad arguments, ``--json`` output
(results and errors), ``--set`` and ``--duration`` options, and option parsers that fail in one line."""

from __future__ import annotations

import argparse
import atexit
import contextlib
import json
import math
import os
import signal
import sys
from typing import Any, NoReturn

from rtloop.errors import EXIT_BAD_INPUT, BadInputError
from rtloop.jsonable import jsonable

ARGV: list[str] | None = None
PROCESS_ENTRY = False
"""True when :func:`rtloop.cli.main` runs as the process itself (the console script, ``python -m rtloop``:
no argv given), not inside another program (tests call it with an argv); a command may then leave with
``os._exit`` once its output is out (``rtloop run`` does)."""
"""The arguments of the command being run (set by :func:`rtloop.cli.main`)."""


def keep_exit_status(status: int) -> None:
    """From here the process only exits, with ``status``. A SIGINT now (a Ctrl-C as a command ends) ends it
    at once with that status. Python gives SIGINT back its default action early in its exit, before it
    unloads its modules, and a SIGINT then killed the process: the status a script reads (3 for a fault,
    say) became death by SIGINT, with nothing printed. From the exit handlers on, SIGINT is ignored."""

    def leave(signum: int, frame: object) -> None:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(status)

    signal.signal(signal.SIGINT, leave)
    # registered last, so run first of the exit handlers: after the threads are joined
    atexit.register(signal.signal, signal.SIGINT, signal.SIG_IGN)


def wants_json() -> bool:
    """Whether ``--json`` was asked for (read from the raw arguments: also before parsing succeeded)."""
    return "--json" in (ARGV if ARGV is not None else sys.argv[1:])


def emit_error(kind: str, where: str | None, message: str, as_json: bool) -> None:
    """One line on stderr; with ``--json`` also ``{"error": {kind, where, message}}`` on stdout, so a
    script always gets an object to parse."""
    line = f"{where}: {message}" if where else message
    sys.stderr.write(f"rtloop: {line}\n")
    sys.stderr.flush()
    if as_json:
        sys.stdout.write(json.dumps({"error": {"kind": kind, "where": where, "message": message}}) + "\n")
        sys.stdout.flush()


def emit_bad_input(exc: BadInputError, as_json: bool) -> None:
    """A :class:`BadInputError` as :func:`emit_error` prints it (``where``: the file and the field)."""
    where = exc.source + (f": {exc.where}" if exc.where else "")
    emit_error("bad_input", where, exc.expected, as_json)


class Parser(argparse.ArgumentParser):
    """argparse with DESIGN's contract for bad arguments: one line on stderr (and the JSON error object
    with ``--json``), exit status 2."""

    def error(self, message: str) -> NoReturn:
        emit_error("bad_input", self.prog, message, wants_json())
        sys.exit(EXIT_BAD_INPUT)


def emit(args: argparse.Namespace, obj: dict[str, Any], text: str) -> None:
    """Print ``obj`` as one JSON object with ``--json``, else ``text`` for people."""
    if getattr(args, "json", False):
        sys.stdout.write(json.dumps(jsonable(obj), allow_nan=False) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a rig-file key (repeatable); VALUE is a TOML literal",
    )


def seconds(option: str, value: float | None, allow_none: bool = True) -> float | None:
    """``value`` of ``option`` checked as a number of seconds > 0 (None passes when ``allow_none``)."""
    if value is None and allow_none:
        return None
    if value is None or not (value > 0 and math.isfinite(value)):
        raise BadInputError(option, str(value), "expected a number of seconds > 0")
    return float(value)


def floats(option: str, text: str | None) -> list[float] | None:
    """A comma-separated list of numbers given to ``option``; None when not given."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise BadInputError(option, text, "expected comma-separated numbers, e.g. 1,5,20") from None


def window(text: str | None) -> tuple[float, float] | None:
    """``--window T0:T1`` (s) → (t0, t1); either side may be empty (``:5``, ``3:``)."""
    if text is None:
        return None
    t0s, sep, t1s = text.partition(":")
    try:
        if not sep:
            raise ValueError
        t0 = float(t0s) if t0s.strip() else -math.inf
        t1 = float(t1s) if t1s.strip() else math.inf
    except ValueError:
        raise BadInputError("--window", text, "expected T0:T1 in seconds, e.g. 4:7") from None
    if not t1 > t0:
        raise BadInputError("--window", text, "expected T1 > T0")
    return (t0, t1)


def progress_bar(args: argparse.Namespace, total: int, desc: str, unit: str, delay_s: float = 0.0) -> Any:
    """A tqdm bar on stderr, shown only to a person at a terminal (never with ``--json``), and only once
    the work has taken ``delay_s``."""
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        delay=delay_s,
        disable=getattr(args, "json", False) or not sys.stderr.isatty(),
        file=sys.stderr,
    )


def add_columns(p: argparse.ArgumentParser) -> None:
    """``--columns`` and ``--scale``: read files in other column names and units."""
    p.add_argument(
        "--columns",
        metavar="t=NAME,u=NAME,x=NAME[,f=NAME]",
        help="the file's column for each role, when not rtloop's t_s, u_v, x_um, f_n",
    )
    p.add_argument(
        "--scale",
        metavar="ROLE=FACTOR[,...]",
        help="multiply a column to reach s, V, µm, N (e.g. x=1e6 for metres); overrides a declared unit",
    )


def column_spec(args: argparse.Namespace) -> Any:
    """The :class:`rtloop.telemetry.columns.ColumnSpec` of ``--columns`` and ``--scale``."""
    from rtloop.telemetry.columns import ColumnSpec

    return ColumnSpec.parse(getattr(args, "columns", None), getattr(args, "scale", None))


EXECUTOR_HELP = (
    "where the work runs: local[:N] (processes on this machine, default), dask://HOST:PORT (a running "
    "Dask scheduler) or dask-local:N (a Dask LocalCluster); the answers are the same on each"
)


def add_executor(p: argparse.ArgumentParser, workers_default: int | None = None) -> None:
    """``--executor`` (and ``--workers N``, kept as the short form of ``--executor local:N``)."""
    p.add_argument("--executor", default=None, metavar="local[:N]|dask://HOST:PORT", help=EXECUTOR_HELP)
    default = f"{workers_default}" if workers_default else "one per core"
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"local worker processes (the same as --executor local:N; default {default})",
    )


def executor_spec(args: argparse.Namespace, workers_default: int | None = None) -> Any:
    """The :class:`rtloop.app.executors.ExecutorSpec` of ``--executor`` / ``--workers`` (bad input names
    the option)."""
    from rtloop.app.executors import ExecutorSpec, parse_executor

    workers = getattr(args, "workers", None)
    if workers is not None and workers < 0:
        raise BadInputError("--workers", str(workers), "expected 0 (the default) or more")
    spec = parse_executor(getattr(args, "executor", None))
    if args.executor is None:
        return ExecutorSpec("local", workers or workers_default)
    if workers and spec.kind != "local":
        raise BadInputError("--workers", str(workers), "applies to --executor local only: use local:N")
    if workers and spec.workers is None:
        return ExecutorSpec("local", workers)
    return spec
