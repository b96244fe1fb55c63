"""``rtloop tune --criterion tracking``: the MRAC gains k, s and the lead chosen for tracking across the
rig's band, with a stability margin, instead of the paper's step response (§IV, :mod:`rtloop.app.tune`).

The test signal is not a scoring signal: the planned trajectory x_d is a logarithmic sweep from the bottom
to the top of the rig's band (``rtloop.app.design.band_of``) of the rig's own reference amplitude about its
centre (µm), and, when the rig's simulated plant has a load actuator, the load stack plays its own
multisine (not locked to x_d, unlike the paper's Tables). The reference model is the trajectory itself
(x_m = x_d). Each candidate (k, s, lag_s) is one closed-loop run of the rig (its loop, driver, safety and
model; the virtual clock); the figure of merit is the mean over six log-spaced bands of the sweep of the
RMS of x − x_d (µm), after ``settle_s``.

Search: a grid over k (log-spaced, scaled with the loop rate) × s (fractions of k) (× the delay
compensation's ``delay_filter_s`` at two ``delay_lag_s`` when the rig has it on; then, at the best of the
grid, its ``delay_lag_s`` × the lead's filter, a one-pole low-pass and/or the two-tick average), then the
lead beyond the model's delay (``lag_s``) at the best pair, then the stability margin: in order of merit
(up to six gain pairs; the same pair at another lead or delay is not tried again), a candidate is kept
only when each of (1.2k, s), (0.8k, s), (k, 1.2s), (k, 0.8s) and (1.2k, 1.2s) (and ``delay_lag_s`` ± 30 µs)
runs without ringing — no fault, a finite output, an error within twice the candidate's and, above the
band, within three times the candidate's (an oscillation near the loop's crossover shows there first).

The PID baseline of ``rtloop bench paper --rig`` is chosen on the same test (:func:`tune_pid`).
"""

from __future__ import annotations

import itertools
import math
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.app.design import band_of, multisine_freqs
from rtloop.errors import BadInputError

FloatArray = NDArray[np.float64]
N_BANDS = 6
MARGIN = 0.2
K_FRACTIONS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)
"""The k grid as k·T (k in 1/s, T the loop period): 500 … 4000 1/s at 10 kHz."""
S_FRACTIONS = (0.03, 0.06, 0.12, 0.25)
"""s grid as fractions of k."""
LAG_GRID_S = (-6e-5, -3e-5, 0.0, 3e-5)
SMITH_S_FRACTIONS = (0.12, 0.25, 0.5)
"""s grid as fractions of k with the delay compensation (its undelayed loop takes a larger k s)."""
DELAY_LAG_GRID_S = (-1.5e-4, -1.2e-4, -9e-5, -6e-5, -3e-5)
"""With the delay compensation, its delay beyond the model's input delay and the half-period hold (s): at
the best gains of the grid (an identified input delay also absorbs the phase of what the model lacks)."""
DELAY_LAG_COARSE_S = (-1.2e-4, -9e-5)
"""The delays the (k, s) grid runs at, before the delay and the lead's filter are searched at its best
(two: a pair's best delay moves with its gains, by −30 µs from (4000, 1000) to (4000, 480) on the third
plant of the README, whose merit is 17 % worse at −90 µs)."""
DELAY_FILTER_GRID_S = (0.0, 1.5e-4)
"""The low-pass of its lead (s): none, or a corner near 1 kHz, below a stiff stage's resonance; each of
these with the (k, s) grid."""
DELAY_FILTERS = ((0.0, 1), (1.5e-4, 1), (0.0, 2), (5e-5, 2))
"""(``delay_filter_s``, ``delay_filter_taps``) tried at the best gains with every delay: the two-tick
average (a zero at the Nyquist frequency, half a tick of delay) keeps a resonance near half the loop rate
out of the lead for less phase at 400–900 Hz than the one-pole low-pass."""
DELAY_MARGIN_S = 3e-5
"""The delay compensation's delay must also hold ±30 µs off without ringing."""


