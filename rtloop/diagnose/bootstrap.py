"""How sure: intervals for the chosen effects' parameters and for what each of them closed, by block
bootstrap over the held-out chunks (:mod:`rtloop.diagnose.split`: about 0.1 s each, long enough to keep the
residual's correlation within a resampled unit).

Parameters: at the fitted twin, the prediction's Jacobian on the held-out samples with respect to every
parameter of the fit together — the chosen effects' searched parameters (finite differences of the design
in their unit coordinates, :mod:`rtloop.diagnose.design`) and the parameters solved by least squares (the
hysteresis weights, the Bouc–Wen loop shape to first order, the linear effect parameters, the zero: the
design's own columns). For each of ``N_BOOT`` resamples of the held-out chunks (with replacement) one
Gauss–Newton step of all of them from the fit, on the resampled chunks only: how far the data the fit never
saw moves the parameters, resampled in blocks. The interval is the spread of the stepped parameters,
percentiles (1 − ``LEVEL``)/2 … (1 + ``LEVEL``)/2, inside the fit's bounds, widened to hold the fitted
value itself (where the fit's search stopped short of what the held-out data say, that difference is part
of the uncertainty too) and the step each held-out block (0.5 s) gives on its own, but the most extreme
on either side: a parameter that different stretches of the excitation read differently is that unsure,
however tightly the resampled average pins it (at a signal-to-noise ratio of 10⁴ the statistical
spread is far below what the twin's small systematic errors — a replayed load, a sampled drive — move a
parameter by), and by a margin either side for the replay's guess between the samples: the step a quintic
instead of a cubic spline through the recorded drive and load would cause, which is about the cubic's own
error and the same in every chunk (drive-locked). Derived quantities (the slew rate, the remanence) follow
each step to first order.

What it closed: the gap closed (:func:`rtloop.diagnose.chain.gap_closed`) recomputed from the same resamples
of the chunk MSEs before and after the effect.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.dataset import Dataset
from rtloop.diagnose.derived import creep_after_pct, remanence_um
from rtloop.diagnose.design import TwinDesign, linear_param, theta_of
from rtloop.diagnose.fit import (
    Scored,
    Slot,
    configured,
    fit_params,
    is_bouc_wen,
    linear_effects_of,
    unit_coordinates,
)
from rtloop.diagnose.split import CHUNK_S
from rtloop.diagnose.twin import Twin
from sim_backends.effects import EFFECTS, FitParam, without_effects

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

N_BOOT = 1000
LEVEL = 0.95
STEP = 1e-3
MAX_ROWS = 30_000
SEED = 20261215
BLOCKS_MIN = 5
BLOCK_RIDGE = 1e-3


@dataclass
class Intervals:
    """Per effect, each parameter's and each derived quantity's interval, in their units."""

    params: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)
    derived: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)


def resamples(n_chunks: int, n_boot: int = N_BOOT, seed: int = SEED) -> IntArray:
    """``n_boot`` × ``n_chunks`` multiplicities: each row a resample of the chunks with replacement."""
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n_chunks, size=(n_boot, n_chunks))
    out = np.zeros((n_boot, n_chunks), dtype=np.int64)
    for b in range(n_boot):
        out[b] = np.bincount(picks[b], minlength=n_chunks)
    return out


def _creep_at(params: tuple[FitParam, FitParam, FitParam, int], u: FloatArray) -> FloatArray:
    """The creep 1 s after a step (%) at unit coordinates ``u`` (rows: points; columns: γ, τ_min, τ_max;
    ``params``: their fit parameters and the number of modes)."""
    *fits, n = params
    v = [
        np.array([f.from_unit(float(a)) for a in np.clip(col, 0.0, 1.0)])
        for f, col in zip(fits, u.T, strict=True)
    ]
    return creep_after_pct(v[0], v[1], v[2], n)


def _trimmed(per_block: FloatArray) -> FloatArray:
    """The per-block steps but the most extreme one on either side of each parameter (one block may see
    a parameter through the ridge only), as two rows: the lowest and highest kept."""
    srt = np.sort(per_block, axis=0)
    return np.vstack([srt[1], srt[-2]])


def _percentiles(
    samples: FloatArray, fitted: float | None = None, also: FloatArray | None = None
) -> tuple[float, float]:
    """The ``LEVEL`` percentile interval of ``samples``, widened to hold ``fitted`` and ``also``."""
    a = 50.0 * (1.0 - LEVEL)
    lo, hi = (float(v) for v in np.percentile(samples, [a, 100.0 - a]))
    if fitted is not None and math.isfinite(fitted):
        lo, hi = min(lo, fitted), max(hi, fitted)
    if also is not None and also.size:
        lo, hi = min(lo, float(np.min(also))), max(hi, float(np.max(also)))
    return lo, hi


def closed_interval(
    before: Scored, after: Scored, floor_mse: float, weights: IntArray, min_excess: float
) -> tuple[float, float]:
    """The interval of the gap closed from ``before`` to ``after`` (%) over the chunk resamples
    ``weights`` (rows: resamples, columns: chunks)."""
    n = before.chunk_n
    b = weights @ (n * before.chunk_mse)
    a = weights @ (n * after.chunk_mse)
    count = weights @ n
    den = np.maximum(b - floor_mse * count, min_excess * floor_mse * count)
    closed = 100.0 * (b - a) / np.maximum(den, 1e-300)
    return _percentiles(closed)


def _rows_and_chunks(data: Dataset) -> tuple[list[IntArray], list[IntArray], IntArray]:
    """Per recording, the held-out rows the Jacobian is taken on (evenly strided to ``MAX_ROWS`` in all)
    and each row's chunk, numbered as :class:`rtloop.diagnose.fit.Scored` orders its chunks; and each
    chunk's held-out block (numbered over all recordings)."""
    total = sum(int(s.held.sum()) for s in data.splits)
    stride = max(1, math.ceil(total / MAX_ROWS))
    rows, chunks, blocks = [], [], []
    offset = 0
    block_offset = 0
    for s in data.splits:
        held = np.flatnonzero(s.held).astype(np.int64)
        uniq = np.unique(s.chunk[held])
        r = held[::stride]
        rows.append(r)
        chunks.append(offset + np.searchsorted(uniq, s.chunk[r]).astype(np.int64))
        offset += uniq.size
        per_block = max(5, round(s.block_s / CHUNK_S))  # as the split numbers its chunks
        b = uniq // per_block
        _, dense = np.unique(b, return_inverse=True)
        blocks.append(block_offset + dense.astype(np.int64))
        block_offset += int(dense.max()) + 1 if dense.size else 0
    return rows, chunks, np.concatenate(blocks) if blocks else np.zeros(0, dtype=np.int64)


