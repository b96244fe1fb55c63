"""``rtloop virtual-device``: the rig's simulated plant behind a transport, until SIGINT/SIGTERM.

``gcs``: a PI GCS 2.0 controller on TCP or a pseudo-terminal; ``can``: a CAN node on the rig's bus;
``daq``: the PCI-1716 card emulator, which lives in-process with its driver, so the device runs the driver
against it in the runtime's own fixed-rate loop (the daemon, open loop: a 1 Hz sine over 10–90 % of the
output range) as a self-check. Each calls ``ready(info, text)`` once it serves, then blocks; the exit
status is 0 at the end of ``duration_s``, 130 on a signal, 3 when the device fails. ``mute_at_s`` (gcs
only): the controller stops answering that long after its first request, or with ``mute_from="wgo"``
after its wave generator first starts (fault injection).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from typing import Any

from rtloop.config import Rig
from rtloop.errors import EXIT_INTERRUPTED, EXIT_OK, BadInputError

Ready = Callable[[dict[str, Any], str], None]
DEVICES = ("daq", "gcs", "can")


class StopSignals:
    """SIGINT/SIGTERM set an event instead of raising, so a device closes its endpoints in order."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        import signal

        def handler(signum: int, frame: Any) -> None:
            self.signal = signum
            self.event.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)

    def wait(self, duration_s: float | None) -> int:
        """Block until a signal or ``duration_s``; the exit status that ends the command."""
        self.event.wait(duration_s)
        return EXIT_INTERRUPTED if self.signal is not None else EXIT_OK


def _rig_plant(rig: Rig) -> Any:
    from sim_backends.virtual.plant_link import make_plant

    return make_plant(rig.config.plant, rig.base_dir)


def _check_kind(rig: Rig, device: str, kind: str) -> None:
    if rig.config.driver.kind != kind:
        raise BadInputError(
            str(rig.path),
            "driver.kind",
            f"expected {kind!r} for a {device} virtual device, got {rig.config.driver.kind!r}",
        )


def serve(
    device: str,
    rig: Rig,
    ready: Ready,
    *,
    tcp: tuple[str, int] | None = None,
    pty: bool = False,
    duration_s: float | None = None,
    mute_at_s: float | None = None,
    mute_from: str = "request",
) -> int:
    """Serve ``device`` (one of :data:`DEVICES`) for ``rig`` until a signal or ``duration_s``."""
    if mute_at_s is not None and device != "gcs":
        raise BadInputError("--mute-at-s", None, "only the gcs virtual device can be muted")
    if device == "daq":
        _check_kind(rig, device, "pci1716")
        if tcp or pty:
            raise BadInputError("--tcp/--pty", None, "the DAQ card emulator is in-process with its driver")
        return serve_daq(rig, ready, duration_s)
    with StopSignals() as stop:
        if device == "gcs":
            return _serve_gcs(rig, ready, stop, tcp, pty, duration_s, mute_at_s, mute_from)
        _check_kind(rig, device, "can")
        if tcp or pty:
            raise BadInputError("--tcp/--pty", None, "a CAN node serves the rig's bus (driver.interface)")
        return _serve_can(rig, ready, stop, duration_s)


