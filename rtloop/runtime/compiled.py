"""The compiled tick: the whole wait-and-tick loop of :class:`~rtloop.runtime.loop.FixedRateLoop` as one
numba function that runs without the GIL, for drivers that live in the process.

Why (``rtloop bench loop``, the late-tick breakdown): in the Python loop most late ticks are the GIL (the
recorder's writer, the status thread and the control endpoint's server hold it when the loop wakes, and
the loop waits for it), the Python between the numba calls (≈ 12 µs of a 19 µs tick) and the time.sleep
wrapper; at 20 kHz these leave no room in a 50 µs period. Here the loop thread never needs the GIL
between two events, so the helper threads run freely beside it, and a tick costs its numba kernels alone.

What runs where. The kernel (:func:`rtloop.runtime.compiled_tick.run_ticks`) does per tick what the
Python loop does, with the same kernels. It returns to Python on every event the Python loop handles in
Python: a state change of the supervisor (logged by ``Supervisor._take_transition``), an overrun fault, a
recorder fault, a stop request or the end of the duration (``Supervisor.stop``, the ring's flush), a
fault to ramp down from, the end of the run, and the two control-plane commands that need Python (a
``start`` that arms a run that waited: ``Supervisor.arm``; a ``stop``: the stop request), after which it
finishes the same tick. :class:`CompiledLoop` handles each event with the same code as the Python loop and
calls the kernel again. So a run is the same run on both paths: the same ticks, the same recording and the
same summary, to the bit on the virtual clock (``tests/test_compiled_loop.py``), with the same live changes
applied at the same ticks (``tests/test_control_plane.py`` runs on both).

The control plane (:mod:`rtloop.runtime.control`) is carried whole: the seqlock handover (settings,
gains, a controller switch with its bumpless transfer and blend, reference changes with their blend,
``hold`` and ``start`` after a hold) is applied inside the kernel at the tick boundary, with the GIL
free; every tick's row goes into the stream ring; ``--wait-start`` ticks with the supervisor idle;
``--duration 0`` runs until stopped.

Which runs get it (:func:`compiled_loop_for`): the simulated driver without fault injection or the DAQ
card on the real libcomedi (the kernel calls ``comedi_data_read`` and ``comedi_data_write`` at their C
addresses: :mod:`rtloop.runtime.daq_io`), the rig's controllers with compiled forms (MRAC, feedforward,
PID: all of them) and a reference with a compiled form (sine, multisine, triangle, steps, constant; under
the control plane also any reference whose kind is live). Everything else keeps the Python loop, and the
daemon says why (the summary's ``tick_why`` and, where the driver has a compiled form that this run
cannot use, a warning): serial and CAN drivers (pyserial, python-can), the emulated DAQ card (its back-end
answers in Python), a chirp or a file as the reference, fault injection. ``[loop] tick = "python"``
forces the Python loop.

On the real-time clock the kernel runs in its own thread ("rtloop-tick"), with the real-time settings
applied to that thread; the calling (main) thread waits for it and keeps handling signals, which set the
stop request's flag array that the kernel reads every tick.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import DriverError
from rtloop.control.bank import new_lc, pack_bank, scratch_bank
from rtloop.runtime import compiled_tick as K
from rtloop.runtime.clock import Clock, RealtimeClock, VirtualClock
from rtloop.runtime.jitter import JitterMonitor
from rtloop.runtime.loop import LoopResult, StopRequest
from rtloop.runtime.native import drop_stale_cache
from rtloop.runtime.plane_kernels import N_HDR, N_PAY, N_PST, N_R, N_RS, S_ACTIVE, S_BLEND_S, plane_ack
from rtloop.runtime.safety import FAULT, IDLE, STOPPED, Supervisor, _start_ramp
from rtloop.telemetry.recorder import Recorder, _flush
from sim_backends.compiled_io import plant_advance_drawing, sim_read

if TYPE_CHECKING:
    from drivers.base import Driver
    from rtloop.control.base import Controller
    from rtloop.runtime.control import ControlPlane
    from rtloop.runtime.rt import RealtimeSettings
    from rtloop.signals import Waveform

_N_STREAM = 9  # rtloop.wire.STREAM_COLUMNS: the shape of a stand-in stream ring
run_ticks: Any = K.run_ticks  # the kernel (33 arguments, some passed as a tuple: typed loosely)
L_PROBE_N = K.L_PROBE_N


class _Plane:
    """The arrays the kernel takes for the control plane: the plane's own, or stand-ins on which nothing
    is ever staged (a run without a control plane: one kernel specialisation for every run)."""

    def __init__(self, plane: ControlPlane | None, bank: Any, kinds: Any, ref_wave: Any) -> None:
        self.plane = plane
        self.bank, self.kinds, self.wave = bank, kinds, ref_wave
        if plane is not None:
            ref, ctl = plane.reference, plane.controller
            self.lc, self.rp, self.rs = ctl.lc, ref.rp, ref.rs
            self.hdr, self.pay, self.work, self.pst = plane.hdr, plane.pay, plane.work, plane.pst
            self.ring, self.rcnt = plane.ring, plane.rcnt
            return
        self.lc = new_lc(0, 1.0)
        self.rp = np.zeros((2, N_R), dtype=np.float64)
        self.rs = np.zeros(N_RS, dtype=np.float64)
        self.rs[S_ACTIVE], self.rs[S_BLEND_S] = -1.0, 1.0  # the rig's waveform, from t = 0
        self.hdr = np.zeros(N_HDR, dtype=np.int64)
        self.pay = np.zeros(N_PAY, dtype=np.float64)
        self.work = np.zeros(N_PAY, dtype=np.float64)
        self.pst = np.zeros(N_PST, dtype=np.float64)
        self.ring = np.zeros((1, _N_STREAM), dtype=np.float64)
        self.rcnt = np.zeros(1, dtype=np.int64)

    def args(self, scratch: bool = False) -> tuple[Any, ...]:
        """bank … rcnt of :func:`~rtloop.runtime.compiled_tick.run_ticks` (``scratch``: copies)."""
        arrays = (self.lc, self.wave, self.rp, self.rs, self.hdr, self.pay, self.work, self.pst)
        ring = (self.ring, self.rcnt)
        if not scratch:
            return (self.bank, self.kinds, *arrays, *ring)
        return (
            scratch_bank(self.bank),
            self.kinds,
            *(a.copy() for a in arrays),
            self.ring[:1].copy(),
            self.rcnt.copy(),
        )


class CompiledLoop:
    """:class:`~rtloop.runtime.loop.FixedRateLoop`'s interface over the kernel (see the module
    docstring); build it with :func:`compiled_loop_for`."""

    def __init__(
        self,
        *,
        clock: Clock,
        driver: Driver,
        controller: Controller,
        reference: Waveform,
        plane: _Plane,
        supervisor: Supervisor,
        jitter: JitterMonitor,
        period_s: float,
        duration_s: float | None,
        recorder: Recorder | None = None,
        overrun_policy: str = "skip",
        max_consecutive_overruns: int = 20,
        stop: StopRequest | None = None,
        track_from_s: float = 0.0,
        probe: np.ndarray | None = None,
    ) -> None:
        if overrun_policy not in ("skip", "catch_up"):
            raise ValueError(f"overrun_policy must be skip or catch_up, got {overrun_policy!r}")
        self.clock = clock
        self.driver = driver
        self.controller = controller
        self.reference = reference
        self.plane = plane
        self.control = plane.plane
        self.supervisor = supervisor
        self.jitter = jitter
        self.period_ns = round(period_s * 1e9)
        if self.period_ns <= 0:
            raise ValueError("period_s must be > 0")
        self.duration_ns = None if duration_s is None else round(duration_s * 1e9)
        self.recorder = recorder
        self.skip = overrun_policy == "skip"
        self.max_consecutive_overruns = int(max_consecutive_overruns)
        self.stop = stop or StopRequest()
        self.track_from_s = float(track_from_s)
        self.result = LoopResult()
        self.thread_error: BaseException | None = None
        ls = np.zeros(K.N_LS, dtype=np.int64)
        ls[K.L_ORIGIN] = -1
        ls[K.L_PERIOD] = self.period_ns
        ls[K.L_DURATION] = -1 if self.duration_ns is None else self.duration_ns
        ls[K.L_SKIP] = 1 if self.skip else 0
        ls[K.L_MAX_OVER] = self.max_consecutive_overruns
        ls[K.L_PREV_WAKE] = -1
        ls[K.L_HAS_REC] = 1 if recorder is not None else 0
        ls[K.L_HAS_PLANE] = 1 if self.control is not None else 0
        if isinstance(clock, RealtimeClock):
            ls[K.L_SPIN], ls[K.L_MIN_SLEEP] = clock.spin_ns, clock._min_sleep_ns
        else:
            ls[K.L_VIRTUAL] = 1
        self.ls = ls
        self.lf = np.zeros(K.N_LF, dtype=np.float64)
        self.lf[K.F_TRACK_FROM] = self.track_from_s
        self.ts = np.zeros(4, dtype=np.int64)
        # the late-tick probe of rtloop bench loop (rtloop.bench.breakdown): one row per tick, or None
        self.probe = probe
        self._ru = np.zeros(18, dtype=np.int64)
        self._buf = np.zeros(96, dtype=np.uint8)
        self._empty_ring = (np.zeros((2, 11, 1)), np.zeros(2, dtype=np.int64), np.zeros(11, dtype=np.int64))
        self._on_applied: Callable[[list[str]], None] | None = None
        self._catch_up = False

    # ------------------------------------------------------------------------------------ the run
    def _sync_clock_in(self) -> None:
        clock = self.clock
        if isinstance(clock, VirtualClock):
            self.ls[K.L_NOW_V] = clock._now_ns
        elif isinstance(clock, RealtimeClock):
            self.ls[K.L_CLOCK0] = clock._origin

    def _sync_clock_out(self) -> None:
        if isinstance(self.clock, VirtualClock):
            self.clock._now_ns = int(self.ls[K.L_NOW_V])

    def run(
        self,
        max_ticks: int | None = None,
        realtime: RealtimeSettings | None = None,
        on_applied: Callable[[list[str]], None] | None = None,
        catch_up: bool = False,
    ) -> LoopResult:
        """Run until the supervisor is stopped (or ``max_ticks`` ticks). ``realtime``: run the kernel in
        its own thread with these settings applied to it (the caller's thread waits and handles
        signals), ``on_applied(warnings)`` called there once they are; the settings are restored when
        the thread ends. ``catch_up``: first a read that brings the driver up to now, as the daemon's
        before the Python loop (through the compiled read: the Python plant's kernels are not needed)."""
        self._on_applied = on_applied
        self._catch_up = catch_up
        if realtime is None:
            return self._run(max_ticks, None)
        out: list[LoopResult] = []
        done = threading.Event()

        def body() -> None:
            try:
                out.append(self._run(max_ticks, realtime))
            except BaseException as exc:  # handed to the caller's thread below
                self.thread_error = exc
            finally:
                done.set()

        th = threading.Thread(target=body, name="rtloop-tick", daemon=True)
        th.start()
        while not done.wait(0.05):
            pass  # signals' handlers run here, between the waits: they set the flag the kernel reads
        th.join()
        if self.thread_error is not None:
            raise self.thread_error
        return out[0]

    def _run(self, max_ticks: int | None, realtime: RealtimeSettings | None) -> LoopResult:
        if realtime is not None:
            warnings = realtime.apply()
            if self._on_applied is not None:
                self._on_applied(warnings)
        try:
            return self._ticks(max_ticks)
        finally:
            if realtime is not None:
                realtime.restore()

    def _flush(self) -> None:
        ls, lf, rec = self.ls, self.lf, self.recorder
        if rec is not None:
            rec.flush(float(lf[K.F_PREV_COMPUTE_US]), int(ls[K.L_PREV_FLAGS]))
            lf[K.F_PREV_COMPUTE_US], ls[K.L_PREV_FLAGS] = 0.0, 0

    def _plane_event(self, t_s: float) -> None:
        """What only Python does of a control-plane command (``E_PLANE``), then its acknowledgement."""
        ls, plane = self.ls, self.control
        assert plane is not None
        if plane.python_part(int(ls[K.L_PLANE_BITS])):  # a run that waited starts now
            ls[K.L_RUN_FROM] = ls[K.L_DEADLINE]
            self.lf[K.F_TRACK_FROM] = t_s + self.track_from_s
        plane_ack(plane.hdr, plane.rcnt, int(ls[K.L_PLANE_SEQ]), t_s)

    def _ticks(self, max_ticks: int | None) -> LoopResult:
        ls, lf = self.ls, self.lf
        sup, rec, stop, res = self.supervisor, self.recorder, self.stop, self.result
        io = self.driver.compiled_io()  # type: ignore[attr-defined]
        dargs = io.args()  # the driver's arrays (p None: the DAQ card's)
        if self._catch_up:
            self._catch_up = False
            if dargs[1] is not None:
                sim_read(*dargs, self.clock.now_s())
            else:  # a card: the daemon's read before the Python loop, the same calls (the first tick's
                with contextlib.suppress(DriverError):  # read reports a failure)
                    self.driver.read()
        self._sync_clock_in()
        if ls[K.L_ORIGIN] < 0:
            ls[K.L_ORIGIN] = self.clock.now_ns()
        ls[K.L_TICKS] = 0
        ls[K.L_MAX_TICKS] = -1 if max_ticks is None else int(max_ticks)
        probe_fd = -1
        probe = self.probe
        if probe is not None and probe.shape[0] and not ls[K.L_VIRTUAL]:  # the tick thread's own figures
            probe_fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        ls[K.L_PROBE_FD] = probe_fd
        if probe_fd < 0:
            probe = None  # no probing
        ring = (rec.ring.data, rec.ring.lengths, rec.ring.rs) if rec is not None else self._empty_ring
        rec_flag = rec.error_flag if rec is not None else np.zeros(1, dtype=np.int64)
        jit = self.jitter
        plane_args = self.plane.args()
        ended_by = "stopped"
        period = self.period_ns
        while True:
            event = run_ticks(
                ls, lf, self.ts, *dargs, *plane_args,
                sup.st, sup.prm, ring[0], ring[1], ring[2], jit.hist, jit.stats, jit.counters,
                stop.flag, rec_flag, probe, self._ru, self._buf,
            )  # fmt: skip
            t_s = float(lf[K.F_T_S])
            if event & K.E_PLANE:
                self._plane_event(t_s)
                continue  # the kernel finishes this tick
            if event & K.E_TRANSITION:
                sup._take_transition(t_s)
            if event & K.E_OVERRUN_FAULT:
                consecutive, tick_ns = int(ls[K.L_CONSEC]), int(ls[K.L_TICK_NS])
                sup.trip(
                    "overrun",
                    t_s,
                    f"{consecutive} overruns in a row (the last tick took {tick_ns * 1e-3:.1f} µs, "
                    f"period {period * 1e-3:.1f} µs)",
                )
            if event & K.E_RECORDER and rec is not None and rec.error is not None:
                sup.trip("recorder", t_s, rec.error)
            if event & K.E_DRIVER:  # as FixedRateLoop on a DriverError: trip, and the loop ends here
                where, exc = io.error()
                sup.trip("driver_error", t_s, f"{where}: {type(exc).__name__}: {exc}")
                ended_by = "driver_error"
                break
            # ---- end of run: as FixedRateLoop
            state = int(sup.st[0])
            if state == STOPPED:
                break
            if state == IDLE and stop.requested:  # a run that waited for start and never began
                res.stop_t_s = t_s
                ended_by = "stopped before start"
                break
            deadline = int(ls[K.L_DEADLINE]) - int(ls[K.L_RUN_FROM])
            duration = self.duration_ns
            if state == IDLE:
                pass
            elif not ls[K.L_STOPPING] and (stop.requested or (duration is not None and deadline >= duration)):
                ls[K.L_STOPPING] = 1
                res.stop_t_s = t_s
                sup.stop(t_s, stop.why if stop.requested else "end of the run")
                self._flush()
            if state == FAULT and not ls[K.L_STOPPING]:
                ls[K.L_STOPPING] = 1
                res.stop_t_s = t_s
                self._flush()
            if stop.count > 1:
                ended_by = "second_signal"
                break
            if max_ticks is not None and ls[K.L_TICKS] >= max_ticks:
                ended_by = "max_ticks"
                break
        if probe_fd >= 0:
            os.close(probe_fd)
        self._sync_clock_out()
        io.finish(float(lf[K.F_NOW_S]), float(lf[K.F_X]), float(lf[K.F_F]), int(ls[K.L_STATUS]))
        res.ticks = int(ls[K.L_TICKS])
        res.skipped = int(ls[K.L_SKIPPED])
        res.ended_by = ended_by
        res.t_end_s = (self.clock.now_ns() - int(ls[K.L_ORIGIN])) * 1e-9
        res.tracking_n = int(ls[K.L_N_TRACK])
        res.tracking_sum_sq, res.tracking_sum_abs = float(lf[K.F_SUM_SQ]), float(lf[K.F_SUM_ABS])
        res.model_sum_sq, res.model_sum_abs = float(lf[K.F_SUM_SQ_M]), float(lf[K.F_SUM_ABS_M])
        if rec is not None:
            rec.flush(float(lf[K.F_PREV_COMPUTE_US]), int(ls[K.L_PREV_FLAGS]))
        return res

    def live_measurement(self) -> tuple[float, float]:
        """x_um and f_n of the latest tick (for the live status, from any thread)."""
        return float(self.lf[K.F_X]), float(self.lf[K.F_F])

    def warm_up(
        self, say: Callable[[str], None] | None = None, tick_help: Callable[[Any], Any] | None = None
    ) -> None:
        """Compile (or load from numba's cache) the kernel: one call on scratch copies that returns at
        once (its first tick is an end check: max_ticks 1), and the few kernels called at events.
        ``say(line)``: told when the kernel itself compiles here, and when it is done (a driver's first
        run: a cold start compiles the simulated rig's kernel before, not a DAQ card's).
        ``tick_help(run_ticks)``: a context within which that compile gets a second process, whose
        ``count`` afterwards says how many kernels it compiled
        (:class:`rtloop.app.compile_helper.TickCompileHelp`)."""
        from rtloop.jitcache import CompileEvents

        t0 = time.monotonic()
        compiling: list[bool] = []

        def started(data: Any) -> None:
            if say is not None and not compiling and data["dispatcher"] is run_ticks:
                compiling.append(True)
                say(
                    "compiling the tick for this rig's driver (its first run only, 10-20 s, longer on a busy "
                    "machine; cached for the next runs)"
                )

        events = CompileEvents(on_start=started)
        helped = tick_help(run_ticks) if tick_help is not None else None
        try:
            with helped if helped is not None else contextlib.nullcontext():
                self._warm_up()
        finally:
            events.close()
        if say is not None and compiling:
            n = helped.count if helped is not None else 0
            also = f", {n} kernels of it in a second process" if n else ""
            say(f"tick compiled in {time.monotonic() - t0:.1f} s{also}")

    def _warm_up(self) -> None:
        ls = self.ls.copy()
        ls[K.L_VIRTUAL], ls[K.L_MAX_TICKS], ls[K.L_ORIGIN], ls[K.L_HAS_REC] = 1, 1, 0, 1
        io = self.driver.compiled_io(scratch=True)  # type: ignore[attr-defined]
        jit = JitterMonitor()
        rec = self.recorder
        ring = (
            (rec.ring.data.copy(), rec.ring.lengths.copy(), rec.ring.rs.copy())
            if rec is not None
            else self._empty_ring
        )
        st = self.supervisor.st.copy()
        _start_ramp(st.copy(), self.supervisor.prm)  # Python calls it on a stop or a trip
        if rec is not None:
            _flush(ring[0], ring[1], ring[2], 0.0, 0)  # and the ring's flush
        plane_args = self.plane.args(scratch=True)
        plane_ack(plane_args[6].copy(), plane_args[-1], 0, 0.0)  # and a command's acknowledgement
        run_ticks(
            ls, self.lf.copy(), self.ts, *io.args(), *plane_args,
            st, self.supervisor.prm.copy(), ring[0], ring[1], ring[2], jit.hist, jit.stats, jit.counters,
            np.zeros(2, dtype=np.int64), np.zeros(1, dtype=np.int64),
            self.probe[:0] if self.probe is not None else None, self._ru, self._buf,
        )  # fmt: skip


def compiled_loop_for(
    *,
    mode: str,
    clock: Clock,
    driver: Driver,
    controller: Controller,
    reference: Waveform,
    probe: np.ndarray | None = None,
    control: ControlPlane | None = None,
    **loop_args: Any,
) -> tuple[CompiledLoop | None, str]:
    """A :class:`CompiledLoop` when this run can have one (see the module docstring) and ``mode`` is not
    ``"python"``, else None and why not: the Python loop. ``control``: the run's control plane, whose
    ``controller`` and ``reference`` are then the ones given."""
    if mode == "python":
        return None, "loop.tick = 'python'"
    from rtloop.signals.compiled import pack

    if not isinstance(clock, RealtimeClock | VirtualClock):
        return None, f"the clock {type(clock).__name__} has no compiled form"
    if not callable(getattr(driver, "compiled_io", None)):
        return None, f"the driver {type(driver).__name__} has no compiled form"
    unavailable = driver.compiled_io_unavailable()  # type: ignore[attr-defined]
    if unavailable:
        return None, unavailable
    if control is not None:
        ctl, lr = control.controller, control.reference
        if lr.wave is None:
            return None, f"the reference {type(lr.base).__name__} has no compiled form"
        plane = _Plane(control, ctl.bank, ctl.kinds, lr.wave)
    else:
        packed = pack_bank([controller])
        if packed is None:
            return None, f"the controller {type(controller).__name__} has no compiled form"
        ref_wave = pack(reference)
        if ref_wave is None:
            return None, f"the reference {type(reference).__name__} has no compiled form"
        plane = _Plane(None, packed[0], packed[1], ref_wave)
    loop = CompiledLoop(
        clock=clock,
        driver=driver,
        controller=controller,
        reference=reference,
        plane=plane,
        probe=probe,
        **loop_args,
    )
    return loop, ""


def _tick_modules() -> tuple[Any, ...]:
    import sys

    names = (
        "rtloop.control.kernels", "rtloop.control.pid", "rtloop.control.bank", "rtloop.hysteresis.kernels",
        "rtloop.runtime.safety", "rtloop.runtime.jitter", "rtloop.runtime.plane_kernels",
        "rtloop.runtime.native", "rtloop.telemetry.recorder", "rtloop.signals.compiled",
        "sim_backends.compiled_io", "sim_backends.plant", "sim_backends.amplifier", "sim_backends.hysteresis",
        "sim_backends.creep", "sim_backends.mechanics", "sim_backends.sensor", "sim_backends.discrete",
        "rtloop.runtime.daq_io", "drivers.pci1716_io", "drivers.protocols.comedi",
    )  # fmt: skip
    return tuple(sys.modules[n] for n in names if n in sys.modules)


for _d in (run_ticks, sim_read, plant_advance_drawing):
    drop_stale_cache(_d, _tick_modules())
