"""``rtloop bench plant``: the simulated plant's streaming tick cost and batch throughput.

    rtloop bench plant [--quick] [--json]

- streaming: ``Plant.step(u, 1 ms)`` (50 internal steps of 20 µs), median and p99 µs per tick, for the
  default rig's plant with no effect (noise, quantization, load actuator, sensor low-pass kept) and with
  every effect on; the ideal default ``PlantConfig()``; the ``sim`` driver's read + write per tick;
- baseline measured in the same run: an empty njit call with the fused kernel's signature (the numba
  dispatch floor a one-call-per-tick design cannot go below);
- batch: ``Plant.simulate`` samples per second at one internal step per sample (50 kHz) and at
  ``rtloop simulate``'s default 10 kHz (5 internal steps per sample), against a Python loop of
  ``Plant.step`` over the same signal (the streaming path) measured in the same run.

Targets (issue 3): streaming ≤ 10 µs with no effects, ≤ 20 µs with all on; batch ≥ 1e6 samples/s.
"""

from __future__ import annotations

import gc
import math
import time
from typing import Any

import numpy as np

from drivers.base import DriverContext
from rtloop.config import embedded_rig, load_rig
from rtloop.jitcache import kernel
from sim_backends.config import PlantConfig
from sim_backends.driver import SimDriver, SimSettings
from sim_backends.effects import without_effects
from sim_backends.plant import Plant
from sim_backends.virtual.plant_link import PlantRecipe

DEFAULT_RIG = embedded_rig()


@kernel
def _empty(p: np.ndarray, s: np.ndarray, u: float, q: float, dt: float) -> bool:
    return dt >= 0.0


def _stats(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1000.0
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(us.mean()),
    }


def bench_stream(plant: Plant, ticks: int) -> dict[str, float]:
    """µs per ``step(u, 1 ms)`` over a 20 Hz sine."""
    u = (50.0 - 50.0 * np.cos(2 * np.pi * 20 * np.arange(ticks) * 1e-3)).tolist()
    out = np.empty(ticks, dtype=np.int64)
    plant.reset()
    for k in range(200):  # warm-up (and compile, if the cache is cold)
        plant.step(u[k], 1e-3)
    plant.reset()
    clock = time.perf_counter_ns
    step = plant.step
    for k in range(ticks):
        t0 = clock()
        step(u[k], 1e-3)
        out[k] = clock() - t0
    return _stats(out)