@dataclass(frozen=True)
class TrackingTest:
    """The tracking test: a log sweep ``f_lo_hz`` → ``f_hi_hz`` over ``sweep_s`` of ±``amplitude_um``
    about ``centre_um``, held ``settle_s`` at the centre before; the load stack's multisine when
    ``load``."""

    centre_um: float = 45.0
    amplitude_um: float = 20.0
    f_lo_hz: float = 3.75
    f_hi_hz: float = 150.0
    sweep_s: float = 2.0
    settle_s: float = 0.25
    load: bool = True

    @property
    def duration_s(self) -> float:
        """Length of one run (s)."""
        return self.settle_s + self.sweep_s

    def frequency(self, t: FloatArray) -> FloatArray:
        """Instantaneous frequency of the sweep at time ``t`` of the run (Hz; the bottom before it)."""
        tau = np.clip(np.asarray(t) - self.settle_s, 0.0, self.sweep_s)
        return np.asarray(self.f_lo_hz * np.exp(math.log(self.f_hi_hz / self.f_lo_hz) * tau / self.sweep_s))

    def reference(self, t: FloatArray) -> FloatArray:
        """x_d (µm) at the times ``t`` (s)."""
        t = np.asarray(t, dtype=float)
        kk = math.log(self.f_hi_hz / self.f_lo_hz)
        tau = np.clip(t - self.settle_s, 0.0, self.sweep_s)
        phase = 2 * math.pi * self.f_lo_hz * self.sweep_s / kk * (np.exp(kk * tau / self.sweep_s) - 1.0)
        fade = np.clip(tau / 0.05, 0.0, 1.0)
        return np.asarray(self.centre_um + fade * self.amplitude_um * np.sin(phase))

    def band_edges(self) -> FloatArray:
        """The edges of the bands the merit averages over (Hz)."""
        return np.geomspace(self.f_lo_hz, self.f_hi_hz, N_BANDS + 1)


def tracking_test_for(rig: Any, sweep_s: float = 2.0) -> TrackingTest:
    """The tracking test of a loaded rig: its reference's centre and amplitude (default 45 ± 20 µm), its
    loop's band, the load when its plant has a load actuator."""
    ref = rig.config.reference
    amp = ref.peak_deviation()
    centre = ref.centre()
    if not (math.isfinite(amp) and amp > 0):
        centre, amp = 45.0, 20.0
    lo, hi = band_of(rig.config.loop.period_s)
    return TrackingTest(centre, amp, lo, hi, sweep_s, load=rig.config.plant.load_actuator.enabled)


@dataclass
class TrackResult:
    """One candidate's figures: merit (µm), the worst band (µm), the error above the band (µm)."""

    params: dict[str, float]
    ok: bool
    merit_um: float = math.inf
    worst_band_um: float = math.inf
    above_band_um: float = math.inf
    bands_um: list[float] = field(default_factory=list)
    detail: str = ""

    def rank(self) -> float:
        """Sort key: the merit (failed runs last)."""
        return self.merit_um if self.ok else math.inf


def write_test_files(test: TrackingTest, period_s: float, folder: Path) -> tuple[Path, Path]:
    """The reference (``x_um``) and load (``load_v``) tables of ``test`` in ``folder``."""
    from rtloop.telemetry.tables import write_csv

    dt = min(period_s, 1e-4)
    t = np.arange(0.0, test.duration_s + 0.5 + dt, dt)
    ref = folder / "tracking-reference.csv"
    write_csv(ref, {"t_s": t, "x_um": test.reference(t)})
    freqs = multisine_freqs(0.5 * test.f_lo_hz, test.f_hi_hz, 6)
    phases = [-math.pi * k * (k - 1) / len(freqs) for k in range(1, len(freqs) + 1)]
    s = np.sum([np.sin(2 * math.pi * f * t + p) for f, p in zip(freqs, phases, strict=True)], axis=0)
    load = folder / "tracking-load.csv"
    write_csv(load, {"t_s": t, "load_v": 50.0 + 50.0 * s / float(np.max(np.abs(s)))})
    return ref, load


