"""``rtloop bench SUBJECT``: the speed, jitter and accuracy figures of the closing notes."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from rtloop.cli.common import EXECUTOR_HELP, add_json, add_set, emit
from rtloop.errors import EXIT_OK, BadInputError

SUBJECTS: dict[str, str] = {
    "hysteresis": "rtloop.bench.hysteresis",
    "loop": "rtloop.bench.loop",
    "plant": "rtloop.bench.plant",
    "paper": "rtloop.bench.paper",
    "drivers": "rtloop.bench.drivers",
}


def add(sub: Any) -> None:
    p = sub.add_parser("bench", help="measure speed and jitter (figures for the closing notes)")
    p.add_argument("subject", choices=sorted(SUBJECTS), help="what to measure")
    p.add_argument("--quick", action="store_true", help="a short run (smaller sizes), for a smoke test")
    p.add_argument(
        "--executor",
        default=None,
        metavar="local[:N]|dask://HOST:PORT",
        help="paper: where its cases run; " + EXECUTOR_HELP.split(": ", 1)[1],
    )
    p.add_argument(
        "--case",
        choices=["control"],
        help="loop only: the control endpoint's cost (off / idle / a client streaming at 1 kHz and setting)",
    )
    p.add_argument(
        "--rounds", type=int, default=3, metavar="N", help="loop --case control: rounds (default 3)"
    )
    p.add_argument(
        "--rig",
        default=None,
        metavar="RIG.toml",
        help="paper: the rig to score (any rig with a [plant] and a model; default the embedded default rig)",
    )
    add_set(p)
    add_json(p)
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> int:
    mod = importlib.import_module(SUBJECTS[args.subject])
    if args.rig is not None and args.subject != "paper":
        raise BadInputError("--rig", args.rig, "only the paper bench takes a rig")
    if args.overrides and args.subject != "paper":
        raise BadInputError("--set", args.overrides[0], "only the paper bench takes rig overrides")
    sets = tuple(args.overrides)
    if args.executor is not None:
        from rtloop.app.executors import parse_executor

        spec = parse_executor(args.executor)
        if args.subject != "paper":
            raise BadInputError(
                "--executor", args.executor, "only bench paper fans out (the others time this machine)"
            )
        result = mod.run(quick=args.quick, executor=spec, rig=args.rig, overrides=sets)
    elif args.case is not None:
        if args.subject != "loop":
            raise BadInputError("--case", args.case, "only `rtloop bench loop` has cases")
        if args.rounds < 1:
            raise BadInputError("--rounds", str(args.rounds), "expected at least 1")
        result = mod.run(quick=args.quick, case=args.case, rounds=args.rounds)
    elif args.subject == "paper":
        result = mod.run(quick=args.quick, rig=args.rig, overrides=sets)
    else:
        result = mod.run(quick=args.quick)
    emit(args, result, mod.format_text(result))
    return EXIT_OK
