"""The compiled tick's kernel (:func:`run_ticks`) and its state layout; the loop around it, which runs it
and handles its events in Python, is :mod:`rtloop.runtime.compiled`.

Per tick :func:`run_ticks` does what :class:`~rtloop.runtime.loop.FixedRateLoop` does, with the same
kernels in the same order: the clock's sleep-then-spin (``clock_nanosleep`` and ``clock_gettime`` on
CLOCK_MONOTONIC, what ``time.sleep`` and ``time.monotonic_ns`` call), the driver's read
(:mod:`sim_backends.compiled_io`), the control plane's handover at the tick boundary and the slide of a
tightened voltage limit (:mod:`rtloop.runtime.plane_kernels`), the live reference, the controller bank's
step (:mod:`rtloop.control.bank`), the supervisor's ``_filter``, the driver's write, the recorder's
``append_tick``, the stream ring's ``push_tick``, the tracking sums, the overrun policy and the jitter
monitor's ``_observe``. It returns (``E_*`` bits) on every event the Python loop handles in Python.
A run without a control plane passes a plane that never has a change staged and a bank of one
controller, so the kernel has one specialisation for every run.
"""

from __future__ import annotations

import inspect
import math
from typing import Any

from numba.core import types
from numba.extending import overload

from rtloop.control.bank import bank_e, bank_step, bank_x_m
from rtloop.jitcache import kernel
from rtloop.runtime.daq_io import daq_read, daq_write
from rtloop.runtime.jitter import _SKIPPED, _observe
from rtloop.runtime.native import _mono_ns, _probe_stats, _sleep_until_ns
from rtloop.runtime.plane_kernels import (
    H_APPLIED,
    H_SEQ,
    PST_BUSY,
    live_ref_value,
    plane_ack,
    plane_apply_changes,
    plane_apply_command,
    plane_needs_here,
    plane_slide,
    plane_take,
    push_tick,
)
from rtloop.runtime.safety import ARMED, FAULT, FLAG_TRANSITION, IDLE, RUNNING, S_FLAGS, S_U, STOPPED, _filter
from rtloop.telemetry.recorder import FLAG_LATE, FLAG_OVERRUN, STATUS_SHIFT, append_tick
from sim_backends.compiled_io import sim_read, sim_write

# loop state (int64 array ``ls``)
(
    L_CLOCK0,
    L_ORIGIN,
    L_PERIOD,
    L_DURATION,
    L_SKIP,
    L_MAX_OVER,
    L_SPIN,
    L_MIN_SLEEP,
    L_VIRTUAL,
    L_NOW_V,
    L_DEADLINE,
    L_PREV_WAKE,
    L_TICKS,
    L_SKIPPED,
    L_CONSEC,
    L_LATE,
    L_STOPPING,
    L_N_TRACK,
    L_PREV_FLAGS,
    L_EVENT,
    L_TICK_NS,
    L_STATUS,
    L_MAX_TICKS,
    L_HAS_REC,
    L_PROBE_FD,
    L_PROBE_N,
    L_HAS_PLANE,
    L_RUN_FROM,
    L_RESUME,
    L_WAKE,
    L_PLANE_SEQ,
    L_PLANE_BITS,
) = range(32)
N_LS = 32
# float state (float64 array ``lf``)
F_SUM_SQ, F_SUM_ABS, F_SUM_SQ_M, F_SUM_ABS_M, F_PREV_COMPUTE_US, F_T_S, F_X, F_F, F_NOW_S = range(9)
F_TRACK_FROM = 9
N_LF = 10
# event bits (ls[L_EVENT]): why the kernel returned
E_TRANSITION, E_OVERRUN_FAULT, E_RECORDER, E_END_CHECK, E_PLANE, E_DRIVER = 1, 2, 4, 8, 16, 32


@kernel(nogil=True, internal=True)
def _now(ls: Any, ts: Any) -> int:
    """The loop's clock (ns since the clock started), as ``Clock.now_ns``."""
    if ls[L_VIRTUAL]:
        return ls[L_NOW_V]
    return _mono_ns(ts) - ls[L_CLOCK0]


