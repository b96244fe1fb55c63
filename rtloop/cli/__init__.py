"""The ``rtloop`` command line: one module per command, each a parser and a call into ``rtloop.app``.

Each command prints for people by default and one JSON object with ``--json``. Exit status: 0 success,
2 bad input (config, data, arguments), 3 a safety fault or driver failure during a run, 130 interrupted.
A bad input prints one line naming the file, the field or line, and what was expected (with ``--json``
also ``{"error": {"kind", "where", "message"}}`` on stdout); never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from rtloop import __version__
from rtloop.cli import (
    bench,
    commission,
    common,
    config,
    ctl,
    dashboard,
    diagnose,
    excite,
    export,
    identify,
    probe,
    run,
    simulate,
    tune,
    virtual_device,
    watch,
)
from rtloop.cli.common import Parser, emit_bad_input, emit_error
from rtloop.errors import EXIT_INTERRUPTED, BadInputError, RtloopError

Handler = Callable[[argparse.Namespace], int]

COMMANDS = (
    run,
    ctl,
    watch,
    dashboard,
    config,
    probe,
    excite,
    identify,
    simulate,
    tune,
    commission,
    bench,
    export,
    virtual_device,
    diagnose,
)
"""The command modules, in the order ``rtloop --help`` lists them; each has ``add(subparsers)``."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    parser = Parser(prog="rtloop", description="rtloop: real-time hardware-in-the-loop for piezo actuators")
    parser.add_argument("--version", action="version", version=f"rtloop {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in COMMANDS:
        command.add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; return its exit status."""
    common.PROCESS_ENTRY = argv is None
    argv = list(argv) if argv is not None else sys.argv[1:]
    common.ARGV = argv
    args = build_parser().parse_args(argv)
    handler: Handler = args.handler
    as_json = bool(getattr(args, "json", False) or getattr(args, "json_first", False))
    try:
        status = handler(args)
    except BadInputError as exc:
        emit_bad_input(exc, as_json)
        status = exc.exit_code
    except KeyboardInterrupt:
        emit_error("interrupted", None, "interrupted", as_json)
        status = EXIT_INTERRUPTED
    except RtloopError as exc:
        emit_error("fault" if exc.exit_code == 3 else "error", None, str(exc), as_json)
        status = exc.exit_code
    if common.PROCESS_ENTRY:
        common.keep_exit_status(status)
    return status