def run_overrides(test: TrackingTest, load_file: Path, has_load: bool) -> list[str]:
    """The ``--set`` overrides of one tracking run (before the candidate's own)."""
    out = [
        "loop.clock='virtual'",
        f"loop.duration_s={test.duration_s!r}",
        "controller.reference_model.kind='trajectory'",
    ]
    if has_load and test.load:
        out.append(f"plant.load_actuator.signal={{kind = 'file', path = '{load_file}', column = 'load_v'}}")
    return out


def tracking_figures(
    t: FloatArray, x: FloatArray, ref: FloatArray, test: TrackingTest
) -> tuple[float, float, float, list[float]]:
    """Merit, worst band, above-band RMS and the band RMSs (µm) of one run's x − x_d."""
    m = (t >= test.settle_s) & (t < test.duration_s)
    e = (x - ref)[m]
    f = test.frequency(t[m])
    edges = test.band_edges()
    bands = []
    for lo, hi in itertools.pairwise(edges):
        sel = (f >= lo) & (f <= hi)
        bands.append(float(np.sqrt(np.mean(e[sel] ** 2))) if np.any(sel) else math.nan)
    # above the band: a first-difference high-pass of the error (its rate, scaled back to µm at f_hi)
    de = np.diff(e) / np.diff(t[m]) / (2 * math.pi * test.f_hi_hz * 3.0)
    return float(np.nanmean(bands)), float(np.nanmax(bands)), float(np.sqrt(np.mean(de**2))), bands


def evaluate(
    rig_path: str,
    base: Sequence[str],
    replace: dict[str, Any] | None,
    params: dict[str, float],
    test: TrackingTest,
    files: tuple[str, str],
) -> TrackResult:
    """One closed-loop tracking run of the candidate ``params`` (``controller.*`` keys) on the rig (a
    module-level function: executors pickle it)."""
    from rtloop.app.run import run_rig
    from rtloop.config import load_rig
    from rtloop.telemetry.recording import read_recording

    ref_file, load_file = files
    sections = dict(replace or {})
    sections["reference"] = {"kind": "file", "path": ref_file, "column": "x_um"}
    probe = load_rig(rig_path, list(base), sections)
    has_load = probe.config.plant.load_actuator.enabled
    own = [f"controller.{k}={v!r}" for k, v in params.items()]
    rig = load_rig(rig_path, [*base, *run_overrides(test, Path(load_file), has_load), *own], sections)
    with tempfile.TemporaryDirectory(prefix="rtloop-track-") as tmp:
        rec_path = Path(tmp) / "track.rtrec"
        summary, code = run_rig(rig, rec_path, quiet=True)
        if code != 0:
            kinds = ", ".join(f["kind"] for f in summary.get("faults", [])) or f"exit {code}"
            return TrackResult(params, False, detail=kinds)
        cols = read_recording(rec_path).columns
    t, x, ref = cols["t_s"], cols["x_um"], cols["ref_um"]
    if not np.all(np.isfinite(x)):
        return TrackResult(params, False, detail="non-finite x")
    merit, worst, above, bands = tracking_figures(t, x, ref, test)
    return TrackResult(params, True, merit, worst, above, bands)


def _chunk(
    args: tuple[
        str, tuple[str, ...], dict[str, Any] | None, list[dict[str, float]], TrackingTest, tuple[str, str]
    ],
) -> list[TrackResult]:
    rig_path, base, replace, cands, test, files = args
    return [evaluate(rig_path, base, replace, c, test, files) for c in cands]


