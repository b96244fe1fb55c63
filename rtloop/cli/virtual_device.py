"""``rtloop virtual-device {daq,gcs,can} --rig RIG.toml``: the rig's plant behind a transport."""

from __future__ import annotations

import argparse
from typing import Any

from rtloop.cli.common import add_json, add_set, emit, seconds
from rtloop.errors import BadInputError


def add(sub: Any) -> None:
    p = sub.add_parser(
        "virtual-device",
        help="serve a virtual device (the rig's plant behind a DAQ card, GCS controller or CAN node)",
        description="Serve one virtual device until SIGINT/SIGTERM (or --duration). As soon as it is ready "
        "it prints where it listens (with --json as one JSON line). gcs: TCP (default 127.0.0.1:50000) or a "
        "pseudo-terminal; can: the rig's driver.interface/channel; daq: the card emulator is in-process with "
        "the pci1716 driver, so this runs the driver against it in a self-check loop at the rig's period.",
    )
    p.add_argument("device", choices=["daq", "gcs", "can"], help="which device")
    p.add_argument("--rig", required=True, help="rig file (TOML): its [plant], and [driver] for can/daq")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--tcp", metavar="HOST:PORT", help="gcs: listen here (port 0: any free port)")
    where.add_argument("--pty", action="store_true", help="gcs: serve a pseudo-terminal instead of TCP")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (exit 0)")
    p.add_argument(
        "--mute-at-s",
        type=float,
        metavar="S",
        help="gcs: stop answering S seconds after the first request (fault injection)",
    )
    p.add_argument(
        "--mute-from",
        choices=["request", "wgo"],
        default="request",
        help="gcs: count --mute-at-s from the first request (default) or from the wave generator's start",
    )
    add_set(p)
    add_json(p)
    p.set_defaults(handler=handle)


def tcp_endpoint(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6, ``:PORT`` for 127.0.0.1; port 0: any free port)."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        raise BadInputError("--tcp", text, "expected HOST:PORT")
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise BadInputError("--tcp", text, "expected HOST:PORT with an integer port") from None
    if not 0 <= port <= 65535:
        raise BadInputError("--tcp", text, "expected a port in 0..65535")
    return host, port


def handle(args: argparse.Namespace) -> int:
    from rtloop.app.devices import serve
    from rtloop.config import load_rig

    duration = seconds("--duration", args.duration)
    mute = seconds("--mute-at-s", args.mute_at_s)
    tcp = tcp_endpoint(args.tcp) if args.tcp else None
    rig = load_rig(args.rig, args.overrides)

    def ready(info: dict[str, Any], text: str) -> None:
        emit(args, info, text)

    return serve(
        args.device,
        rig,
        ready,
        tcp=tcp,
        pty=args.pty,
        duration_s=duration,
        mute_at_s=mute,
        mute_from=args.mute_from,
    )
