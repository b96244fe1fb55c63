"""``rtloop bench hysteresis``: streaming CRPI step cost, batch throughput against a plain numpy loop,
identification time on 10⁶ samples, and what the JIT compiler costs at start-up."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from rtloop.hysteresis import CouplingNetwork, DeadZoneOutput, HysteresisModel, RateDependentPI
from rtloop.hysteresis.kernels import play_batch
from rtloop.identify.fit import FitOptions, identify
from rtloop.identify.thresholds import thresholds
from rtloop.telemetry.tables import Trace


def benchmark_crpi(n_operators: int = 10, hidden: int = 8, seed: int = 0) -> HysteresisModel:
    """A full CRPI (rate-dependent H1 with S, H2, Λ) of the size the issue names."""
    rng = np.random.default_rng(seed)
    r1 = np.arange(n_operators) / n_operators * 100.0
    b1 = np.r_[0.2, rng.uniform(0.0, 0.03, n_operators - 1)]
    h1 = RateDependentPI(r1, b1, rng.uniform(-1e-7, 1e-7, n_operators), 0.0, 5e-4, (-3e4, 3e4))
    r2 = np.arange(6) / 6 * 50.0
    h2 = RateDependentPI(r2, -rng.uniform(0.001, 0.01, 6), np.zeros(6), 0.0, 5e-4, (-1e4, 1e4))
    net = CouplingNetwork(
        rng.normal(0, 1, hidden),
        rng.normal(0, 1, hidden),
        rng.normal(0, 0.5, hidden),
        rng.normal(0, 0.3, hidden),
        0.0,
        50.0,
        30.0,
        0.0,
        30.0,
        0.3,
    )
    S = DeadZoneOutput(np.array([-5.0, 4.0, 12.0]), np.array([0.9, 1.0, 1.1, 1.3]))
    return HysteresisModel("crpi", h1, S, h2, net, -1.0)


def _per_call_us(fn: Any, args_seq: list[tuple[float, float, float]], rounds: int = 5) -> dict[str, float]:
    """Median (over rounds) of the mean per-call time, and the p99 of individually timed calls (µs)."""
    means = []
    singles: list[int] = []
    clock = time.perf_counter_ns
    for _ in range(rounds):
        t0 = clock()
        for a in args_seq:
            fn(*a)
        means.append((clock() - t0) / len(args_seq) / 1e3)
        for a in args_seq[:5000]:
            s = clock()
            fn(*a)
            singles.append(clock() - s)
    arr = np.asarray(singles, dtype=float) / 1e3
    return {"median_us": statistics.median(means), "p99_us": float(np.percentile(arr, 99))}


def _numpy_loop(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The baseline: the play operators (1) advanced per sample with numpy vector operations."""
    y = np.zeros_like(r)
    out = np.empty((v.size, r.size))
    for i, x in enumerate(v):
        y = np.maximum(x - r, np.minimum(x + r, y))
        out[i] = y
    return out


def _jit_start_s(cold: bool) -> float:
    """Seconds for a fresh interpreter to import rtloop.hysteresis and run one forward+inverse step
    (cold: empty numba cache, everything compiled; warm: the cache written by a previous run)."""
    code = (
        "import time; t0 = time.perf_counter();"
        "from rtloop.bench.hysteresis import benchmark_crpi;"
        "m = benchmark_crpi(); inv = m.inverse(); m.step(1.0, 0.0, 1e-4); inv.step(1.0, 0.0, 1e-4);"
        "m.simulate([0.0, 1e-4], [0.0, 1.0]);"
        "print(time.perf_counter() - t0)"
    )
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ)
        env["NUMBA_CACHE_DIR"] = cache
        runs = 2 if not cold else 1
        out = ""
        for _ in range(runs):  # warm: the first run fills the cache, the second is timed
            out = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
            ).stdout
        return float(out.strip().splitlines()[-1])


