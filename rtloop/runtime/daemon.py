"""``rtloop run``: one run of a rig, from arming the supervisor to the summary.

Order of a run: the recording is created (a bad path is bad input, before any hardware is touched);
the status thread starts; the clock starts; the driver opens and goes to its safe state; the controller
is reset; the supervisor arms; the real-time settings are applied to this (the loop's) thread; the loop
runs; then, whatever happened, the settings are undone, the driver is put in its safe state and closed,
the ring is drained into the recording and the summary frame is appended.

The loop is the compiled tick (:mod:`rtloop.runtime.compiled`, in its own thread on the real-time clock)
when the driver, controller and reference have compiled forms and ``loop.tick`` is not ``"python"``,
else the Python :class:`~rtloop.runtime.loop.FixedRateLoop`; the summary's ``tick`` says which. A stop
requested before the loop arms (``rtloop run`` honours one while the kernels compile) ends the run with
nothing armed.

SIGINT and SIGTERM ramp the output down over ``safety.ramp_s`` and end the run (exit 130); a second
signal skips the ramp and puts the driver in its safe state at once. A fault ends the run the same way
(exit 3). The live status is one line a second on stderr (the log of supervisor transitions too) and,
when ``loop.status_file`` is set, a JSON file of the same figures rewritten atomically with mode 0600.

With a control endpoint (``control``: see :mod:`rtloop.runtime.control_server`), the socket is bound
before the hardware is touched (a socket in use is bad input), served by its own thread, and the loop
runs the rig's reference and controllers through the control plane (:mod:`rtloop.runtime.control`):
``stop`` ends the run normally (exit 0), ``wait_start`` opens the driver and ticks with the supervisor
idle (output at ``safe_v``) until a ``start`` arrives. Every change and mark is an event, in the summary
(``events``) and in the recording. Without one (the default for tune, bench and the virtual devices),
no listener is opened.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from drivers.base import Driver, DriverError
from rtloop import __version__
from rtloop.config import Rig
from rtloop.errors import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK
from rtloop.jsonable import jsonable
from rtloop.runtime.clock import Clock
from rtloop.runtime.daemon_control import ControlParts
from rtloop.runtime.jitter import JitterMonitor
from rtloop.runtime.loop import FixedRateLoop, LoopResult, StopRequest
from rtloop.runtime.rt import RealtimeSettings, switch_interval_for
from rtloop.runtime.safety import Fault, Supervisor, Transition
from rtloop.runtime.stop_signals import stop_on_signals
from rtloop.runtime.summary import reference_model_warnings
from rtloop.signals import Waveform
from rtloop.telemetry.recorder import Recorder

if TYPE_CHECKING:  # importing rtloop.control loads its numba kernels: only for the types here
    from rtloop.control.base import Controller
    from rtloop.runtime.control import ControlPlane
    from rtloop.runtime.control_server import ControlServer
    from rtloop.runtime.endpoint import Endpoint


def _plain(obj: Any) -> Any:
    """``obj`` as plain types for msgpack (TOML dates become strings; nan stays nan), for the recording's
    header and summary frames."""
    return json.loads(json.dumps(obj, default=str))


def write_status_file(path: Path, status: dict[str, Any]) -> None:
    """Replace ``path`` atomically with ``status`` as JSON, readable by the owner only (0600)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    text = json.dumps(status, allow_nan=False, default=str).encode()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text + b"\n")
    finally:
        os.close(fd)
    os.replace(tmp, path)


class StatusReporter:
    """The live status: a thread that prints supervisor transitions as they come and one status line per
    ``interval_s`` on ``stream``, and rewrites the status file. All of it off the tick."""

    def __init__(
        self,
        snapshot: Callable[[], dict[str, Any]],
        interval_s: float,
        stream: TextIO | None,
        status_file: Path | None,
    ) -> None:
        self.snapshot = snapshot
        self.interval_s = float(interval_s)
        self.stream = stream
        self.status_file = status_file
        self.events: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.file_error: str | None = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="rtloop-status", daemon=True)

    def post(self, line: str) -> None:
        """Queue one log line (called from the loop thread on a rare event)."""
        self.events.put(line)

    def start(self) -> None:
        self.thread.start()

    def _say(self, line: str) -> None:
        if self.stream is not None:
            with contextlib.suppress(OSError, ValueError):
                self.stream.write(f"rtloop: {line}\n")
                self.stream.flush()

    def _drain(self) -> None:
        while True:
            try:
                line = self.events.get_nowait()
            except queue.Empty:
                return
            self._say(line)

    def _report(self, final: bool = False) -> None:
        snap = self.snapshot()
        if not final:
            self._say(status_line(snap))
        if self.status_file is not None:
            try:
                write_status_file(self.status_file, jsonable(snap))
            except OSError as exc:
                if self.file_error is None:
                    self.file_error = (
                        f"cannot write the status file {self.status_file} ({exc.strerror or exc})"
                    )
                    self._say(f"warning: {self.file_error}")

    def _run(self) -> None:
        next_t = time.monotonic() + self.interval_s
        while not self._stop.wait(min(0.05, self.interval_s)):
            self._drain()
            if time.monotonic() >= next_t:
                next_t += self.interval_s
                self._report()

    def stop(self) -> None:
        """Stop the thread, print what is still queued, write the final status file."""
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join()
        self._drain()
        self._report(final=True)