def _predictions(td: TwinDesign, data: Dataset, rows: Sequence[IntArray], theta: FloatArray) -> FloatArray:
    out = []
    for rep, r in zip(data.replays, rows, strict=True):
        if r.size == 0:
            continue
        sig = td.signals(rep, r)
        out.append(sig[:, :-1] @ theta[:-1] + sig[:, -1] + theta[-1])
    return np.concatenate(out) if out else np.zeros(0)


def parameter_intervals(twin: Twin, effects: Sequence[str], data: Dataset, weights: IntArray) -> Intervals:
    """The intervals of the parameters of ``effects`` (enabled in ``twin``, fitted on ``data``) over the
    chunk resamples ``weights`` (see the module docstring)."""
    cfg = twin.config
    slots: list[Slot] = [(n, f) for n in effects for f in fit_params(EFFECTS[n], cfg, data)]
    linear = linear_effects_of(effects)
    bw = is_bouc_wen(cfg)
    load_path = data.has_load and (twin.model is None or twin.model.h2 is None)
    td = TwinDesign(cfg, twin.model, linear, bw, load_path)
    theta = theta_of(cfg, td.layout, twin.zero_um)
    rows, chunk_of, block_of_chunk = _rows_and_chunks(data)
    x = np.concatenate([tr.x_um[r] for tr, r in zip(data.traces, rows, strict=True)])
    chunk = np.concatenate(chunk_of)
    n_chunks = weights.shape[1]

    # the Jacobian: the design's columns for the solved parameters, finite differences for the searched
    cols = []
    for rep, r in zip(data.replays, rows, strict=True):
        if r.size:
            sig = td.signals(rep, r)
            cols.append(np.column_stack([sig[:, :-1], np.ones(r.size)]))
    J_lin = np.concatenate(cols)
    pred0 = J_lin @ theta + np.concatenate(
        [td.signals(rep, r)[:, -1] for rep, r in zip(data.replays, rows, strict=True) if r.size]
    )
    resid = x - pred0
    v0 = unit_coordinates(cfg, slots)
    steps = np.where(v0 + STEP <= 1.0, STEP, -STEP)
    J_nl = np.zeros((x.size, len(slots)))
    rem_slots = np.zeros(len(slots))
    first = data.traces[0]
    r0 = [np.array([0], dtype=np.int64)] + [np.zeros(0, dtype=np.int64)] * (len(data.traces) - 1)
    rem_at = _predictions(td, data, r0, theta)[0] if "initial_state" in effects and len(first) else 0.0
    for j in range(len(slots)):
        v = v0.copy()
        v[j] += steps[j]
        tdj = TwinDesign(configured(cfg, slots, v), twin.model, linear, bw, load_path)
        J_nl[:, j] = (_predictions(tdj, data, rows, theta) - pred0) / steps[j]
        if "initial_state" in effects:
            rem_slots[j] = (_predictions(tdj, data, r0, theta)[0] - rem_at) / steps[j]
    J = np.column_stack([J_lin, J_nl])
    scale = np.sqrt(np.sum(J * J, axis=0))
    scale[scale == 0] = 1.0
    Js = J / scale
    P = Js.shape[1]
    G = np.zeros((n_chunks, P, P))
    g = np.zeros((n_chunks, P))
    for c in range(n_chunks):
        sel = chunk == c
        if np.any(sel):
            Jc = Js[sel]
            G[c] = Jc.T @ Jc
            g[c] = Jc.T @ resid[sel]
    GG = np.einsum("bc,cij->bij", weights.astype(float), G)
    gg = weights.astype(float) @ g
    ridge = 1e-9 * float(np.trace(G.sum(axis=0))) / P
    deltas = np.linalg.solve(GG + ridge * np.eye(P)[None], gg[..., None])[..., 0] / scale  # resamples × P
    # each held-out block on its own: a parameter read differently from different stretches of the
    # excitation is that unsure, whatever the resampled average says (a bias the blocks do not share)
    n_blocks = int(block_of_chunk.max()) + 1 if block_of_chunk.size else 0
    if n_blocks >= BLOCKS_MIN:
        Gb = np.zeros((n_blocks, P, P))
        gb = np.zeros((n_blocks, P))
        np.add.at(Gb, block_of_chunk, G)
        np.add.at(gb, block_of_chunk, g)
        lam = BLOCK_RIDGE * float(np.trace(G.sum(axis=0))) / P / n_blocks
        per_block = np.linalg.solve(Gb + lam * np.eye(P)[None], gb[..., None])[..., 0] / scale
        spread = _trimmed(per_block)
    else:
        spread = np.zeros((0, P))
    # the replay's guess between the samples: the step a quintic instead of a cubic spline would cause
    # (about the cubic's own error, drive-locked, so the same in every chunk and block): a margin on
    # either side of the interval
    replay_step = np.zeros(P)
    if data.hold == "spline":
        from rtloop.diagnose.replay import replay

        h = cfg.internal_step_s
        alt = np.concatenate(
            [
                twin.predict(replay(tr, h, "spline", degree=5))[r]
                for tr, r in zip(data.traces, rows, strict=True)
            ]
        )
        now = np.concatenate([twin.predict(rp)[r] for rp, r in zip(data.replays, rows, strict=True)])
        replay_step = np.linalg.solve(G.sum(axis=0) + ridge * np.eye(P), Js.T @ (alt - now)) / scale
    margin = np.abs(replay_step)

    n_lin = J_lin.shape[1]
    out = Intervals()
    lay = td.layout
    for name in effects:
        e = EFFECTS[name]
        box: dict[str, tuple[float, float]] = {}
        for j, (n, f) in enumerate(slots):
            if n == name:  # in the unit coordinate the fit searches, then mapped to the parameter's unit
                k = n_lin + j
                lo, hi = _percentiles(v0[j] + deltas[:, k], float(v0[j]), v0[j] + spread[:, k])
                lo, hi = max(0.0, lo - margin[k]), min(1.0, hi + margin[k])
                box[f.name] = (f.from_unit(lo), f.from_unit(hi))
        if name in linear:
            col = lay.effect_column(name)
            fp = next(f for f in e.fit if f.linear)
            lo, hi = _percentiles(theta[col] + deltas[:, col], float(theta[col]), theta[col] + spread[:, col])
            box[linear_param(name)] = (max(fp.lo, lo - margin[col]), min(fp.hi, hi + margin[col]))
        out.params[name] = box
        if name == "amplifier_slew" and "current_max_a" in box:
            c_f = cfg.amplifier_slew.capacitance_uf * 1e-6
            lo, hi = box["current_max_a"]
            out.derived[name] = {"slew_v_per_s": (lo / c_f, hi / c_f)}
        if name == "creep":
            js = [
                next(j for j, (n, f) in enumerate(slots) if n == name and f.name == k)
                for k in ("gamma_per_decade", "tau_min_s", "tau_max_s")
            ]
            ks = [n_lin + j for j in js]
            at = (slots[js[0]][1], slots[js[1]][1], slots[js[2]][1], cfg.creep.n_modes)
            own = float(_creep_at(at, v0[js][None, :])[0])
            samples = _creep_at(at, v0[js] + deltas[:, ks])
            lo, hi = _percentiles(samples, own, _creep_at(at, v0[js] + spread[:, ks]))
            signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3, indexing="ij")).reshape(3, -1).T
            corners = _creep_at(at, v0[js] + signs * margin[ks])
            m = float(np.max(np.abs(corners - own)))
            out.derived[name] = {"creep_1s_pct": (lo - m, hi + m)}
        if name == "initial_state":
            # the remanence is the reading at rest less the virgin stack's: first order in every parameter
            virgin = TwinDesign(without_effects(cfg, ["initial_state"]), twin.model, linear, bw, load_path)
            sv = virgin.signals(data.replays[0], np.array([0], dtype=np.int64))[0]
            s1 = td.signals(data.replays[0], np.array([0], dtype=np.int64))[0]
            rem = float((s1[:-1] - sv[:-1]) @ theta[:-1] + s1[-1] - sv[-1])
            grad = np.r_[np.r_[s1[:-1] - sv[:-1], 0.0], rem_slots]
            # the design replays the recorded load, which already holds the memory's displacement; the
            # remanence is the twin's own, whose load path gives way under it: scale by their ratio
            own = remanence_um(twin)
            ratio = own / rem if rem != 0.0 else 1.0
            lo, hi = _percentiles(ratio * (rem + deltas @ grad), own, ratio * (rem + spread @ grad))
            m = abs(ratio * float(grad @ replay_step))
            out.derived[name] = {"remanence_um": (lo - m, hi + m)}
    return out