class Evaluator:
    """Runs candidates on an executor, in chunks; ``progress(n)`` after each chunk."""

    def __init__(
        self,
        rig_path: str,
        base: Sequence[str],
        replace: dict[str, Any] | None,
        test: TrackingTest,
        files: tuple[str, str],
        executor: Executor,
        workers: int,
        progress: Callable[[int], None] | None,
    ) -> None:
        self.args = (rig_path, tuple(base), replace)
        self.test, self.files, self.executor, self.workers = test, files, executor, workers
        self.progress = progress
        self.done: list[TrackResult] = []

    def __call__(self, cands: list[dict[str, float]]) -> list[TrackResult]:
        n = max(1, min(len(cands), 2 * self.workers))
        chunks = [cands[i::n] for i in range(n)]
        futs = [self.executor.submit(_chunk, (*self.args, c, self.test, self.files)) for c in chunks if c]
        by_key: dict[tuple[tuple[str, float], ...], TrackResult] = {}
        for fut in futs:
            res = fut.result()
            for r in res:
                by_key[tuple(sorted(r.params.items()))] = r
            if self.progress is not None:
                self.progress(len(res))
        out = [by_key[tuple(sorted(c.items()))] for c in cands]
        self.done.extend(out)
        return out


def rings(r: TrackResult, nominal: TrackResult) -> bool:
    """A neighbour rings: it failed, or its error is over twice the nominal's, or over three times
    above the band."""
    if not r.ok:
        return True
    return r.merit_um > 2.0 * nominal.merit_um or r.above_band_um > 3.0 * max(nominal.above_band_um, 1e-6)


def neighbours(
    p: dict[str, float], keys: tuple[str, str], shifts: Sequence[dict[str, float]] = ()
) -> list[dict[str, float]]:
    """±20 % on each of ``keys`` and +20 % on both; then each of ``shifts`` added to ``p``."""
    a, b = keys
    out = [{**p, **{key: round(p[key] + d, 9) for key, d in sh.items()}} for sh in shifts]
    for fa, fb in (
        (1 + MARGIN, 1),
        (1 - MARGIN, 1),
        (1, 1 + MARGIN),
        (1, 1 - MARGIN),
        (1 + MARGIN, 1 + MARGIN),
    ):
        out.append({**p, a: round(p[a] * fa, 6), b: round(p[b] * fb, 6)})
    return out


@dataclass
class TrackingTuneResult:
    """The chosen candidate, its figures, its margin runs, every evaluation."""

    params: dict[str, float]
    best: TrackResult
    margin: list[TrackResult]
    test: TrackingTest
    evaluated: int
    rejected_for_margin: list[dict[str, float]] = field(default_factory=list)
    results: list[TrackResult] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """``--json``: the chosen values, their figures, the margin check."""
        return {
            "criterion": "tracking",
            **self.params,
            "merit_um": self.best.merit_um,
            "worst_band_um": self.best.worst_band_um,
            "bands_um": self.best.bands_um,
            "band_edges_hz": self.test.band_edges().tolist(),
            "test": asdict(self.test),
            "margin": [
                {**r.params, "ok": r.ok, "merit_um": r.merit_um, "detail": r.detail} for r in self.margin
            ],
            "rejected_for_margin": self.rejected_for_margin,
            "evaluated": self.evaluated,
        }


def _search(
    ev: Evaluator,
    grid: list[dict[str, float]],
    extra: list[dict[str, float]] | None,
    keys: tuple[str, str],
    shifts: Sequence[dict[str, float]] = (),
    refine: Sequence[Sequence[dict[str, float]]] = (),
) -> tuple[dict[str, float], TrackResult, list[TrackResult], list[dict[str, float]]]:
    """The grid; then each stage of ``refine`` and then ``extra``, its variants applied to the best so
    far; then the margin check in order of merit."""
    results = ev(grid)
    for stage in [*refine, *([extra] if extra else [])]:
        best = min(results, key=TrackResult.rank)
        seen = {tuple(sorted(r.params.items())) for r in results}
        cands = [{**best.params, **e} for e in stage]
        cands = [c for c in cands if tuple(sorted(c.items())) not in seen]
        cands = [c for i, c in enumerate(cands) if c not in cands[:i]]
        if cands:
            results += ev(cands)
    ranked = sorted((r for r in results if r.ok), key=TrackResult.rank)
    if not ranked:
        raise BadInputError("tune", "--criterion tracking", "no candidate tracked the sweep without a fault")
    rejected: list[dict[str, float]] = []
    a, b = keys
    tried = 0
    for cand in ranked:
        if tried == 6:
            break
        if any(r[a] == cand.params[a] and r[b] == cand.params[b] for r in rejected):
            continue  # the same gains at another lead or delay: their neighbours ring just the same
        tried += 1
        margin = ev(neighbours(cand.params, keys, shifts))
        if not any(rings(r, cand) for r in margin):
            return cand.params, cand, margin, rejected
        rejected.append(cand.params)
    raise BadInputError(
        "tune", "--criterion tracking", "no candidate kept tracking with its gains changed by ±20 %"
    )


