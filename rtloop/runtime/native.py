"""What compiled code needs of libc, and numba cache hygiene, for ``rtloop.runtime.compiled``.

The clock: ``clock_gettime`` and ``clock_nanosleep`` on CLOCK_MONOTONIC (what ``time.monotonic_ns`` and
``time.sleep`` call), as numba external functions, found by symbol name when a kernel is linked, so
kernels that call them are cached like any other (a ctypes function pointer would not be). The probe of
``rtloop bench loop`` (``rtloop.bench.breakdown``): the thread's schedstat through ``pread`` and
``getrusage(RUSAGE_THREAD)``, parsed without allocating.
"""

from __future__ import annotations

import os
from typing import Any

from numba import types

from rtloop.jitcache import kernel

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_RUSAGE_THREAD = 1
_RU_MINFLT, _RU_MAJFLT, _RU_NVCSW, _RU_NIVCSW = 8, 9, 16, 17  # longs in struct rusage (x86-64 Linux)
_getrusage: Any = types.ExternalFunction("getrusage", types.int32(types.int32, types.voidptr))
_pread: Any = types.ExternalFunction(
    "pread", types.int64(types.int32, types.voidptr, types.int64, types.int64)
)
_clock_gettime: Any = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))
_clock_nanosleep: Any = types.ExternalFunction(
    "clock_nanosleep", types.int32(types.int32, types.int32, types.voidptr, types.voidptr)
)


@kernel(nogil=True, internal=True)
def _mono_ns(ts: Any) -> int:
    _clock_gettime(_CLOCK_MONOTONIC, ts.ctypes)
    return ts[0] * 1_000_000_000 + ts[1]


@kernel(nogil=True, internal=True)
def _sleep_until_ns(t_ns: int, ts: Any) -> None:
    ts[2] = t_ns // 1_000_000_000
    ts[3] = t_ns % 1_000_000_000
    while _clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ts[2:].ctypes, ts[2:].ctypes) != 0:
        pass  # EINTR: sleep on to the same absolute time


@kernel(nogil=True, internal=True)
def _probe_stats(fd: int, row: Any, ru: Any, buf: Any) -> None:
    """The thread's run time and run-queue wait (schedstat), page faults and context switches
    (getrusage): the probe of ``rtloop.bench.breakdown``, columns run, wait, faults, csw."""
    n = _pread(fd, buf.ctypes, buf.shape[0], 0)
    j = 0
    v = 0
    digits = False
    for i in range(n):  # "run_ns wait_ns slices": the first two numbers, no allocation
        c = buf[i]
        if c >= 48 and c <= 57:
            v = v * 10 + (c - 48)
            digits = True
        elif digits:
            row[4 + j] = v
            j += 1
            v = 0
            digits = False
            if j == 2:
                break
    _getrusage(_RUSAGE_THREAD, ru.ctypes)
    row[6] = ru[_RU_MINFLT] + ru[_RU_MAJFLT]
    row[7] = ru[_RU_NVCSW] * 1_000_000 + ru[_RU_NIVCSW]


def drop_stale_cache(dispatcher: Any, modules: tuple[Any, ...]) -> bool:
    """Empty ``dispatcher``'s numba cache when a module whose kernels it contains has a newer source
    file than the cache's index. numba checks only the function's own file, and the compiled tick
    contains the plant's, the controller's, the supervisor's and the recorder's kernels: after an edit
    (or an upgrade) of one of those, the cached tick would run the old code. True when it was emptied."""
    try:
        index = dispatcher._cache._cache_file._index_path
        if not os.path.exists(index):
            return False
        t_index = os.path.getmtime(index)
        if any(os.path.getmtime(m.__file__) > t_index for m in modules):
            dispatcher._cache.flush()
            return True
    except (AttributeError, OSError, TypeError):
        pass  # a numba without these internals: its own check stands
    return False