@kernel(nogil=True, internal=True)
def _wait_until(ls: Any, ts: Any, deadline_ns: int, probe: Any, ru: Any, buf: Any) -> int:
    """``RealtimeClock.wait_until`` / ``VirtualClock.wait_until`` (clock time, ns); with the probe's row
    of this tick when ``probe`` has room (columns of ``rtloop.bench.breakdown.COLS``). ``probe`` None (a
    run that is not a benchmark's): numba prunes the probe away, and never compiles it."""
    if ls[L_VIRTUAL]:
        if deadline_ns > ls[L_NOW_V]:
            ls[L_NOW_V] = deadline_ns
        return ls[L_NOW_V]
    clock0 = ls[L_CLOCK0]
    origin = ls[L_ORIGIN]
    k = ls[L_PROBE_N]
    target = deadline_ns + clock0
    now = _mono_ns(ts)
    if probe is not None:  # noqa: SIM102 (numba prunes a bare `is not None` test, not a compound one)
        if k < probe.shape[0]:
            row = probe[k]
            row[0] = deadline_ns - origin
            row[1] = now - clock0 - origin
            _probe_stats(int(ls[L_PROBE_FD]), row, ru, buf)
            now = _mono_ns(ts)
    sleep_ns = target - ls[L_SPIN] - now
    if sleep_ns < ls[L_MIN_SLEEP]:
        sleep_ns = ls[L_MIN_SLEEP]
    _sleep_until_ns(now + sleep_ns, ts)
    now = _mono_ns(ts)
    if probe is not None:  # noqa: SIM102
        if k < probe.shape[0]:
            probe[k, 2] = now - clock0 - origin
    while now < target:
        now = _mono_ns(ts)
    if probe is not None:  # noqa: SIM102
        if k < probe.shape[0]:
            probe[k, 3] = now - clock0 - origin
            ls[L_PROBE_N] = k + 1
    return now - clock0


def driver_read(io: Any, p: Any, s: Any, load_wave: Any, rng: Any, now_s: float) -> tuple[float, float, int]:
    """The driver's read in :func:`run_ticks`: :func:`sim_read`, or with ``p`` None :func:`daq_read`
    (x_um, f_n, status; status -1: a card call failed). Compiled kernels only (:func:`_driver_read`)."""
    raise TypeError("driver_read is the compiled tick's: call sim_read or daq_read")


def driver_write(io: Any, p: Any, s: Any, u: float) -> int:
    """The driver's write of ``u`` (V) in :func:`run_ticks`: :func:`sim_write`, or with ``p`` None
    :func:`daq_write`; 0, or -1 when a card call failed. Compiled kernels only."""
    raise TypeError("driver_write is the compiled tick's: call sim_write or daq_write")


# The driver is chosen by the type of ``p`` when numba types the call, so each driver's specialisation of
# the tick compiles its own driver's kernels and never the other's (numba's pruning of ``p is None``
# drops a branch only where ``p`` is None, not where it is an array).
@overload(driver_read, jit_options={"nogil": True})
def _driver_read(io: Any, p: Any, s: Any, load_wave: Any, rng: Any, now_s: Any) -> Any:
    # the implementations' parameters must be the overload's, annotations included (numba compares them)
    if isinstance(p, types.NoneType):

        def card(io: Any, p: Any, s: Any, load_wave: Any, rng: Any, now_s: Any) -> Any:
            return daq_read(io, s, load_wave)

        return card

    def sim(io: Any, p: Any, s: Any, load_wave: Any, rng: Any, now_s: Any) -> Any:
        return sim_read(io, p, s, load_wave, rng, now_s)

    return sim