def tune_tracking(
    rig_path: str,
    overrides: Sequence[str] = (),
    replace: dict[str, Any] | None = None,
    k_grid: Sequence[float] | None = None,
    s_fractions: Sequence[float] | None = None,
    lag_grid: Sequence[float] = LAG_GRID_S,
    test: TrackingTest | None = None,
    workers: int | None = None,
    executor: Executor | None = None,
    progress: Callable[[int], None] | None = None,
    s_grid: Sequence[float] | None = None,
) -> TrackingTuneResult:
    """The tracking search for the MRAC (see the module docstring). ``replace``: whole rig-file sections
    swapped in (``{"driver": {"kind": "sim"}}``: tune on the rig's twin); ``s_grid``: s values (1/s)
    instead of the fractions of k (default :data:`S_FRACTIONS`, with the delay compensation
    :data:`SMITH_S_FRACTIONS` and :data:`DELAY_LAG_GRID_S`)."""
    from rtloop.app.wiring import build_controller
    from rtloop.config import load_rig

    rig = load_rig(rig_path, [*overrides, "controller.kind='mrac'"], replace)
    if rig.config.controller.model is None:
        raise BadInputError(str(rig_path), "controller.model", "tuning the MRAC needs its hysteresis model")
    build_controller(rig)  # the model loads and is invertible, before any worker starts
    test = test or tracking_test_for(rig)
    rate = 1.0 / rig.config.loop.period_s
    ks = list(k_grid) if k_grid else [round(f * rate, 6) for f in K_FRACTIONS]
    smith = rig.config.controller.delay_compensation != "none"
    if s_grid:
        grid = [{"k": k, "s": float(sv)} for k in ks for sv in s_grid]
    else:
        fr = s_fractions or (SMITH_S_FRACTIONS if smith else S_FRACTIONS)
        grid = [{"k": k, "s": round(k * f, 6)} for k in ks for f in fr]
    shifts: list[dict[str, float]] = []
    refine: list[list[dict[str, float]]] = []
    if smith:
        grid = [
            {**g, "delay_lag_s": d, "delay_filter_s": f, "delay_filter_taps": 1}
            for g in grid
            for d in DELAY_LAG_COARSE_S
            for f in DELAY_FILTER_GRID_S
        ]
        refine = [
            [
                {"delay_lag_s": d, "delay_filter_s": f, "delay_filter_taps": n}
                for d in DELAY_LAG_GRID_S
                for f, n in DELAY_FILTERS
            ]
        ]
        shifts = [{"delay_lag_s": DELAY_MARGIN_S}, {"delay_lag_s": -DELAY_MARGIN_S}]
    extra = [{"lag_s": lag} for lag in lag_grid]
    n_workers = workers or os.cpu_count() or 1
    own = executor is None
    ex: Executor = executor if executor is not None else ProcessPoolExecutor(max_workers=n_workers)
    try:
        with tempfile.TemporaryDirectory(prefix="rtloop-tune-") as tmp:
            ref, load = write_test_files(test, rig.config.loop.period_s, Path(tmp))
            base = [*overrides, "controller.kind='mrac'"]
            ev = Evaluator(str(rig_path), base, replace, test, (str(ref), str(load)), ex, n_workers, progress)
            params, best, margin, rejected = _search(ev, grid, extra, ("k", "s"), shifts, refine)
    finally:
        if own:
            ex.shutdown()
    params = {**params, "lag_s": params.get("lag_s", rig.config.controller.lag_s)}  # the rig's when kept
    return TrackingTuneResult(params, best, margin, test, len(ev.done), rejected, ev.done)


