"""What the chosen effects leave unexplained: how much of the gap above the noise floor, in which band of
frequencies, and whether it is coherent with the drive.

- *share*: (MSE_after − floor²) / (MSE_before − floor²) · 100 on the held-out part, the gap taken as at least
  ``MIN_EXCESS``·floor² as for the gap closed (:func:`rtloop.diagnose.chain.gap_closed`);
- *band*: the residual's energy spectrum over the held-out blocks (each block less its mean, Hann-windowed
  and rescaled to keep its energy; the block means are the 0 Hz bin) less the white noise at the floor;
  the band is the narrowest run of frequency bins (1/block apart) holding ``BAND_SHARE`` of that excess;
- *coherent*: whether the drive predicts that part. The residual and a set of drive features (the twin's
  own prediction and the recorded drive, normalised, with their squares and cubes, each at the delays
  ``DELAYS``) are band-limited to the band; the residual is regressed on the features on the fitting
  blocks (ridge least squares) and scored held out: the share of the band's excess energy above the
  noise it predicts is the *predictability*, and the part is coherent when it reaches ``COHERENT_MIN``.
  Input-independent pickup and vibration are not predictable from the drive; an unmodelled dynamic or a
  nonlinearity is. A linear coherence (magnitude-squared, as :mod:`rtloop.diagnose.where` gives per band)
  would call a nonlinearity incoherent: its harmonics are not linearly related to the drive at their
  frequency, so the regression carries nonlinear features. A remainder that happens once (a transient
  after the drive's first jump) cannot be learnt from the fitting part; where a recording opens at rest
  (:func:`rtloop.diagnose.noise.initial_rest`), the remainder is also coherent when it is absent while the
  drive rests: its band's energy above the noise per sample there is below ``REST_RATIO`` of what it is
  on the held-out part (pickup and vibration go on while the drive rests).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.split import TraceSplit
from rtloop.telemetry.tables import Trace

FloatArray = NDArray[np.float64]

BAND_SHARE = 0.8
COHERENT_MIN = 0.5
REST_RATIO = 0.2
REST_MARGIN_S = 0.2
DELAYS = (0, 1, 2, 4, 8, 16, 32, 64)
MAX_REGRESSION_ROWS = 40_000
MIN_RUN = 64


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


@dataclass
class Spectrum:
    """Energy per frequency bin over the held-out blocks (µm²·samples), the white noise's share of it,
    and the bins' centres (Hz, 1/block apart)."""

    f_hz: FloatArray
    energy: FloatArray
    noise: FloatArray

    @property
    def df_hz(self) -> float:
        """Bin width (Hz)."""
        return float(self.f_hz[1] - self.f_hz[0]) if self.f_hz.size > 1 else 1.0

    @property
    def excess(self) -> FloatArray:
        """Energy above the white noise at the floor, per bin (≥ 0)."""
        return np.asarray(np.maximum(self.energy - self.noise, 0.0), dtype=float)

    def edges(self, k_lo: int, k_hi: int) -> tuple[float, float]:
        """The frequencies (Hz) bins ``k_lo`` … ``k_hi`` span."""
        df = self.df_hz
        return max(0.0, (k_lo - 0.5) * df), (k_hi + 0.5) * df

    def share_in(self, lo_hz: float, hi_hz: float, excess: bool = True) -> float:
        """The share of the (excess) energy in bins whose centre lies in [lo_hz, hi_hz]."""
        e = self.excess if excess else self.energy
        total = float(e.sum())
        if total <= 0:
            return 0.0
        sel = (self.f_hz >= lo_hz - 1e-9) & (self.f_hz <= hi_hz + 1e-9)
        return float(e[sel].sum()) / total