def run(samples_identify: int = 1_000_000, quick: bool = False) -> dict[str, Any]:
    """All figures of the hysteresis benchmark."""
    model = benchmark_crpi()
    inv = model.inverse()
    rng = np.random.default_rng(1)
    n_calls = 5_000 if quick else 50_000
    u_seq = [(float(50 + 40 * np.sin(i / 50.0)), float(10 * np.sin(i / 70.0)), 1e-4) for i in range(n_calls)]
    z_seq = [(float(5 + 4 * np.sin(i / 50.0)), float(10 * np.sin(i / 70.0)), 1e-4) for i in range(n_calls)]
    fwd = _per_call_us(model.step, u_seq)
    invr = _per_call_us(inv.step, z_seq)

    # batch: operator-samples per second, numba kernel against a plain numpy loop, same run
    r = np.arange(16) / 16 * 100.0
    v_long = 100 * np.sin(np.linspace(0, 200 * np.pi, 200_000 if quick else 1_000_000))
    play_batch(r, np.zeros(16), v_long[:10])  # compiled already; make sure
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        play_batch(r, np.zeros(16), v_long)
        times.append(time.perf_counter() - t0)
    batch_rate = v_long.size * r.size / statistics.median(times)
    v_short = v_long[: 20_000 if quick else 100_000]
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        _numpy_loop(r, v_short)
        times.append(time.perf_counter() - t0)
    numpy_rate = v_short.size * r.size / statistics.median(times)

    # identification of a 16-operator RDPI on 10⁶ samples
    n_id = 100_000 if quick else samples_identify
    t = np.arange(n_id, dtype=np.float64) * 2e-4
    u = 50 + 45 * np.sin(2 * np.pi * 5 * t) * np.sin(2 * np.pi * 0.1 * t) + 4 * np.sin(2 * np.pi * 60 * t)
    rr = thresholds(u, 16)
    truth = HysteresisModel(
        "rdpi",
        RateDependentPI(
            rr, np.r_[0.25, np.full(15, 0.01)], np.r_[1e-6, np.zeros(15)], float(u[0]), 5e-4, (-3e4, 3e4)
        ),
    )
    x = truth.simulate(t, u) + rng.normal(0, 0.01, n_id)
    u = np.asarray(u, dtype=np.float64)
    t0 = time.perf_counter()
    res = identify([Trace(t, u, x, None, "synthetic")], None, FitOptions(kind="rdpi", n_operators=16))
    identify_s = time.perf_counter() - t0

    return {
        "crpi": {"operators": 10, "hidden": 8, "load_operators": 6},
        "forward_us": fwd,
        "inverse_us": invr,
        "forward_plus_inverse_us": fwd["median_us"] + invr["median_us"],
        "batch_operator_samples_per_s": batch_rate,
        "numpy_loop_operator_samples_per_s": numpy_rate,
        "batch_speedup": batch_rate / numpy_rate,
        "identify_rdpi16_samples": n_id,
        "identify_rdpi16_s": identify_s,
        "identify_rdpi16_rmse_um": res.metrics["rmse_um"],
        "identify_stages_s": res.stages,
        "jit_cold_start_s": _jit_start_s(cold=True),
        "jit_warm_start_s": _jit_start_s(cold=False),
    }


def format_text(r: dict[str, Any]) -> str:
    """The figures for people."""
    return "\n".join(
        [
            "hysteresis benchmark (medians over rounds)",
            "  streaming CRPI (10 operators, 8 hidden, 6 load operators), per sample through Python:",
            f"    forward  {r['forward_us']['median_us']:.2f} µs (p99 {r['forward_us']['p99_us']:.2f})",
            f"    inverse  {r['inverse_us']['median_us']:.2f} µs (p99 {r['inverse_us']['p99_us']:.2f})",
            f"    forward + inverse {r['forward_plus_inverse_us']:.2f} µs",
            f"  batch play operators: {r['batch_operator_samples_per_s']:.3g} operator-samples/s, "
            f"numpy per-sample loop {r['numpy_loop_operator_samples_per_s']:.3g} → {r['batch_speedup']:.0f}×",
            f"  identify 16-operator RDPI on {r['identify_rdpi16_samples']} samples: "
            f"{r['identify_rdpi16_s']:.2f} s (RMSE {r['identify_rdpi16_rmse_um']:.4f} µm, noise 0.01 µm)",
            "  JIT start-up (fresh interpreter, import + first steps): "
            f"cold cache {r['jit_cold_start_s']:.1f} s, warm cache {r['jit_warm_start_s']:.1f} s",
        ]
    )