def gain_offset_intervals(
    predictions: Sequence[FloatArray], data: Dataset, gain: float, offset: float, weights: IntArray
) -> dict[str, tuple[float, float]]:
    """``sensor_gain_offset`` on the twin as configured, x = (1 + g)·x_twin + o, is linear in (1 + g, o): the
    same resampled Gauss–Newton step, exact here (``predictions``: the as-configured twin's, µm)."""
    rows, chunk_of, _ = _rows_and_chunks(data)
    p = np.concatenate([pr[r] for pr, r in zip(predictions, rows, strict=True)])
    x = np.concatenate([tr.x_um[r] for tr, r in zip(data.traces, rows, strict=True)])
    chunk = np.concatenate(chunk_of)
    J = np.column_stack([p, np.ones(p.size)])
    resid = x - J @ np.array([1.0 + gain, offset])
    n_chunks = weights.shape[1]
    G = np.zeros((n_chunks, 2, 2))
    g = np.zeros((n_chunks, 2))
    for c in range(n_chunks):
        sel = chunk == c
        G[c] = J[sel].T @ J[sel]
        g[c] = J[sel].T @ resid[sel]
    GG = np.einsum("bc,cij->bij", weights.astype(float), G) + 1e-12 * np.eye(2)[None]
    d = np.linalg.solve(GG, (weights.astype(float) @ g)[..., None])[..., 0]
    return {
        "gain_error": _percentiles(gain + d[:, 0], gain),
        "offset_um": _percentiles(offset + d[:, 1], offset),
    }


__all__ = [
    "LEVEL",
    "N_BOOT",
    "Intervals",
    "closed_interval",
    "gain_offset_intervals",
    "parameter_intervals",
    "resamples",
]