def status_line(s: dict[str, Any]) -> str:
    """The one-line live status for people."""

    def us(d: dict[str, float]) -> str:
        v = d.get("p99", math.nan)
        return "-" if v != v else f"{v:.1f}"

    return (
        f"t {s['t_s']:.1f} s | {s['state']} | ticks {s['ticks']} | x {s['x_um']:.3f} µm | u {s['u_v']:.2f} V"
        f" | latency p99 {us(s['latency_us'])} µs | compute p99 {us(s['compute_us'])} µs"
        f" | overruns {s['overruns']} | skipped {s.get('skipped_ticks', 0)}"
        + (f" | faults {','.join(s['faults'])}" if s["faults"] else "")
    )


def recording_header(
    rig: Rig, clock: Clock, controller_kind: str, meta: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The header frame of a run's recording: the rig tree after ``--set``, its path, the model file;
    ``meta`` adds to its ``meta`` map (what an open-loop excitation played)."""
    cfg = rig.config
    model: Any = None
    if cfg.controller.model:
        try:
            model = json.loads(rig.resolve(cfg.controller.model).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            model = None  # the controller has validated (or refused) it; the header only mirrors it
    return {
        "rig": _plain(rig.raw),
        "rig_path": str(rig.path) if rig.path is not None else None,
        "model": _plain(model),
        "period_s": cfg.loop.period_s,
        "meta": {
            "rtloop": __version__,
            "clock": "virtual" if clock.virtual else "realtime",
            "driver": cfg.driver.kind,
            "controller": controller_kind,
            "started_unix_s": time.time(),
            **_plain(meta or {}),
        },
    }


class Daemon(ControlParts):
    """One run of a rig; :meth:`run` returns ``(summary, exit status)``.

    ``stream`` takes the live status and the log (stderr; None: silent). ``record_path`` overrides
    ``telemetry.record``; ``install_signals`` is False when the caller handles signals itself.
    ``reference`` replaces the rig's ``[reference]`` (an open-loop run plays a voltage waveform through
    :class:`rtloop.control.openloop.VoltageFeedthrough`); ``on_open(driver)`` is called once the driver
    is open and in its safe state, before the loop arms (a device announcing that it serves).
    ``controller_name`` replaces ``controller.kind`` in the header and the summary (``"open loop"`` for
    an excitation) and ``meta`` adds to the recording header's ``meta``. ``tick_help(tick)``: a context
    within which a compile of the compiled tick's dispatcher ``tick`` gets a second process
    (:class:`rtloop.app.compile_helper.TickCompileHelp`; None: none).
    """

    def __init__(
        self,
        rig: Rig,
        driver: Driver,
        controller: Controller | None,
        clock: Clock,
        *,
        record_path: Path | None = None,
        stream: TextIO | None = sys.stderr,
        install_signals: bool = True,
        status_file: Path | None = None,
        reference: Waveform | None = None,
        on_open: Callable[[Driver], None] | None = None,
        controller_name: str | None = None,
        meta: dict[str, Any] | None = None,
        controllers: dict[str, Controller] | None = None,
        control: Endpoint | None = None,
        wait_start: bool = False,
        on_listen: Callable[[str], None] | None = None,
        stop: StopRequest | None = None,
        probe: Any = None,
        tick_help: Callable[[Any], Any] | None = None,
    ) -> None:
        self.rig = rig
        self.tick_help = tick_help
        self.cfg = rig.config
        self.driver = driver
        self.controller = controller
        self.clock = clock
        self.record_path = record_path
        self.stream = stream
        self.install_signals = install_signals
        self.reference = reference
        self.on_open = on_open
        self.controller_name = controller_name or self.cfg.controller.kind
        self.meta = meta
        loop = self.cfg.loop
        if status_file is None and loop.status_file:
            status_file = rig.resolve(loop.status_file)
        self.status_file = status_file
        self.stop = stop if stop is not None else StopRequest()
        self.probe = probe  # rows for the compiled tick's late-tick probe (rtloop bench loop), or None
        self.loop: Any = None  # FixedRateLoop or rtloop.runtime.compiled.CompiledLoop, once built
        self.tick_why: str | None = None  # why the Python loop runs this rig, when the compiled tick does not
        self.jitter = JitterMonitor()
        self.warnings: list[str] = []
        self.track_from_s = 0.0
        self.supervisor: Supervisor | None = None
        self.recorder: Recorder | None = None
        self.result = LoopResult()
        self.realtime: dict[str, Any] = {}
        self.reporter = StatusReporter(self._snapshot, loop.status_interval_s, stream, status_file)
        # the rig's controllers a live setting may switch between; the first is the one that runs
        # (none when a stop came while the kernels compiled: the run then ends before it begins)
        self.controllers: dict[str, Controller] = dict(controllers) if controllers else {}
        if not controllers and controller is not None:
            self.controllers = {str(self.cfg.controller.kind): controller}
        self.endpoint = control if control is not None and control.kind != "off" else None
        self.wait_start = bool(wait_start) and self.endpoint is not None
        self.on_listen = on_listen
        self.server: ControlServer | None = None
        self.plane: ControlPlane | None = None
        self.live_controller: Any = None
        self.events: list[dict[str, Any]] = []
        self._live: Any = None
        self._events_lock = threading.Lock()

    # ------------------------------------------------------------------------------------ status
    def _measured(self) -> tuple[float, float]:
        """x_um and f_n of the latest tick, from any thread."""
        live = getattr(self.loop, "live_measurement", None)
        if live is not None:  # the compiled tick does not update the driver's Measurement between events
            x_um, f_n = live()
            return float(x_um), float(f_n)
        m = self.driver.measurement
        return float(m.x_um), float(m.f_n)

    def _snapshot(self) -> dict[str, Any]:
        sup = self.supervisor
        x_um, f_n = self._measured()
        return {
            "pid": os.getpid(),
            "t_s": self.clock.now_s(),
            "state": self._state(),
            "ticks": self.jitter.ticks,
            "x_um": x_um,
            "f_n": f_n,
            "u_v": sup.u_v if sup is not None else math.nan,
            "latency_us": self.jitter.channel("latency"),
            "compute_us": self.jitter.channel("compute"),
            "overruns": self.jitter.overruns,
            "skipped_ticks": self.jitter.skipped,
            "faults": [f.kind for f in sup.faults] if sup is not None else [],
            "record": str(self.record_path) if self.record_path is not None else None,
        }

    def _on_transition(self, tr: Transition) -> None:
        self.reporter.post(tr.line())

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        self.reporter.post(f"warning: {text}")

    # ------------------------------------------------------------------------------------ the run
    def run(self) -> tuple[dict[str, Any], int]:
        """Run the rig; the summary (the same object ``--json`` prints) and the exit status. A stop
        requested before the run (while the kernels compiled) ends it at once: the recording gets its
        header and summary, the driver is not opened, nothing is armed (exit 130)."""
        cfg = self.cfg
        loop_cfg = cfg.loop
        reference = self.reference if self.reference is not None else cfg.reference.build(self.rig.base_dir)
        # the fade-in is the reference's own transient, not tracking: the figures start after it
        self.track_from_s = cfg.reference.ramp_s if self.reference is None else 0.0
        if self.reference is None:
            for w in reference_model_warnings(self.rig):
                self._warn(w)  # at start, on the log, and in the summary
        if self.record_path is not None:
            header = recording_header(self.rig, self.clock, self.controller_name, self.meta)
            block_ticks = max(1, round(cfg.telemetry.block_s / loop_cfg.period_s))
            self.recorder = Recorder(self.record_path, header, block_ticks, cfg.telemetry.ring_blocks)
            self.recorder.start()  # a bad path is bad input, found before the hardware is touched
        if self.endpoint is not None:
            self._open_server()  # a socket in use is bad input too, before the hardware is touched
        self.reporter.start()
        if self.server is not None:
            self.server.start()
            if self.on_listen is not None:
                self.on_listen(self.server.endpoint.describe())
        open_fault: Fault | None = None
        signals = stop_on_signals(self.stop) if self.install_signals else contextlib.nullcontext()
        # the handlers stay until the recording is closed: a signal never interrupts the clean-up
        with signals:
            try:
                self.clock.start()  # once: the driver's context.now() runs on from here, never back
                if self.stop.requested:
                    self.warnings.append("stopped before the loop started: the driver was not opened")
                else:
                    try:
                        self.driver.open()
                    except DriverError as exc:
                        open_fault = Fault(0.0, "driver_error", f"open: {type(exc).__name__}: {exc}")
                if open_fault is None and not self.stop.requested:
                    try:
                        self._run_open(reference)
                    finally:
                        self.driver.safe_state(
                            self.supervisor.safe_v if self.supervisor else cfg.safety.safe_v
                        )
                        self.driver.close()
            finally:
                if self.server is not None:
                    self.server.finish()
                    self.server.close()
                summary = self._summary(open_fault)
                if self.recorder is not None:
                    self.recorder.close(_plain(summary))
                    if self.recorder.error is not None and not any(
                        f["kind"] == "recorder" for f in summary["faults"]
                    ):
                        summary["warnings"].append(self.recorder.error)
                self.reporter.stop()
        return summary, self._exit_code(summary)

    def _run_open(self, reference: Waveform) -> None:
        cfg, loop_cfg = self.cfg, self.cfg.loop
        if self.controller is None:
            raise ValueError("a daemon without a controller can only end a run stopped before it began")
        self.supervisor = Supervisor(
            cfg.safety, loop_cfg.period_s, self.driver.limits, on_transition=self._on_transition
        )
        self.driver.safe_state(self.supervisor.safe_v)
        if self.on_open is not None:
            self.on_open(self.driver)
        controller: Any = self.controller
        if self.server is not None:  # the rig's reference and controllers under the control plane
            reference, controller = self._build_control(reference)
        loop_args: dict[str, Any] = {
            "clock": self.clock,
            "driver": self.driver,
            "controller": controller,
            "reference": reference,
            "supervisor": self.supervisor,
            "jitter": self.jitter,
            "period_s": loop_cfg.period_s,
            "duration_s": loop_cfg.duration_s or None,  # 0: until stopped
            "recorder": self.recorder,
            "overrun_policy": loop_cfg.overrun_policy,
            "max_consecutive_overruns": loop_cfg.max_consecutive_overruns,
            "stop": self.stop,
            "track_from_s": self.track_from_s,
            "control": self.plane,
        }
        compiled = None
        self.tick_why = "loop.tick = 'python'"
        if loop_cfg.tick != "python":
            self.tick_why = None
            from rtloop.runtime.compiled import compiled_loop_for  # numba: only for runs that may use it

            compiled, why = compiled_loop_for(mode=loop_cfg.tick, probe=self.probe, **loop_args)
            if compiled is None:
                self.tick_why = why
                if callable(getattr(self.driver, "compiled_io", None)):  # a feature of this run: say so
                    self._warn(f"the Python loop runs this rig, not the compiled tick: {why}")
        if compiled is not None:
            # the kernel holds every per-tick kernel: compile (or load) it, and the few called at events
            for ctrl in self.controllers.values():
                ctrl.reset()
            compiled.warm_up(say=self.reporter.post, tick_help=self.tick_help)
        else:
            # one step compiles (or loads from numba's cache) each controller's kernels; reset() undoes it
            for ctrl in self.controllers.values():
                with contextlib.suppress(Exception):  # a controller that fails here fails again on the tick
                    ctrl.step(reference.value(0.0), self.driver.measurement)
                ctrl.reset()
            self.supervisor.warm_up()
            self.jitter.warm_up()
            if self.recorder is not None:
                self.recorder.ring.warm_up()
            if self.plane is not None:
                self.plane.warm_up()
        loop = compiled if compiled is not None else FixedRateLoop(**loop_args)
        self.loop = loop
        if self.stop.requested:  # a stop during the set-up: nothing is armed
            return
        if not self.wait_start:
            self.supervisor.arm()
        realtime = not self.clock.virtual
        rt = RealtimeSettings(
            sched_fifo_priority=loop_cfg.sched_fifo_priority if realtime else 0,
            cpu_affinity=loop_cfg.cpu_affinity if realtime else [],
            mlockall=loop_cfg.mlockall if realtime else False,
            gc_freeze=loop_cfg.gc_freeze,
            timer_slack=realtime,
            switch_interval_s=switch_interval_for(loop_cfg.spin_s) if realtime else None,
            helper_tids=self._helper_tids(),
        )
        if not realtime and (loop_cfg.sched_fifo_priority or loop_cfg.cpu_affinity or loop_cfg.mlockall):
            self._warn(
                "real-time settings (sched_fifo_priority, cpu_affinity, mlockall) "
                "ignored on the virtual clock"
            )
        if compiled is not None and realtime:
            # the compiled tick runs in its own thread: the settings are applied there, not here

            def applied(warnings: list[str]) -> None:
                for w in warnings:
                    self._warn(w)
                self.realtime = dict(rt.applied)

            self.result = compiled.run(realtime=rt, on_applied=applied, catch_up=True)
            self.supervisor.finish(self.clock.now_s())
            return
        try:
            for w in rt.apply():
                self._warn(w)
            self.realtime = dict(rt.applied)
            if compiled is not None:  # the virtual clock: the kernel runs in this thread
                self.result = compiled.run(catch_up=True)
            else:
                # bring the driver up to now: a simulated plant integrates the time since its last read,
                # which here is the set-up (warm-up, mlockall); the loop's first read then covers one
                # period
                with contextlib.suppress(DriverError):  # the loop's own first read reports a failure
                    self.driver.read()
                self.result = loop.run()
        finally:
            rt.restore()
        self.supervisor.finish(self.clock.now_s())

    def _helper_tids(self) -> list[int]:
        threads = [self.reporter.thread]
        if self.recorder is not None and self.recorder.thread is not None:
            threads.append(self.recorder.thread)
        if self.server is not None and self.server.thread is not None:
            threads.append(self.server.thread)
        return [t.native_id for t in threads if t.native_id is not None and t.is_alive()]

    # ------------------------------------------------------------------------------------ results
    def _summary(self, open_fault: Fault | None) -> dict[str, Any]:
        cfg, res, sup = self.cfg, self.result, self.supervisor
        faults = [f.as_dict() for f in (sup.faults if sup is not None else [])]
        if open_fault is not None:
            faults.append(open_fault.as_dict())
        n = res.tracking_n
        jit = self.jitter.summary()
        if self.stop.interrupted and not faults:
            outcome = "interrupted"
        elif faults:
            outcome = "fault"
        else:
            outcome = "ok"
        rec = self.recorder
        return {
            "ok": outcome == "ok",
            "outcome": outcome,
            "rig": str(self.rig.path) if self.rig.path is not None else None,
            "name": cfg.name,
            "driver": cfg.driver.kind,
            "controller": self.controller_name,
            "clock": "virtual" if self.clock.virtual else "realtime",
            # which loop ran the ticks: the compiled tick (rtloop.runtime.compiled) or the Python loop
            "tick": "compiled" if type(self.loop).__name__ == "CompiledLoop" else "python",
            "tick_why": self.tick_why,
            "ticks": res.ticks,
            "period_s": cfg.loop.period_s,
            "run_s": res.t_end_s,
            "latency_us": jit["latency_us"],
            "period_error_us": jit["period_error_us"],
            "compute_us": jit["compute_us"],
            "overruns": jit["overruns"],
            "skipped_ticks": res.skipped,
            "faults": faults,
            # the tracking error x − x_d (what the rig was asked to do) and the model-following error
            # e = x − x_m (18) the controller drives to zero; they differ by the reference model's
            # departure from the reference. Both over the running ticks after the fade-in (from_s).
            "tracking": {
                "rmse_um": math.sqrt(res.tracking_sum_sq / n) if n else math.nan,
                "mean_abs_um": res.tracking_sum_abs / n if n else math.nan,
                "model_rmse_um": math.sqrt(res.model_sum_sq / n) if n else math.nan,
                "model_mean_abs_um": res.model_sum_abs / n if n else math.nan,
                "n_samples": n,
                "from_s": self.track_from_s,
            },
            "record": str(self.record_path) if self.record_path is not None else None,
            "recorded_ticks": rec.ring.ticks if rec is not None else 0,
            "dropped_ticks": rec.ring.dropped_ticks if rec is not None else 0,
            "stop": {"by": self.stop.why if self.stop.requested else res.ended_by, "t_s": res.stop_t_s},
            "final_u_v": sup.u_v if sup is not None else None,
            "realtime": self.realtime,
            "warnings": list(self.warnings),
            "transitions": [
                {"t_s": t.t_s, "from": t.old, "to": t.new, "why": t.why}
                for t in (sup.transitions if sup is not None else [])
            ],
            "control": self.endpoint.describe() if self.endpoint is not None else None,
            "controller_final": self.live_controller.name if self.live_controller is not None else None,
            "events": list(self.events),
        }

    def _exit_code(self, summary: dict[str, Any]) -> int:
        if summary["faults"]:
            return EXIT_FAULT
        if self.stop.interrupted:
            return EXIT_INTERRUPTED
        return EXIT_OK