@overload(driver_write, jit_options={"nogil": True})
def _driver_write(io: Any, p: Any, s: Any, u: Any) -> Any:
    if isinstance(p, types.NoneType):

        def card(io: Any, p: Any, s: Any, u: Any) -> Any:
            return daq_write(io, s, u)

        return card

    def sim(io: Any, p: Any, s: Any, u: Any) -> Any:
        sim_write(io, u)
        return 0

    return sim


@kernel(nogil=True, internal=True)
def _driver_event(ls: Any, lf: Any, t_s: float, now_s: float) -> int:
    """Return ``E_DRIVER``, with the bits already in ``ls[L_EVENT]``, from the tick at ``t_s``: a card
    call failed."""
    lf[F_T_S] = t_s
    lf[F_NOW_S] = now_s
    ls[L_EVENT] |= E_DRIVER
    return ls[L_EVENT]


@kernel(nogil=True)
def run_ticks(
    ls: Any,
    lf: Any,
    ts: Any,
    io: Any,
    p: Any,
    s: Any,
    load_wave: Any,
    rng: Any,
    bank: Any,
    kinds: Any,
    lc: Any,
    ref_wave: Any,
    rp: Any,
    rs: Any,
    hdr: Any,
    pay: Any,
    work: Any,
    pst: Any,
    ring: Any,
    rcnt: Any,
    st: Any,
    prm: Any,
    rdata: Any,
    rlen: Any,
    rrs: Any,
    hist: Any,
    stats: Any,
    counters: Any,
    stop_flag: Any,
    rec_flag: Any,
    probe: Any,
    ru: Any,
    buf: Any,
) -> int:
    """Ticks until an event (see the module docstring); returns the event bits, also in ``ls[L_EVENT]``.
    With ``ls[L_RESUME]`` set it first finishes the tick it returned from with ``E_PLANE`` (no wait, no
    read: the ones it saved).

    ``io, p, s, load_wave, rng``: the driver's arrays. The simulated plant's (``SimIO.args``), or, with
    ``p`` None, the DAQ card's (``DaqIO.args``: its floats, None, its ints, the sample buffer, None);
    :func:`driver_read` and :func:`driver_write` pick that driver's kernels by the type of ``p``, so each
    driver has its own specialisation, with nothing of the other's in it. A card call that fails
    returns ``E_DRIVER`` from that tick, before anything of it is recorded."""
    period = ls[L_PERIOD]
    origin = ls[L_ORIGIN]
    duration = ls[L_DURATION]
    has_rec = ls[L_HAS_REC] != 0
    has_plane = ls[L_HAS_PLANE] != 0
    sample_ok = ls[L_PERIOD] > 0  # True (the simulated driver never times out), not a literal: the same
    # _filter numba compiles for the Python loop
    nan = math.nan
    while True:
        deadline = ls[L_DEADLINE]
        if ls[L_RESUME] == 0:
            wake = _wait_until(ls, ts, origin + deadline, probe, ru, buf) - origin
            t_s = wake * 1e-9
            # ---- read (the driver's context.now() is the clock's now_s)
            now_s = _now(ls, ts) * 1e-9
            x, f, status = driver_read(io, p, s, load_wave, rng, now_s)
            if status < 0:  # the card failed: Python trips the supervisor with the driver's error
                ls[L_EVENT] = 0
                return _driver_event(ls, lf, t_s, now_s)
            lf[F_X] = x  # the live status reads these between events
            lf[F_F] = f
            t0 = _mono_ns(ts)
            # ---- the control plane's handover, at the tick boundary (a compare when nothing is staged)
            if has_plane and hdr[H_SEQ] != hdr[H_APPLIED]:
                seq = plane_take(hdr, pay, work)
                if seq >= 0:
                    plane_apply_changes(work, prm, pst, lc, bank, kinds, rp, rs, t_s)
                    here = live_ref_value(rp, rs, ref_wave, t_s) if plane_needs_here(work, st) else nan
                    bits = plane_apply_command(work, st, rp, rs, here, t_s)
                    if bits != 0:  # arm, or request the stop: Python's part, then on with this tick
                        ls[L_RESUME] = 1
                        ls[L_WAKE] = wake
                        ls[L_STATUS] = status
                        ls[L_PLANE_SEQ] = seq
                        ls[L_PLANE_BITS] = bits
                        lf[F_T_S] = t_s
                        lf[F_NOW_S] = now_s
                        ls[L_EVENT] = E_PLANE
                        return E_PLANE
                    plane_ack(hdr, rcnt, seq, t_s)
        else:
            ls[L_RESUME] = 0
            wake = ls[L_WAKE]
            t_s = lf[F_T_S]
            now_s = lf[F_NOW_S]
            x = lf[F_X]
            f = lf[F_F]
            status = ls[L_STATUS]
            t0 = _mono_ns(ts)
        if has_plane and pst[PST_BUSY] != 0.0:
            plane_slide(prm, st, pst, t_s)
        latency = wake - deadline
        # ---- controller and supervisor
        ref = live_ref_value(rp, rs, ref_wave, t_s)
        u_raw = nan
        state = int(st[0])
        if state in (RUNNING, ARMED):
            u_raw = bank_step(bank, kinds, lc, st[S_U], ref, x, f, now_s)
        u = _filter(st, prm, u_raw, x, status, t_s, sample_ok)
        event = E_TRANSITION if st[S_FLAGS] >= FLAG_TRANSITION else 0
        t1 = _mono_ns(ts)
        # ---- write
        if driver_write(io, p, s, u) < 0:
            ls[L_EVENT] = event  # a transition to take before the trip
            return _driver_event(ls, lf, t_s, now_s)
        t2 = _mono_ns(ts)
        # ---- record
        x_m = bank_x_m(bank, kinds, lc)
        e = bank_e(bank, kinds, lc)
        state = int(st[0])
        if state == RUNNING and t_s >= lf[F_TRACK_FROM]:
            d = x - ref
            if d == d and e == e:
                ls[L_N_TRACK] += 1
                lf[F_SUM_SQ] += d * d
                lf[F_SUM_ABS] += d if d >= 0.0 else -d
                lf[F_SUM_SQ_M] += e * e
                lf[F_SUM_ABS_M] += e if e >= 0.0 else -e
        flags = st[S_FLAGS] + (status << STATUS_SHIFT) + ls[L_LATE]
        if has_rec:
            append_tick(
                rdata, rlen, rrs, lf[F_PREV_COMPUTE_US], ls[L_PREV_FLAGS], t_s, ref, x, f, u_raw, u,
                x_m, e, latency * 1e-3, flags,
            )  # fmt: skip
        if has_plane:
            push_tick(ring, rcnt, t_s, ref, x_m, x, e, u, f, flags, latency * 1e-3)
        t3 = _mono_ns(ts)
        compute = (t1 - t0) + (t3 - t2)
        ls[L_TICKS] += 1
        # ---- next deadline, overruns
        deadline += period
        end = _now(ls, ts) - origin
        overrun = end > deadline
        ls[L_LATE] = 0
        if overrun:
            ls[L_CONSEC] += 1
            ls[L_TICK_NS] = end - wake
            if ls[L_SKIP]:
                missed = (end - deadline) // period + 1
                deadline += missed * period
                ls[L_SKIPPED] += missed
                counters[_SKIPPED] += missed  # JitterMonitor.skip
                ls[L_LATE] = FLAG_LATE
            if ls[L_MAX_OVER] > 0 and ls[L_CONSEC] >= ls[L_MAX_OVER] and state == RUNNING:
                event |= E_OVERRUN_FAULT
        else:
            ls[L_CONSEC] = 0
        prev_wake = ls[L_PREV_WAKE]
        _observe(hist, stats, counters, latency, (wake - prev_wake - period) if prev_wake >= 0 else 0,
                 compute, overrun)  # fmt: skip
        lf[F_PREV_COMPUTE_US] = compute * 1e-3
        ls[L_PREV_FLAGS] = FLAG_OVERRUN if overrun else 0
        ls[L_PREV_WAKE] = wake
        ls[L_DEADLINE] = deadline
        if has_rec and rec_flag[0] != 0 and state == RUNNING:
            event |= E_RECORDER
        # ---- end of run: anything the Python loop decides in Python
        state = int(st[0])
        stopping = ls[L_STOPPING] != 0
        if state == IDLE:  # a run that waits for start: only a stop ends it
            end_check = stop_flag[0] != 0
        else:
            end_check = not stopping and (
                stop_flag[0] != 0 or (duration >= 0 and deadline - ls[L_RUN_FROM] >= duration)
            )
        if (
            end_check
            or state == STOPPED
            or (state == FAULT and not stopping)
            or stop_flag[1] > 1
            or (ls[L_MAX_TICKS] >= 0 and ls[L_TICKS] >= ls[L_MAX_TICKS])
        ):
            event |= E_END_CHECK
        if event:
            lf[F_T_S] = t_s
            lf[F_NOW_S] = now_s
            ls[L_STATUS] = status
            ls[L_EVENT] = event
            return event


