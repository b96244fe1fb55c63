"""The ``rtloop`` command line: the one place that wires concrete pieces together.

Each command prints for people by default and one JSON object with ``--json``. Exit status: 0 success,
2 bad input (config, data, arguments), 3 a safety fault or driver failure during a run, 130 interrupted.
A bad input prints one line naming the file, the field or line, and what was expected; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from rtloop import __version__
from rtloop.errors import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, BadInputError, RtloopError

Handler = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse with DESIGN's contract for bad arguments: one line on stderr, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message}\n")


def _jsonable(obj: Any) -> Any:
    """``obj`` with non-finite floats as null (JSON has no nan/inf) and numpy scalars as Python ones."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "shape", None) == ():
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def emit(args: argparse.Namespace, obj: dict[str, Any], text: str) -> None:
    """Print ``obj`` as one JSON object with ``--json``, else ``text`` for people."""
    if getattr(args, "json", False):
        sys.stdout.write(json.dumps(_jsonable(obj), allow_nan=False) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def _add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a rig-file key (repeatable); VALUE is a TOML literal",
    )


# =========================================================================================== config
def _cmd_config_check(args: argparse.Namespace) -> int:
    from rtloop.config import load_rig

    rig = load_rig(args.rig, args.overrides)
    cfg = rig.config
    summary = {
        "ok": True,
        "rig": str(args.rig),
        "name": cfg.name,
        "driver": cfg.driver.kind,
        "controller": cfg.controller.kind,
        "period_s": cfg.loop.period_s,
        "duration_s": cfg.loop.duration_s,
        "u_min_v": cfg.safety.u_min_v,
        "u_max_v": cfg.safety.u_max_v,
    }
    text = (
        f"{args.rig}: ok — driver {cfg.driver.kind}, controller {cfg.controller.kind}, "
        f"period {cfg.loop.period_s:g} s, voltage [{cfg.safety.u_min_v:g}, {cfg.safety.u_max_v:g}] V"
    )
    emit(args, summary, text)
    return EXIT_OK


def _cmd_config_schema(args: argparse.Namespace) -> int:
    from rtloop.config import rig_schema

    sys.stdout.write(json.dumps(rig_schema(), indent=None if args.json else 2) + "\n")
    return EXIT_OK


def _add_config(sub: Any) -> None:
    p = sub.add_parser("config", help="check a rig file or print the rig-file schema")
    csub = p.add_subparsers(dest="config_command", required=True, parser_class=_Parser)
    c = csub.add_parser("check", help="validate a rig file")
    c.add_argument("rig", help="rig file (TOML)")
    _add_set(c)
    _add_json(c)
    c.set_defaults(handler=_cmd_config_check)
    s = csub.add_parser("schema", help="print the JSON schema of a rig file")
    _add_json(s)
    s.set_defaults(handler=_cmd_config_schema)


# =========================================================================================== main
COMMANDS: list[Callable[[Any], None]] = [_add_config]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    parser = _Parser(prog="rtloop", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"rtloop {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; return its exit status."""
    parser = build_parser()
    args = parser.parse_args(list(argv) if argv is not None else None)
    handler: Handler = args.handler
    try:
        return handler(args)
    except BadInputError as exc:
        sys.stderr.write(f"rtloop: {exc}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("rtloop: interrupted\n")
        return EXIT_INTERRUPTED
    except RtloopError as exc:
        sys.stderr.write(f"rtloop: {exc}\n")
        return exc.exit_code
