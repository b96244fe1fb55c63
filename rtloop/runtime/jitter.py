"""The jitter monitor: wake latency, period error and compute time of every tick, in fixed-bin histograms.

Each channel is a log-linear histogram over integer nanoseconds (the layout of HdrHistogram): values
below 128 ns have a bin each, and every power of two above is split into 128 bins, so a bin is never
wider than 1/128 (0.8 %) of the values in it, from 1 ns to 2^47 ns (39 h) in 5 376 bins. Recording a
value is O(1) integer arithmetic into a preallocated array, one numba call per tick for all channels; the
percentiles (nearest rank) are read off the cumulative counts at summary and status time, exact to the
bin width and clipped to the exact minimum and maximum.

Channels: ``latency`` = wake time − deadline; ``period_error`` = |interval between wakes − period|;
``compute`` = the time the tick spent in the controller, the safety filter and the recorder.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.jitcache import kernel

SUB_BITS = 7
SUB = 1 << SUB_BITS
MAX_SHIFT = 40
N_BINS = (MAX_SHIFT + 2) * SUB

CHANNELS = ("latency", "period_error", "compute")
LATENCY, PERIOD_ERROR, COMPUTE = 0, 1, 2

# stats columns per channel: count, sum (ns), min (ns), max (ns)
_COUNT, _SUM, _MIN, _MAX = 0, 1, 2, 3
# counters
_OVERRUNS, _TICKS, _SKIPPED = 0, 1, 2


@kernel
def bin_index(v: int) -> int:
    """Bin of the value ``v`` ns (negative values count as 0)."""
    if v < SUB:
        return v if v > 0 else 0
    shift = 0
    m = v >> SUB_BITS
    while m > 1:
        m >>= 1
        shift += 1
    if shift > MAX_SHIFT:
        return N_BINS - 1
    return shift * SUB + (v >> shift)


def bin_bounds() -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Lower edge and width (ns) of every bin."""
    idx = np.arange(N_BINS, dtype=np.int64)
    shift = np.maximum(idx // SUB - 1, 0)
    mant = np.where(idx < 2 * SUB, idx, idx - shift * SUB)
    lo = np.where(idx < 2 * SUB, idx, mant << shift)
    width = np.where(idx < 2 * SUB, 1, np.int64(1) << shift)
    return lo.astype(np.int64), width.astype(np.int64)


@kernel
def _record(hist: Any, stats: Any, ch: int, v: int) -> None:
    if v < 0:
        v = 0
    hist[ch, bin_index(v)] += 1
    stats[ch, _COUNT] += 1
    stats[ch, _SUM] += v
    if stats[ch, _COUNT] == 1 or v < stats[ch, _MIN]:
        stats[ch, _MIN] = v
    if v > stats[ch, _MAX]:
        stats[ch, _MAX] = v


@kernel
def _observe(
    hist: Any, stats: Any, counters: Any, latency_ns: int, period_error_ns: int, compute_ns: int, overrun: int
) -> None:
    # channels as int(np.int64(...)), not literals: numba would compile _record once per literal channel
    _record(hist, stats, int(np.int64(0)), latency_ns)
    if counters[_TICKS] > 0:  # the first tick has no previous wake to measure a period against
        _record(hist, stats, int(np.int64(1)), period_error_ns if period_error_ns >= 0 else -period_error_ns)
    _record(hist, stats, int(np.int64(2)), compute_ns)
    counters[_TICKS] += 1
    if overrun:
        counters[_OVERRUNS] += 1


_LO, _WIDTH = bin_bounds()


def percentile_ns(hist: NDArray[np.int64], q: float, vmin: int, vmax: int) -> float:
    """The ``q``-quantile (0..1, nearest rank) of a histogram, in ns: the middle of its bin, clipped to
    [vmin, vmax]; nan for an empty histogram."""
    n = int(hist.sum())
    if n == 0:
        return float("nan")
    rank = max(1, int(np.ceil(q * n)))
    i = int(np.searchsorted(np.cumsum(hist), rank))
    mid = _LO[i] + (_WIDTH[i] - 1) / 2.0
    return float(min(max(mid, vmin), vmax))


class JitterMonitor:
    """Histograms of latency, period error and compute time; overrun and tick counts. ``observe`` is the
    per-tick call (no allocation); ``summary`` and ``channel`` read it (any thread, any time)."""

    def __init__(self) -> None:
        self.hist = np.zeros((len(CHANNELS), N_BINS), dtype=np.int64)
        self.stats = np.zeros((len(CHANNELS), 4), dtype=np.int64)
        self.counters = np.zeros(3, dtype=np.int64)

    def observe(self, latency_ns: int, period_error_ns: int, compute_ns: int, overrun: bool) -> None:
        """One tick: wake latency, signed period error and compute time (ns), and whether it overran."""
        _observe(self.hist, self.stats, self.counters, latency_ns, period_error_ns, compute_ns, overrun)

    def skip(self, missed: int) -> None:
        """``missed`` deadlines were skipped after an overrun (called on the rare late tick only)."""
        self.counters[_SKIPPED] += missed

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel before the run."""
        _observe(self.hist.copy(), self.stats.copy(), self.counters.copy(), 1, 1, 1, True)

    def reset(self) -> None:
        """Forget everything observed so far."""
        self.hist[:] = 0
        self.stats[:] = 0
        self.counters[:] = 0

    @property
    def ticks(self) -> int:
        """Ticks observed."""
        return int(self.counters[_TICKS])

    @property
    def overruns(self) -> int:
        """Ticks that ended after the next deadline."""
        return int(self.counters[_OVERRUNS])

    @property
    def skipped(self) -> int:
        """Deadlines skipped after overruns (policy ``skip``): ticks that never ran."""
        return int(self.counters[_SKIPPED])

    def channel(self, name: str) -> dict[str, float]:
        """``p50``, ``p99``, ``p999``, ``max``, ``mean`` of one channel in µs (nan when empty)."""
        ch = CHANNELS.index(name)
        hist = self.hist[ch].copy()  # a consistent copy while the loop keeps counting
        st = self.stats[ch].copy()
        vmin, vmax = int(st[_MIN]), int(st[_MAX])
        count = int(st[_COUNT])
        out = {
            "p50": percentile_ns(hist, 0.50, vmin, vmax),
            "p99": percentile_ns(hist, 0.99, vmin, vmax),
            "p999": percentile_ns(hist, 0.999, vmin, vmax),
            "max": float(vmax) if count else float("nan"),
            "mean": float(st[_SUM]) / count if count else float("nan"),
        }
        return {k: v * 1e-3 for k, v in out.items()}

    def summary(self) -> dict[str, Any]:
        """``latency_us``, ``period_error_us``, ``compute_us`` (each p50/p99/p999/max/mean), ``overruns``."""
        return {
            "latency_us": self.channel("latency"),
            "period_error_us": self.channel("period_error"),
            "compute_us": self.channel("compute"),
            "overruns": self.overruns,
        }

    def histogram_us(self, name: str) -> dict[str, list[float]]:
        """The non-empty bins of one channel: lower edges (µs), widths (µs), counts (for reports)."""
        ch = CHANNELS.index(name)
        nz = np.flatnonzero(self.hist[ch])
        return {
            "lo_us": (_LO[nz] * 1e-3).tolist(),
            "width_us": (_WIDTH[nz] * 1e-3).tolist(),
            "count": self.hist[ch, nz].tolist(),
        }