def callee_signatures(arg_types: tuple[Any, ...]) -> list[tuple[Any, tuple[Any, ...]]]:
    """Every kernel :func:`run_ticks` calls, each with the argument types it calls it with, given its own
    ``arg_types`` (numba types); the last call first. A cold start's compile helper
    (:mod:`rtloop.app.compile_helper`) compiles them from this end while the run compiles
    :func:`run_ticks`, whose numba compiles its callees from the other. ``tests/test_compiled_loop.py``
    checks the list against the calls and the types :func:`run_ticks` compiles them with."""
    from numba.core import types

    a = dict(zip(inspect.signature(run_ticks.py_func).parameters, arg_types, strict=True))
    f8, i8, b1 = types.float64, types.int64, types.boolean
    bank = (a["bank"], a["kinds"], a["lc"])
    write: list[tuple[Any, tuple[Any, ...]]]
    read: list[tuple[Any, tuple[Any, ...]]]
    if isinstance(a["p"], types.NoneType):  # the DAQ card's specialisation (see driver_read)
        write = [(daq_write, (a["io"], a["s"], f8))]
        read = [(daq_read, (a["io"], a["s"], a["load_wave"]))]
    else:
        write = [(sim_write, (a["io"], f8))]
        read = [(sim_read, (a["io"], a["p"], a["s"], a["load_wave"], a["rng"], f8))]
    return [
        (_observe, (a["hist"], a["stats"], a["counters"], i8, i8, i8, b1)),
        (push_tick, (a["ring"], a["rcnt"], *[f8] * 9)),
        (append_tick, (a["rdata"], a["rlen"], a["rrs"], f8, i8, *[f8] * 10)),
        (bank_e, bank),
        (bank_x_m, bank),
        (_driver_event, (a["ls"], a["lf"], f8, f8)),
        *write,
        (_filter, (a["st"], a["prm"], f8, f8, i8, f8, b1)),
        (bank_step, (*bank, f8, f8, f8, f8, f8)),
        (plane_slide, (a["prm"], a["st"], a["pst"], f8)),
        (plane_ack, (a["hdr"], a["rcnt"], i8, f8)),
        (plane_apply_command, (a["work"], a["st"], a["rp"], a["rs"], f8, f8)),
        (live_ref_value, (a["rp"], a["rs"], a["ref_wave"], f8)),
        (plane_needs_here, (a["work"], a["st"])),
        (
            plane_apply_changes,
            (a["work"], a["prm"], a["pst"], a["lc"], a["bank"], a["kinds"], a["rp"], a["rs"], f8),
        ),
        (plane_take, (a["hdr"], a["pay"], a["work"])),
        (_mono_ns, (a["ts"],)),
        *read,
        (_now, (a["ls"], a["ts"])),
        (_wait_until, (a["ls"], a["ts"], i8, a["probe"], a["ru"], a["buf"])),
    ]
