"""Real-time settings of the loop thread, each from ``[loop]``, each undone when the run ends.

- ``sched_fifo_priority`` > 0: SCHED_FIFO at that priority (needs CAP_SYS_NICE or an rtprio limit);
- ``cpu_affinity``: pin the loop thread to these CPUs (and its helper threads to the others);
- ``mlockall``: lock all current and future pages in memory (no page faults on the tick);
- ``gc_freeze``: ``gc.freeze()`` + ``gc.disable()``, so no collection pauses the tick.

Always, for the realtime clock: the thread's timer slack is set to 1 ns (``PR_SET_TIMERSLACK``; the
default of 50 µs would make every sleep wake up to 50 µs late), and the interpreter's thread switch
interval is shortened so that the loop gets the GIL back quickly from the recorder's writer thread.

The GIL is the loop's one shared resource with its helper threads (recorder writer, status). A helper
that holds the GIL and is then preempted by an ordinary process would stall the FIFO loop for a whole
scheduler time slice (milliseconds): priority inversion. So when SCHED_FIFO is granted, the helper
threads (``helper_tids``) get SCHED_FIFO too, at a lower priority: nothing but a higher-priority thread
can preempt them while they hold the GIL, and the loop still preempts them.

When the system refuses a setting the run goes on without it: :meth:`RealtimeSettings.apply` returns one
warning line per refusal (the daemon prints each on stderr and puts it in the run summary). Apply these
in the loop thread after the helper threads are started: threads inherit the scheduling policy.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import sys
from pathlib import Path
from typing import Any

_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")

# GIL hand-off: a thread waiting for the GIL asks the holder to drop it after this long (s); 5 ms by
# default, which would be a 5 ms wake latency whenever the writer thread holds the GIL at a deadline.
SWITCH_INTERVAL_S = 1e-4


def switch_interval_for(spin_s: float) -> float:
    """The switch interval for a loop that spins ``spin_s`` (holding the GIL) before each tick: longer
    than the spin plus a tick, so a helper waiting for the GIL does not force the loop to drop it in the
    middle of its spin (it gets it when the loop sleeps), short enough that a helper holding the GIL at
    a deadline gives it up quickly. At least 100 µs, at most 5 ms."""
    return min(max(SWITCH_INTERVAL_S, spin_s + 5e-5), 5e-3)


def _libc() -> Any:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def _errno_text() -> str:
    err = ctypes.get_errno()
    return os.strerror(err) if err else "refused"


class RealtimeSettings:
    """Applies the ``[loop]`` real-time settings to the calling thread and restores them afterwards."""

    def __init__(
        self,
        sched_fifo_priority: int = 0,
        cpu_affinity: list[int] | None = None,
        mlockall: bool = False,
        gc_freeze: bool = True,
        timer_slack: bool = True,
        switch_interval_s: float | None = SWITCH_INTERVAL_S,
        helper_tids: list[int] | None = None,
    ) -> None:
        self.sched_fifo_priority = int(sched_fifo_priority)
        self.cpu_affinity = list(cpu_affinity or [])
        self.mlockall = bool(mlockall)
        self.gc_freeze = bool(gc_freeze)
        self.timer_slack = bool(timer_slack)
        self.switch_interval_s = switch_interval_s
        self.helper_tids = [t for t in (helper_tids or []) if t]
        self.applied: dict[str, Any] = {}
        self.warnings: list[str] = []
        self._undo: list[Any] = []

    # ----------------------------------------------------------------------------------------- apply
    def apply(self) -> list[str]:
        """Apply every setting; return the warnings (one line each) for those the system refused."""
        if self.sched_fifo_priority > 0:
            self._apply_fifo()
        if self.cpu_affinity:
            self._apply_affinity()
        if self.mlockall:
            self._apply_mlockall()
        if self.gc_freeze:
            was_enabled = gc.isenabled()
            # the young generations only: a full collection walks every object numba and pydantic made
            # (30 ms of a 1 s run's start-up); what garbage the oldest holds stays frozen till the end
            gc.collect(1)
            gc.freeze()
            gc.disable()
            self.applied["gc"] = "frozen"

            def undo_gc() -> None:
                gc.unfreeze()
                if was_enabled:
                    gc.enable()

            self._undo.append(undo_gc)
        if self.timer_slack:
            self._apply_timer_slack()
        if self.switch_interval_s is not None:
            old = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
            self._undo.append(lambda: sys.setswitchinterval(old))
        return self.warnings

    def _warn(self, text: str) -> None:
        self.warnings.append(text)

    def _apply_fifo(self) -> None:
        prio = self.sched_fifo_priority
        if not hasattr(os, "sched_setscheduler"):
            self._warn(f"SCHED_FIFO priority {prio} not available on this system; running at normal priority")
            return
        try:
            old_policy = os.sched_getscheduler(0)
            old_param = os.sched_getparam(0)
            lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
            if not lo <= prio <= hi:
                self._warn(f"SCHED_FIFO priority {prio} outside {lo}..{hi}; running at normal priority")
                return
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except OSError as exc:
            self._warn(
                f"SCHED_FIFO priority {prio} refused ({exc.strerror or exc}); running at normal priority "
                "(needs CAP_SYS_NICE or an rtprio limit)"
            )
            return
        self.applied["sched_fifo_priority"] = prio
        self._undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
        helper_prio = max(lo, prio - 10)
        lifted = []
        for tid in self.helper_tids:
            try:
                old_h = (os.sched_getscheduler(tid), os.sched_getparam(tid))
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(helper_prio))
            except OSError:
                continue  # the thread has ended, or the system refused: the loop's own policy stands
            lifted.append(tid)
            self._undo.append(lambda tid=tid, old_h=old_h: os.sched_setscheduler(tid, *old_h))
        if lifted:
            self.applied["helper_fifo_priority"] = helper_prio
        try:
            runtime_us = int(_RT_RUNTIME.read_text().strip())
        except (OSError, ValueError):
            runtime_us = None
        if runtime_us == -1:
            # the loop sleeps every tick, so it cannot starve the kernel; say so anyway: nothing else guards
            self._warn(
                "RT throttling is off (sched_rt_runtime_us = -1): a stuck FIFO thread would hang the CPU"
            )

    def _apply_affinity(self) -> None:
        cpus = set(self.cpu_affinity)
        try:
            allowed = os.sched_getaffinity(0)
        except OSError as exc:
            self._warn(f"CPU affinity unavailable ({exc.strerror or exc}); not pinned")
            return
        n = os.cpu_count() or 0
        missing = sorted(c for c in cpus if c < 0 or c >= n)
        if missing:
            self._warn(f"cpu_affinity names CPU {missing[0]}, this machine has CPUs 0..{n - 1}; not pinned")
            return
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as exc:
            self._warn(f"CPU affinity {sorted(cpus)} refused ({exc.strerror or exc}); not pinned")
            return
        self.applied["cpu_affinity"] = sorted(cpus)
        self._undo.append(lambda: os.sched_setaffinity(0, allowed))
        # the helper threads (recorder, status, control endpoint) go to the other CPUs: they never take
        # the loop's CPU while it sleeps, so waking the loop is never a context switch away from them
        others = set(allowed) - cpus
        if not others:
            return
        moved = []
        for tid in self.helper_tids:
            try:
                old = os.sched_getaffinity(tid)
                os.sched_setaffinity(tid, others)
            except OSError:
                continue  # the thread has ended, or the system refused: it may share the loop's CPU
            moved.append(tid)
            self._undo.append(lambda tid=tid, old=old: os.sched_setaffinity(tid, old))
        if moved:
            self.applied["helper_cpu_affinity"] = sorted(others)

    def _apply_mlockall(self) -> None:
        try:
            libc = _libc()
        except OSError as exc:
            self._warn(f"mlockall unavailable ({exc}); memory not locked")
            return
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            self._warn(
                f"mlockall refused ({_errno_text()}); memory not locked (needs CAP_IPC_LOCK or memlock)"
            )
            return
        self.applied["mlockall"] = True
        self._undo.append(libc.munlockall)

    def _apply_timer_slack(self) -> None:
        try:
            libc = _libc()
            old = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
            if old < 0 or libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
                return  # not Linux or refused: sleeps wake up to the default slack late; the spin absorbs it
        except (OSError, AttributeError):
            return
        self.applied["timer_slack_ns"] = 1
        self._undo.append(lambda: libc.prctl(_PR_SET_TIMERSLACK, old, 0, 0, 0))

    # ----------------------------------------------------------------------------------------- restore
    def restore(self) -> None:
        """Undo every applied setting, last first; idempotent."""
        while self._undo:
            undo = self._undo.pop()
            with contextlib.suppress(OSError):  # nothing useful to do about a failed undo at the end
                undo()

    def __enter__(self) -> RealtimeSettings:
        self.apply()
        return self

    def __exit__(self, *exc: object) -> None:
        self.restore()
