"""Jitter histograms against numpy on known data; the clocks' deadline arithmetic."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtloop.runtime.clock import RealtimeClock, VirtualClock, make_clock
from rtloop.runtime.jitter import N_BINS, JitterMonitor, bin_bounds, bin_index, percentile_ns


@settings(deadline=None)
@given(st.integers(0, 2**46))
def test_every_value_falls_in_its_bin(v: int) -> None:
    lo, width = bin_bounds()
    i = bin_index(v)
    assert lo[i] <= v < lo[i] + width[i]
    assert width[i] <= max(1, v // 128)  # relative resolution 1/128


def test_bins_tile_the_line() -> None:
    lo, width = bin_bounds()
    assert lo[0] == 0 and np.all(lo[1:] == lo[:-1] + width[:-1])
    assert bin_index(-5) == 0 and bin_index(2**60) == N_BINS - 1


@pytest.mark.parametrize("dist", ["lognormal", "uniform", "bimodal", "constant"])
def test_percentiles_match_numpy(dist: str) -> None:
    rng = np.random.default_rng(7)
    n = 200_000
    if dist == "lognormal":
        v = rng.lognormal(np.log(20_000), 0.6, n)  # ~20 µs with a long tail
    elif dist == "uniform":
        v = rng.uniform(0, 1e6, n)
    elif dist == "bimodal":
        v = np.where(rng.random(n) < 0.995, rng.normal(5_000, 300, n), rng.normal(400_000, 5_000, n))
    else:
        v = np.full(n, 12_345.0)
    v = np.maximum(v, 0).astype(np.int64)
    jm = JitterMonitor()
    for x in v:
        jm.observe(int(x), 0, int(x), False)
    got = jm.channel("latency")
    for key, q in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        want = np.percentile(v, q, method="inverted_cdf") * 1e-3
        assert got[key] == pytest.approx(want, rel=1 / 128, abs=1e-3)
    assert got["max"] == pytest.approx(v.max() * 1e-3)
    assert got["mean"] == pytest.approx(v.mean() * 1e-3)
    assert jm.channel("compute") == got


def test_period_error_skips_first_tick_and_takes_magnitude() -> None:
    jm = JitterMonitor()
    for e in (999_999, -3_000, 3_000, -3_000):
        jm.observe(0, e, 0, False)
    pe = jm.channel("period_error")
    assert pe["max"] == pytest.approx(3.0) and pe["p50"] == pytest.approx(3.0, rel=1 / 128)
    assert jm.ticks == 4


def test_overruns_counted_and_reset() -> None:
    jm = JitterMonitor()
    for k in range(10):
        jm.observe(100, 0, 100, k % 3 == 0)
    assert jm.overruns == 4 and jm.summary()["overruns"] == 4
    jm.reset()
    assert jm.ticks == 0 and np.isnan(jm.channel("latency")["p50"])


def test_empty_percentile_is_nan() -> None:
    assert np.isnan(percentile_ns(np.zeros(N_BINS, dtype=np.int64), 0.5, 0, 0))


def test_virtual_clock_jumps_to_deadlines() -> None:
    c = VirtualClock()
    c.start()
    assert c.wait_until(1_000_000) == 1_000_000
    c.advance(0.0025)
    assert c.now_ns() == 3_500_000
    # a deadline in the past returns at once, without going back in time
    assert c.wait_until(2_000_000) == 3_500_000
    assert c.now_s() == pytest.approx(3.5e-3)


def test_realtime_clock_never_wakes_before_the_deadline() -> None:
    c = RealtimeClock(spin_s=1e-4, min_sleep_s=1e-5)
    c.start()
    deadline = 0
    for _ in range(50):
        deadline += 200_000  # 0.2 ms
        woke = c.wait_until(deadline)
        assert woke >= deadline
    # a late tick still returns (after its minimum sleep), at or after the past deadline
    assert c.wait_until(deadline) >= deadline


def test_make_clock() -> None:
    assert make_clock("virtual").virtual
    assert not make_clock("realtime").virtual
    with pytest.raises(ValueError):
        make_clock("sundial")
