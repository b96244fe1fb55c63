"""Where a residual lies: by frequency band, by operating region and by time, on held-out samples only.

For each place the share of the residual's energy (Σe² there over Σe² on all held-out samples, %) is
given with the share of the held-out samples it covers, so a place holding much more energy than samples
is where the twin is wrong. Per frequency band also the residual's energy relative to the measured
displacement's (dB) and the residual's coherence with the drive (magnitude-squared, averaged over the
held-out blocks, energy-weighted over the band): near 1, the residual is a function of the drive the twin
has wrong; near 0, it is not driven by u (drift, noise, the load).

Bands: "slow" (the blocks' mean: offsets and drift, below the 1/block resolution), then decades up to the
Nyquist frequency. Regions: the drive's lower, middle and upper third; rising and falling branches;
within 5 % of the range of the last reversal ("near reversals"); the load's thirds when there is a load.
Time: the first and second half of each recording, and the 20 ms after each step of the drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.replay import jumps
from rtloop.diagnose.split import TraceSplit
from rtloop.telemetry.tables import Trace

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

AFTER_STEP_S = 0.02
NEAR_REVERSAL = 0.05


@dataclass
class Place:
    """One place: its axis (band, region, time), name, share of the residual energy and of the samples
    (%), and for bands the residual-to-signal ratio (dB) and the coherence with the drive."""

    axis: str
    region: str
    share_pct: float
    samples_pct: float
    ratio_db: float | None = None
    coherence: float | None = None

    def as_dict(self) -> dict[str, object]:
        """The JSON form."""
        d: dict[str, object] = {
            "axis": self.axis,
            "region": self.region,
            "share_pct": self.share_pct,
            "samples_pct": self.samples_pct,
        }
        if self.ratio_db is not None:
            d["residual_to_signal_db"] = self.ratio_db
        if self.coherence is not None:
            d["coherence_with_drive"] = self.coherence
        return d


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """[start, end) of every run of True."""
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _band_edges(fs: float) -> list[tuple[float, float, str]]:
    edges = [(0.0, 10.0), (10.0, 100.0), (100.0, 1000.0), (1000.0, 10000.0), (10000.0, 100000.0)]
    out = []
    for lo, hi in edges:
        if lo >= fs / 2:
            break
        top = min(hi, fs / 2)
        out.append((lo, top, f"{lo:g}–{top:g} Hz"))
    return out


def bands(residuals: list[FloatArray], traces: list[Trace], splits: list[TraceSplit]) -> list[Place]:
    """Residual energy by frequency band over the held-out blocks (see the module docstring)."""
    fs = 1.0 / float(np.median([tr.dt_s for tr in traces]))
    edges = _band_edges(fs)
    e_slow = 0.0
    e_band = np.zeros(len(edges))
    s_slow = 0.0
    s_band = np.zeros(len(edges))
    cross = np.zeros(len(edges), dtype=complex)
    ee = np.zeros(len(edges))
    uu = np.zeros(len(edges))
    total = 0.0
    total_s = 0.0
    for r, tr, sp in zip(residuals, traces, splits, strict=True):
        for a, b in _runs(sp.held):
            n = b - a
            if n < 8:
                continue
            e = r[a:b]
            x = tr.x_um[a:b]
            u = tr.u_v[a:b]
            total += float(e @ e)
            total_s += float((x - x.mean()) @ (x - x.mean()))
            e_slow += n * float(e.mean()) ** 2
            s_slow += 0.0
            E = np.fft.rfft(e - e.mean())
            X = np.fft.rfft(x - x.mean())
            f = np.fft.rfftfreq(n, d=1.0 / fs)
            w = np.full(f.size, 2.0 / n)  # one-sided Parseval weights: Σe² = Σ w·|E|²
            w[0] = 1.0 / n
            if n % 2 == 0:
                w[-1] = 1.0 / n
            win = np.hanning(n)
            Ew = np.fft.rfft((e - e.mean()) * win)
            Uw = np.fft.rfft((u - u.mean()) * win)
            for i, (lo, hi, _) in enumerate(edges):
                sel = (f > lo) & (f <= hi) if lo > 0 else (f > 0) & (f <= hi)
                e_band[i] += float(np.sum(w[sel] * np.abs(E[sel]) ** 2))
                s_band[i] += float(np.sum(w[sel] * np.abs(X[sel]) ** 2))
                cross[i] += complex(np.sum(Ew[sel] * np.conj(Uw[sel])))
                ee[i] += float(np.sum(np.abs(Ew[sel]) ** 2))
                uu[i] += float(np.sum(np.abs(Uw[sel]) ** 2))
    if total <= 0:
        return []
    out = [Place("band", "slow (offset, drift)", 100.0 * e_slow / total, math.nan)]
    for i, (_lo, _hi, name) in enumerate(edges):
        ratio = 10.0 * math.log10(e_band[i] / s_band[i]) if e_band[i] > 0 and s_band[i] > 0 else None
        coh = abs(cross[i]) ** 2 / (ee[i] * uu[i]) if ee[i] > 0 and uu[i] > 0 else None
        out.append(Place("band", name, 100.0 * e_band[i] / total, math.nan, ratio, coh))
    return out


def _reversal_distance(u: FloatArray) -> FloatArray:
    """|u − u at the last reversal of the drive| (V)."""
    du = np.diff(u, prepend=u[0])
    sign = np.sign(du)
    # carry the last non-zero direction forward; a reversal is a change of it
    idx = np.where(sign != 0, np.arange(u.size), 0)
    np.maximum.accumulate(idx, out=idx)
    direction = sign[idx]
    turn = np.r_[False, direction[1:] != direction[:-1]]
    last = np.where(turn, np.arange(u.size), 0)
    np.maximum.accumulate(last, out=last)
    return np.asarray(np.abs(u - u[last]), dtype=float)


def regions(residuals: list[FloatArray], traces: list[Trace], splits: list[TraceSplit]) -> list[Place]:
    """Residual energy by operating region and by time over the held-out samples."""
    u_all = np.concatenate([tr.u_v for tr in traces])
    lo, hi = float(np.min(u_all)), float(np.max(u_all))
    span = (hi - lo) or 1.0
    has_load = any(tr.has_load for tr in traces)
    f_all = np.concatenate([tr.load() for tr in traces])
    f_lo, f_hi = float(np.min(f_all)), float(np.max(f_all))
    names: list[tuple[str, str]] = [
        ("region", "lower third of the drive"),
        ("region", "middle third of the drive"),
        ("region", "upper third of the drive"),
        ("region", "rising branches"),
        ("region", "falling branches"),
        ("region", "near reversals"),
    ]
    if has_load:
        names += [("region", "low load"), ("region", "middle load"), ("region", "high load")]
    names += [("time", "first half of each recording"), ("time", "second half of each recording")]
    names += [("time", f"first {AFTER_STEP_S * 1e3:g} ms after steps of the drive")]
    energy = np.zeros(len(names))
    count = np.zeros(len(names))
    total, n_total = 0.0, 0
    for r, tr, sp in zip(residuals, traces, splits, strict=True):
        h = sp.held
        u = tr.u_v
        e2 = r**2
        third = np.clip(((u - lo) / span * 3).astype(int), 0, 2)
        du = np.gradient(u)
        tol = 1e-6 * span
        masks: list[BoolArray] = [third == 0, third == 1, third == 2, du > tol, du < -tol]
        masks.append(_reversal_distance(u) < NEAR_REVERSAL * span)
        if has_load:
            f = tr.load()
            ft = np.clip(((f - f_lo) / ((f_hi - f_lo) or 1.0) * 3).astype(int), 0, 2)
            masks += [ft == 0, ft == 1, ft == 2]
        t = tr.t_s - tr.t_s[0]
        masks += [t < t[-1] / 2, t >= t[-1] / 2]
        after = np.zeros(len(tr), dtype=bool)
        for k in np.flatnonzero(jumps(u)):
            after |= (t >= t[k]) & (t < t[k] + AFTER_STEP_S)
        masks.append(after)
        for i, m in enumerate(masks):
            sel = m & h
            energy[i] += float(e2[sel].sum())
            count[i] += int(sel.sum())
        total += float(e2[h].sum())
        n_total += int(h.sum())
    if total <= 0 or n_total == 0:
        return []
    return [
        Place(ax, nm, 100.0 * energy[i] / total, 100.0 * count[i] / n_total)
        for i, (ax, nm) in enumerate(names)
        if count[i] > 0
    ]


def localise(residuals: list[FloatArray], traces: list[Trace], splits: list[TraceSplit]) -> list[Place]:
    """Every place of every axis (see the module docstring)."""
    return bands(residuals, traces, splits) + regions(residuals, traces, splits)


def dominant(places: list[Place]) -> list[str]:
    """The dominant places in words: the band holding most energy, and the regions and times whose share
    of the energy most exceeds their share of the samples (at least 1.5 times)."""
    words = []
    bs = [p for p in places if p.axis == "band"]
    if bs:
        b = max(bs, key=lambda p: p.share_pct)
        extra = ""
        if b.coherence is not None:
            kind = "driven by u" if b.coherence > 0.5 else "not driven by u"
            extra = f", coherence with the drive {b.coherence:.2f}: {kind}"
        words.append(f"{b.share_pct:.0f} % of the residual energy is in the {b.region} band{extra}")
    for axis in ("region", "time"):
        cands = [p for p in places if p.axis == axis and p.samples_pct > 0]
        if not cands:
            continue
        p = max(cands, key=lambda p: p.share_pct / p.samples_pct)
        if p.share_pct >= 1.5 * p.samples_pct:
            words.append(
                f"{p.region}: {p.share_pct:.0f} % of the energy on {p.samples_pct:.0f} % of the samples"
            )
    return words
