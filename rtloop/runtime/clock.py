"""Clocks of the fixed-rate loop: absolute deadlines in integer nanoseconds since the clock started.

The loop asks a clock to wake it at an absolute deadline (``wait_until``) and reads the time with
``now_ns``. Deadlines are multiples of the period from the start, never "now + period", so the schedule
does not drift with the time each tick takes.

- :class:`RealtimeClock`: ``time.monotonic_ns``; sleeps most of the way to a deadline and spins the last
  ``spin_s``, because a sleep wakes late by the kernel's timer slack and scheduling latency (tens of µs)
  while a spin on the monotonic clock lands within a fraction of a µs. It always really sleeps at least
  ``min_sleep_s`` per tick, even when late, so that a SCHED_FIFO loop lets the kernel and the other
  threads run every period (a FIFO thread that never sleeps is throttled by
  ``/proc/sys/kernel/sched_rt_runtime_us`` and then stalls for tens of milliseconds).
- :class:`VirtualClock`: jumps to each deadline at once, for fast deterministic runs; ``advance`` lets a
  test make a tick "take" time, so overruns can be produced on purpose.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod


class Clock(ABC):
    """Time since ``start()`` in nanoseconds; ``wait_until`` returns when the deadline is reached."""

    virtual: bool = False

    @abstractmethod
    def start(self) -> None:
        """Set the origin: ``now_ns()`` is 0 here."""

    @abstractmethod
    def now_ns(self) -> int:
        """Nanoseconds since ``start()``."""

    def now_s(self) -> float:
        """Seconds since ``start()`` (what drivers get as ``DriverContext.now``)."""
        return self.now_ns() * 1e-9

    @abstractmethod
    def wait_until(self, deadline_ns: int) -> int:
        """Block until ``deadline_ns`` (ns since start) and return the time of waking (ns since start)."""


class RealtimeClock(Clock):
    """The monotonic clock: sleep until ``spin_s`` before the deadline, then spin to it."""

    def __init__(self, spin_s: float = 2e-4, min_sleep_s: float = 1e-5) -> None:
        if spin_s < 0 or min_sleep_s < 0:
            raise ValueError("spin_s and min_sleep_s must be >= 0")
        self.spin_ns = round(spin_s * 1e9)
        self.min_sleep_s = float(min_sleep_s)
        self._min_sleep_ns = round(min_sleep_s * 1e9)
        self._origin = time.monotonic_ns()

    def start(self) -> None:
        self._origin = time.monotonic_ns()

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._origin

    def now_s(self) -> float:
        return (time.monotonic_ns() - self._origin) * 1e-9

    def wait_until(self, deadline_ns: int) -> int:
        mono = time.monotonic_ns
        target = deadline_ns + self._origin
        sleep_ns = target - self.spin_ns - mono()
        # a real sleep every tick, even a late one: the kernel and the writer thread get the CPU
        time.sleep((sleep_ns if sleep_ns > self._min_sleep_ns else self._min_sleep_ns) * 1e-9)
        now = mono()
        while now < target:
            now = mono()
        return now - self._origin


class VirtualClock(Clock):
    """A clock that jumps to each deadline at once; ``advance`` moves it forward by hand (tests)."""

    virtual = True

    def __init__(self) -> None:
        self._now_ns = 0

    def start(self) -> None:
        self._now_ns = 0

    def now_ns(self) -> int:
        return self._now_ns

    def now_s(self) -> float:
        return self._now_ns * 1e-9

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` of virtual time pass (a tick that takes time, a slow device)."""
        self._now_ns += round(seconds * 1e9)

    def wait_until(self, deadline_ns: int) -> int:
        if deadline_ns > self._now_ns:
            self._now_ns = deadline_ns
        return self._now_ns


def make_clock(kind: str, spin_s: float = 2e-4, min_sleep_s: float = 1e-5) -> Clock:
    """The clock a ``[loop] clock`` setting names: ``realtime`` or ``virtual``."""
    if kind == "virtual":
        return VirtualClock()
    if kind == "realtime":
        return RealtimeClock(spin_s, min_sleep_s)
    raise ValueError(f"unknown clock {kind!r}; expected realtime or virtual")