def gains_text(p: Mapping[str, Any]) -> str:
    """The tracking search's choice in words: k, s (1/s), lag_s and, when searched, the delay
    compensation's delay_lag_s, delay_filter_s (s) and delay_filter_taps; the repetitive correction when
    commissioning's verification kept it."""
    text = f"k = {p['k']:g}, s = {p['s']:g}, lag_s = {p.get('lag_s', 0.0):g}"
    for key in ("delay_lag_s", "delay_filter_s", "delay_filter_taps"):
        if key in p:
            text += f", {key} = {p[key]:g}"
    if p.get("repetitive", "off") != "off":
        text += f", repetitive = {p['repetitive']}"
    return text


def tracking_evaluations(n_k: int, n_s: int, n_lag: int, smith: bool = False) -> int:
    """Runs :func:`tune_tracking` makes when the first candidate passes its margin check (``smith``: the
    delay compensation on, so the grid also spans its delay)."""
    if smith:
        n_grid = len(DELAY_LAG_COARSE_S) * len(DELAY_FILTER_GRID_S)
        n_refine = len(DELAY_LAG_GRID_S) * len(DELAY_FILTERS) - n_grid
        return n_k * n_s * n_grid + n_refine + n_lag - 1 + 7
    return n_k * n_s + n_lag - 1 + 5


PID_KP = (0.1, 0.3, 1.0)
"""PID proportional gains (V/µm) of the baseline's grid; the integral gains scale with the loop rate."""
PID_KI_FRACTIONS = (0.05, 0.1, 0.2, 0.4, 0.7)


def tune_pid(
    rig_path: str,
    overrides: Sequence[str] = (),
    replace: dict[str, Any] | None = None,
    test: TrackingTest | None = None,
    workers: int | None = None,
    executor: Executor | None = None,
    kp_grid: Sequence[float] | None = None,
    ki_fractions: Sequence[float] | None = None,
) -> TrackingTuneResult:
    """The PID baseline's gains (K_p, K_i; no derivative) on the same tracking test and margin check;
    K_i from ``ki_fractions`` of the loop rate."""
    from rtloop.config import load_rig

    rig = load_rig(rig_path, list(overrides), replace)
    test = test or tracking_test_for(rig)
    rate = 1.0 / rig.config.loop.period_s
    grid = [
        {"kp_v_per_um": kp, "ki_v_per_um_s": round(f * rate, 6), "kd_v_s_per_um": 0.0}
        for kp in (kp_grid or PID_KP)
        for f in (ki_fractions or PID_KI_FRACTIONS)
    ]
    base = [*overrides, "controller.kind='pid'", f"controller.bias_v={test.centre_um / 1.05!r}"]
    n_workers = workers or os.cpu_count() or 1
    own = executor is None
    ex: Executor = executor if executor is not None else ProcessPoolExecutor(max_workers=n_workers)
    try:
        with tempfile.TemporaryDirectory(prefix="rtloop-tune-") as tmp:
            ref, load = write_test_files(test, rig.config.loop.period_s, Path(tmp))
            ev = Evaluator(str(rig_path), base, replace, test, (str(ref), str(load)), ex, n_workers, None)
            params, best, margin, rejected = _search(ev, grid, None, ("kp_v_per_um", "ki_v_per_um_s"))
    finally:
        if own:
            ex.shutdown()
    return TrackingTuneResult(params, best, margin, test, len(ev.done), rejected, ev.done)