def _serve_gcs(
    rig: Rig,
    ready: Ready,
    stop: StopSignals,
    tcp: tuple[str, int] | None,
    pty: bool,
    duration_s: float | None,
    mute_at_s: float | None = None,
    mute_from: str = "request",
) -> int:
    from drivers.gcs import GcsSettings
    from sim_backends.virtual.gcs import DEFAULT_PORT, GcsController, GcsServer, LoadCellInput

    s = rig.driver_settings  # a gcs rig names the axis, channel and load-cell input its driver will use
    ids = (s.axis, str(s.channel)) if isinstance(s, GcsSettings) else ("1", "1")
    load_cell = None
    if isinstance(s, GcsSettings) and s.ai_f_channel is not None:
        load_cell = LoadCellInput(str(s.ai_f_channel), s.f_n_per_v, s.f_offset_n)
    endpoint = tcp or ("127.0.0.1", DEFAULT_PORT)
    plant = _rig_plant(rig)
    plant.step(0.0, 0.0)  # compiles (or loads) the plant's kernels now, not during the first request
    controller = GcsController(
        plant, axis=ids[0], channel=ids[1], mute_at_s=mute_at_s, load_cell=load_cell, mute_from=mute_from
    )
    server = GcsServer(controller)
    info: dict[str, Any] = {"device": "gcs", "rig": str(rig.path)}
    if pty:
        path = server.open_pty()
        info.update(transport="pty", pty=path, url=path)
        text = f"gcs virtual device on pseudo-terminal {path} (driver.url = {path!r})"
    else:
        try:
            host, port = server.listen_tcp(*endpoint)
        except OSError as exc:
            where = f"{endpoint[0]}:{endpoint[1]}"
            raise BadInputError("--tcp", where, f"cannot listen there ({exc.strerror})") from None
        url = f"socket://{host}:{port}"
        info.update(transport="tcp", host=host, port=port, url=url)
        text = f"gcs virtual device listening on {host}:{port} (driver.url = {url!r})"
    server.start()
    ready(info, text)
    try:
        return stop.wait(duration_s)
    finally:
        server.stop()


def _serve_can(rig: Rig, ready: Ready, stop: StopSignals, duration_s: float | None) -> int:
    from drivers.base import DriverError
    from drivers.can_controller import CanSettings, open_bus
    from drivers.protocols.can import DbcError
    from sim_backends.virtual.can_node import CanNode

    s = rig.driver_settings
    assert isinstance(s, CanSettings)
    try:
        bus = open_bus(s)
    except DriverError as exc:
        raise BadInputError(str(rig.path), "driver.interface", str(exc)) from None
    try:
        try:
            node = CanNode(bus, rig.resolve(s.dbc), _rig_plant(rig), id_offset=s.id_offset)
        except DbcError as exc:
            raise BadInputError(str(rig.path), "driver.dbc", str(exc)) from None
        node.start()
        info = {
            "device": "can",
            "rig": str(rig.path),
            "interface": s.interface,
            "channel": s.resolved_channel(),
            "dbc": str(rig.resolve(s.dbc)),
            "ids": node.ids,
        }
        ready(info, f"can virtual node on {s.interface}:{s.resolved_channel()} ({rig.resolve(s.dbc)})")
        try:
            return stop.wait(duration_s)
        finally:
            node.stop()
    finally:
        bus.shutdown()


def serve_daq(rig: Rig, ready: Ready, duration_s: float | None) -> int:
    """The card emulator behind the pci1716 driver, run by the daemon's fixed-rate loop in open loop (a
    1 Hz sine over 10–90 % of the output range) until a signal or ``duration_s``; a summary on stderr."""
    from drivers.pci1716 import Pci1716Driver
    from rtloop.app.wiring import build_clock, build_driver
    from rtloop.control.openloop import VoltageFeedthrough
    from rtloop.runtime.daemon import Daemon
    from rtloop.signals import Sine

    rig.driver_settings = rig.driver_settings.model_copy(update={"backend": "emulated"})
    rig.config.loop.duration_s = duration_s
    clock = build_clock(rig)
    driver = build_driver(rig, clock)
    lim = driver.limits
    excitation = Sine(0.4 * (lim.u_max_v - lim.u_min_v), 1.0, 0.5 * (lim.u_min_v + lim.u_max_v))

    def on_open(d: Any) -> None:
        card = d.describe() if isinstance(d, Pci1716Driver) else {}
        info = {"device": "daq", "rig": str(rig.path), "transport": "in-process", "card": card}
        ready(
            info,
            f"daq card emulator ({card.get('board', '?')}) behind the pci1716 driver; self-check loop at "
            f"{1.0 / rig.config.loop.period_s:g} Hz until interrupted",
        )

    daemon = Daemon(
        rig, driver, VoltageFeedthrough(), clock, stream=None, reference=excitation, on_open=on_open
    )
    summary, code = daemon.run()
    faults = "; ".join(f"{f['kind']}: {f['detail']}" for f in summary["faults"])
    sys.stderr.write(
        f"daq self-check: {summary['ticks']} ticks, {summary['outcome']}, latency p99 "
        f"{summary['latency_us']['p99']:.1f} µs" + (f", {faults}" if faults else "") + "\n"
    )
    return code