def spectrum(
    series: Sequence[FloatArray], traces: Sequence[Trace], splits: Sequence[TraceSplit], floor_um: float
) -> Spectrum:
    """The held-out energy spectrum of ``series`` (one array per recording, µm) (see the module
    docstring); ``floor_um``: the white noise whose share each bin gets."""
    fs = 1.0 / float(np.median([tr.dt_s for tr in traces]))
    runs = [(i, a, b) for i, sp in enumerate(splits) for a, b in _runs(sp.held) if b - a >= MIN_RUN]
    if not runs:
        return Spectrum(np.zeros(1), np.zeros(1), np.zeros(1))
    n_ref = int(np.median([b - a for _, a, b in runs]))
    df = fs / n_ref
    n_bins = n_ref // 2 + 1
    centres = np.arange(n_bins, dtype=float) * df
    energy = np.zeros(n_bins)
    noise = np.zeros(n_bins)
    for i, a, b in runs:
        e = np.asarray(series[i][a:b], dtype=float)
        n = e.size
        m = float(e.mean())
        energy[0] += n * m * m
        noise[0] += floor_um**2  # the mean of n white samples carries one sample's energy
        win = np.hanning(n)
        spec = np.fft.rfft((e - m) * win)
        f = np.fft.rfftfreq(n, d=1.0 / fs)
        w = np.full(f.size, 2.0 / n)
        w[0] = 1.0 / n
        if n % 2 == 0:
            w[-1] = 1.0 / n
        p = w * np.abs(spec) ** 2 / float(np.mean(win**2))
        p[0] = 0.0
        k = np.clip(np.rint(f / df).astype(np.int64), 0, n_bins - 1)
        energy += np.bincount(k, weights=p, minlength=n_bins)
        # white noise: (n − 1)·σ² spread evenly over (0, fs/2]
        noise += np.bincount(
            k, weights=np.where(f > 0, (n - 1) * floor_um**2 / max(1, f.size - 1), 0.0), minlength=n_bins
        )
    return Spectrum(np.asarray(centres, dtype=float), energy, noise)


def narrowest_band(spec: Spectrum, share: float = BAND_SHARE) -> tuple[float, float] | None:
    """[lo, hi] (Hz): the narrowest run of bins holding ``share`` of the excess energy (None without
    any)."""
    e = spec.excess
    total = float(e.sum())
    if not total > 0:
        return None
    need = share * total
    best: tuple[int, int] | None = None
    j = 0
    acc = 0.0
    for i in range(e.size):  # two pointers: for each start the shortest end reaching the share
        while j < e.size and acc < need:
            acc += float(e[j])
            j += 1
        if acc < need:
            break
        if best is None or (j - 1 - i) < (best[1] - best[0]):
            best = (i, j - 1)
        acc -= float(e[i])
    if best is None:
        return None
    return spec.edges(*best)


def band_limited(x: FloatArray, fs: float, lo: float, hi: float) -> FloatArray:
    """``x`` with every frequency outside [lo, hi] removed (zero phase, over the whole record)."""
    spec = np.fft.rfft(x)
    f = np.fft.rfftfreq(x.size, d=1.0 / fs)
    spec[(f < lo) | (f > hi)] = 0.0
    return np.asarray(np.fft.irfft(spec, n=x.size), dtype=float)


def _features(prediction: FloatArray, drive: FloatArray) -> FloatArray:
    """The drive features of one recording: prediction and drive normalised, their squares and cubes
    (centred), each delayed by ``DELAYS`` samples (held at the first value before the start)."""
    cols = []
    for s in (prediction, drive):
        z = (s - float(np.mean(s))) / (float(np.std(s)) or 1.0)
        for p in (z, z * z - float(np.mean(z * z)), z**3 - float(np.mean(z**3))):
            for d in DELAYS:
                cols.append(np.r_[np.full(d, p[0]), p[: p.size - d]] if d else p)
    return np.column_stack(cols)