def bench_dispatch(plant: Plant, ticks: int) -> dict[str, float]:
    """µs per empty njit call with the fused kernel's arguments (the floor)."""
    p, s = plant._p, plant._s
    _empty(p, s, 1.0, 0.0, 1e-3)
    out = np.empty(ticks, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(ticks):
        t0 = clock()
        _empty(p, s, 1.0, 0.0, 1e-3)
        out[k] = clock() - t0
    return _stats(out)


def bench_driver(cfg: PlantConfig, ticks: int) -> dict[str, float]:
    """µs per read() + write() of the sim driver, the clock advancing 1 ms per tick."""
    now = [0.0]
    d = SimDriver(SimSettings(), DriverContext(now=lambda: now[0], plant=PlantRecipe(cfg)))
    out = np.empty(ticks, dtype=np.int64)
    clock = time.perf_counter_ns
    with d:
        for _ in range(200):
            now[0] += 1e-3
            d.write(d.read().x_um * 0.0 + 50.0)
        for k in range(ticks):
            now[0] += 1e-3
            t0 = clock()
            m = d.read()
            d.write(50.0 + 0.1 * m.x_um)
            out[k] = clock() - t0
    return _stats(out)


def bench_batch(plant: Plant, rate_hz: float, seconds: float) -> dict[str, float]:
    """Samples per second of ``simulate`` and of a Python loop of ``step`` over the same signal."""
    n = round(seconds * rate_hz)
    t = np.arange(n) / rate_hz
    u = 50.0 - 50.0 * np.cos(2 * np.pi * 20 * t)
    plant.simulate(t[:1000], u[:1000])
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        plant.simulate(t, u)
        best = min(best, time.perf_counter() - t0)
    m = min(n, 50_000)
    uu, dd = u[:m].tolist(), np.diff(t[:m]).tolist()
    plant.reset()
    t0 = time.perf_counter()
    step = plant.step
    for k in range(1, m):
        step(uu[k - 1], dd[k - 1])
    loop = (time.perf_counter() - t0) / (m - 1)
    return {
        "samples": float(n),
        "batch_samples_per_s": n / best,
        "loop_samples_per_s": 1.0 / loop,
        "ratio_batch_over_loop": (n / best) * loop,
    }


def run(quick: bool = False) -> dict[str, Any]:
    """All figures of the plant benchmark (``quick``: fewer ticks and shorter signals, a smoke test)."""
    ticks = 2_000 if quick else 20_000
    scale = 0.1 if quick else 1.0
    bench = load_rig(DEFAULT_RIG).config.plant  # a BadInputError naming the path when it is not there
    cases = {
        "no_effects": without_effects(bench),
        "all_effects": bench,
        "ideal_default": PlantConfig(),
    }
    plants = {k: Plant(v) for k, v in cases.items()}
    gc.disable()  # the loop holds the collector off during a run too
    try:
        res: dict[str, Any] = {"dispatch_floor": bench_dispatch(plants["all_effects"], ticks)}
        for k, p in plants.items():
            res[f"stream_{k}"] = bench_stream(p, ticks)
        res["driver_all_effects"] = bench_driver(bench, ticks)
        res["driver_no_effects"] = bench_driver(cases["no_effects"], ticks)
        for k in ("ideal_default", "no_effects", "all_effects"):
            res[f"batch_{k}_50khz"] = bench_batch(plants[k], 50_000.0, 4.0 * scale)
            res[f"batch_{k}_10khz"] = bench_batch(plants[k], 10_000.0, 10.0 * scale)
    finally:
        gc.enable()
    floor = res["dispatch_floor"]["median_us"]
    for k in ("no_effects", "all_effects", "ideal_default"):
        res[f"stream_{k}"]["ratio_to_dispatch_floor"] = res[f"stream_{k}"]["median_us"] / floor
    res["config"] = {"internal_step_s": bench.internal_step_s, "tick_s": 1e-3, "ticks": ticks}
    return res


def format_text(res: dict[str, Any]) -> str:
    """The figures for people."""
    c = res["config"]
    lines = [
        f"plant benchmark ({c['ticks']} ticks of 1 ms, internal step {c['internal_step_s'] * 1e6:g} µs)",
        f"  {'streaming':32s} {'median µs':>10s} {'p99 µs':>10s} {'× floor':>8s}",
    ]
    for k in ("no_effects", "all_effects", "ideal_default"):
        r = res[f"stream_{k}"]
        ratio = r["ratio_to_dispatch_floor"]
        lines.append(f"  {'step, ' + k:32s} {r['median_us']:10.2f} {r['p99_us']:10.2f} {ratio:8.1f}")
    for k in ("driver_no_effects", "driver_all_effects"):
        r = res[k]
        lines.append(f"  {'sim read+write, ' + k[7:]:32s} {r['median_us']:10.2f} {r['p99_us']:10.2f}")
    r = res["dispatch_floor"]
    lines.append(f"  {'empty njit call (floor)':32s} {r['median_us']:10.2f} {r['p99_us']:10.2f}")
    lines.append(f"  {'batch':32s} {'samples/s':>12s} {'step loop/s':>12s} {'ratio':>8s}")
    for k in ("ideal_default", "no_effects", "all_effects"):
        for rate in ("50khz", "10khz"):
            r = res[f"batch_{k}_{rate}"]
            lines.append(
                f"  {k + ' @ ' + rate:32s} {r['batch_samples_per_s']:12.3g} {r['loop_samples_per_s']:12.3g} "
                f"{r['ratio_batch_over_loop']:8.1f}"
            )
    return "\n".join(lines)
