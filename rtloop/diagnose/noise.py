"""The noise floor: the held-out RMSE a perfect twin would still show (µm).

Two estimates:

- *quiescent*: the displacement's spread while the drive rests before it first moves (a constant drive,
  and a constant load, for at least ``MIN_REST_S`` from the start of a recording, after ``SETTLE_S``),
  about a straight line
  (a drift is not noise). Taken when some recording starts with such a rest: it holds everything the
  sensor adds, coloured noise included, and no creep (nothing has moved yet);
- *high-frequency*: from the twin's held-out residual, σ = 1.4826·MAD(Δ³e)/√20 over consecutive held-out
  samples (a third difference keeps √20·σ of white noise but attenuates a smooth residual at frequency f by
  (2π·f/f_s)³: 2·10⁻³ at 100 Hz sampled at 5 kHz; the median is robust to the few large differences at
  transients) — the white part of the residual. Used when no recording starts at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.split import TraceSplit
from rtloop.telemetry.tables import Trace

FloatArray = NDArray[np.float64]

MIN_REST_S = 0.2
SETTLE_S = 0.02


@dataclass
class NoiseFloor:
    """The floor (µm), how it was estimated, and both estimates (None where not available)."""

    floor_um: float
    method: str
    quiescent_um: float | None
    high_frequency_um: float | None
    quiescent_samples: int


def initial_rest(trace: Trace) -> NDArray[np.bool_]:
    """Samples of the recording's opening rest (constant drive, and constant load within the load cell's
    noise, from the start), after ``SETTLE_S``."""
    u = trace.u_v
    span = float(np.ptp(u)) or 1.0
    moved = np.flatnonzero(np.abs(u - u[0]) > 1e-6 * span)
    end = int(moved[0]) if moved.size else len(trace)
    if trace.has_load:
        f = trace.load()
        # the load cell's own noise: the spread of its first differences (robust), over the whole record
        df = np.diff(f)
        sigma_f = 1.4826 * float(np.median(np.abs(df - np.median(df)))) / np.sqrt(2.0)
        loaded = np.flatnonzero(np.abs(f - f[0]) > 5.0 * sigma_f + 1e-9 * (float(np.ptp(f)) or 1.0))
        if loaded.size:
            end = min(end, int(loaded[0]))
    t = trace.t_s - trace.t_s[0]
    mask = np.zeros(len(trace), dtype=bool)
    if end > 0 and t[end - 1] >= MIN_REST_S:
        mask[:end] = t[:end] >= SETTLE_S
    return mask


def quiescent(traces: list[Trace]) -> tuple[float | None, int]:
    """σ of x about a line over every recording's opening rest (pooled); None without one."""
    ss, n = 0.0, 0
    for tr in traces:
        m = initial_rest(tr)
        k = int(m.sum())
        if k < 20:
            continue
        t, x = tr.t_s[m], tr.x_um[m]
        A = np.column_stack([np.ones(k), t - t.mean()])
        coef, *_ = np.linalg.lstsq(A, x, rcond=None)
        r = x - A @ coef
        ss += float(r @ r)
        n += k - 2
    return (math.sqrt(ss / n), n) if n > 0 else (None, 0)


ORDER = 3


def high_frequency(residuals: list[FloatArray], splits: list[TraceSplit]) -> float | None:
    """1.4826·MAD of the residual's third differences over consecutive held-out samples, / √20."""
    diffs = []
    for r, s in zip(residuals, splits, strict=True):
        h = s.held.astype(np.int64)
        # all ORDER + 1 samples of a difference held out
        ok = np.convolve(h, np.ones(ORDER + 1, dtype=np.int64), mode="valid") == ORDER + 1
        diffs.append(np.diff(r, n=ORDER)[ok])
    d = np.concatenate(diffs) if diffs else np.zeros(0)
    if d.size < 20:
        return None
    mad = float(np.median(np.abs(d - np.median(d))))
    return 1.4826 * mad / math.sqrt(float(math.comb(2 * ORDER, ORDER)))


def noise_floor(traces: list[Trace], residuals: list[FloatArray], splits: list[TraceSplit]) -> NoiseFloor:
    """The floor (see the module docstring): quiescent when a recording opens at rest, else
    high-frequency."""
    q, nq = quiescent(traces)
    hf = high_frequency(residuals, splits)
    if q is not None and nq >= 200:
        return NoiseFloor(q, "quiescent", q, hf, nq)
    if hf is not None:
        return NoiseFloor(hf, "high-frequency residual", q, hf, nq)
    return NoiseFloor(0.0, "none (too little data)", q, hf, nq)