def predictability(
    residuals: Sequence[FloatArray],
    predictions: Sequence[FloatArray],
    traces: Sequence[Trace],
    splits: Sequence[TraceSplit],
    band: tuple[float, float],
    floor_um: float,
) -> float:
    """The held-out share (0 … 1) of the band-limited residual's energy above the noise that a regression
    on band-limited drive features, fitted on the fitting blocks, predicts (see the module docstring)."""
    fs = 1.0 / float(np.median([tr.dt_s for tr in traces]))
    lo, hi = band
    Xf, yf, Xh, yh = [], [], [], []
    for r, p, tr, sp in zip(residuals, predictions, traces, splits, strict=True):
        X = _features(np.asarray(p, dtype=float), np.asarray(tr.u_v, dtype=float))
        Xb = np.column_stack([band_limited(X[:, j], fs, lo, hi) for j in range(X.shape[1])])
        yb = band_limited(np.asarray(r, dtype=float), fs, lo, hi)
        Xf.append(Xb[sp.fit])
        yf.append(yb[sp.fit])
        Xh.append(Xb[sp.held])
        yh.append(yb[sp.held])
    A, b = np.concatenate(Xf), np.concatenate(yf)
    H, y = np.concatenate(Xh), np.concatenate(yh)
    if A.shape[0] > MAX_REGRESSION_ROWS:
        keep = np.arange(0, A.shape[0], math.ceil(A.shape[0] / MAX_REGRESSION_ROWS))
        A, b = A[keep], b[keep]
    scale = np.sqrt(np.sum(A * A, axis=0)) + 1e-300
    As = A / scale
    lam = 1e-6 * float(np.sum(As * As)) / As.shape[1]
    coef = np.linalg.solve(As.T @ As + lam * np.eye(As.shape[1]), As.T @ b) / scale
    sst = float(y @ y)
    sse = float(np.sum((y - H @ coef) ** 2))
    noise = floor_um**2 * min(1.0, (hi - lo) / (fs / 2.0)) * y.size
    excess = sst - noise
    if not excess > 0:
        return 0.0
    return float(min(1.0, max(0.0, (sst - sse) / excess)))


def rest_ratio(
    residuals: Sequence[FloatArray],
    traces: Sequence[Trace],
    splits: Sequence[TraceSplit],
    band: tuple[float, float],
    floor_um: float,
) -> float | None:
    """The remainder's band-limited energy above the noise per sample while the drive rests at the start of
    a recording (all such samples but the last ``REST_MARGIN_S`` before it moves, where the band limit
    rings), over the same on the held-out part; None when no recording opens at rest."""
    from rtloop.diagnose.noise import initial_rest

    fs = 1.0 / float(np.median([tr.dt_s for tr in traces]))
    lo, hi = band
    noise = floor_um**2 * min(1.0, (hi - lo) / (fs / 2.0))
    rest_e, rest_n, held_e, held_n = 0.0, 0, 0.0, 0
    for r, tr, sp in zip(residuals, traces, splits, strict=True):
        y = band_limited(np.asarray(r, dtype=float), fs, lo, hi)
        rest = initial_rest(tr)
        if rest.any():
            end = tr.t_s[np.flatnonzero(rest)[-1]] - REST_MARGIN_S
            rest &= tr.t_s <= end
        rest_e += float(np.sum(y[rest] ** 2))
        rest_n += int(rest.sum())
        held_e += float(np.sum(y[sp.held] ** 2))
        held_n += int(sp.held.sum())
    if rest_n < MIN_RUN or held_n == 0:
        return None
    held = held_e / held_n - noise
    if not held > 0:
        return None
    return max(0.0, rest_e / rest_n - noise) / held


@dataclass
class Unexplained:
    """What remains: its share of the gap (%), the band holding most of it (Hz) and whether it is coherent
    with the drive (with the predictability, 0 … 1, and the rest ratio), None when the remainder is
    small."""

    pct: float
    band_hz: tuple[float, float] | None
    coherent: bool | None
    predictability: float | None
    spectrum: Spectrum
    rest_ratio: float | None = None


__all__ = [
    "BAND_SHARE",
    "COHERENT_MIN",
    "Spectrum",
    "Unexplained",
    "band_limited",
    "narrowest_band",
    "predictability",
    "rest_ratio",
    "spectrum",
]
