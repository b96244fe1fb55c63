"""``rtloop diagnose selftest``: does the diagnosis name the effects that were withheld, and nothing when the
gap lies outside its vocabulary?

Each case is a recording of the twin (``configs/sim.toml``'s simulated bench with every effect of the
vocabulary switched off: Bouc–Wen stack, amplifier rails, load actuator, strain-gauge sensor with its noise
and 16-bit converters) with something withheld, driven by a realistic excitation and recorded through
:func:`sim_backends.synthetic.synthesize` — the function behind ``rtloop simulate`` — with the noise seeded
by the case; the diagnosis then runs against the twin without being told what. Kinds of case
(``--cases``):

- ``single``: one effect of the vocabulary with random physical parameters (``Effect.sample``), and cases
  without any effect (``none``: false positives);
- ``initial_state``: the stack's memory of an earlier drive (``initial_state``);
- ``pairs``: two effects at once, from :data:`PAIRS` (common on a bench: creep with a sensor delay, ...);
- ``outside``: a disturbance no effect describes (:mod:`rtloop.diagnose.outside`: mains pickup, floor
  vibration, a sensor nonlinearity, a loose mount), added to the recording by code that shares nothing
  with the plant.

The excitation (``RECORD_S`` = 20 s at ``RATE_HZ`` = 5 kHz, one recording): 1 s at rest (the noise
floor), 5 s of steps every 0.25 s to random levels in 5–95 V, each at least ``MIN_STEP_V`` from the one
before (creep, the amplifier's and the stack's step responses), 7 s of a 50 ± 40 V sine sweeping
5 → 120 Hz (rate dependence, delays and lags against frequency), 7 s of a multisine of 3, 11, 29, 67,
131 Hz peaking at 50 ± 45 V, crossfaded in from the sweep over 50 ms (a jump in the middle of fast motion
would not be told from the motion by the replay); the load actuator presses with its configured 5 Hz
sine throughout.

Scores: top-1 accuracy over the single cases (the first effect named is the withheld one; for effect-free
cases: none named), the median held-out shrink of the gap over single cases with an effect, the
false-positive rate (effect-free cases with an effect named); pairs named as a set (exactly the two);
``initial_state`` named; outside cases right (no effect named, and the band reported as unexplained holds
at least ``BAND_HOLDS`` of the held-out energy of what the disturbance leaves in the calibrated twin's
residual, :func:`visible_disturbance`), and whether their coherence with the drive
was told right; the coverage of the parameter intervals (:mod:`rtloop.diagnose.bootstrap`): how often an
interval of a correctly named effect holds the true value, over the quantities the data can identify
(:data:`COMPARED`); and the confusion tables.

Seeds: case ``seed`` of kind k draws from ``numpy.random.default_rng([k-specific, seed])``; ``first_seed``
moves the whole set, so that settings chosen on one set of seeds are scored on another.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtloop import signals
from rtloop.config import embedded_rig
from rtloop.diagnose import CASE_KINDS
from rtloop.diagnose.replay import Hold
from rtloop.diagnose.twin import Twin, quiet
from rtloop.signals import Piecewise, Waveform
from rtloop.telemetry.tables import Trace
from sim_backends.config import EFFECT_NAMES, PlantConfig
from sim_backends.effects import EFFECTS, with_effect, without_effects

RECORD_S = 20.0
FADE_S = 0.05
RATE_HZ = 5000.0
NONE = "none"
OUTSIDE = "outside:"
PAIRS: tuple[tuple[str, str], ...] = (
    ("creep", "sensor_delay"),
    ("thermal_drift", "sensor_delay"),
    ("rate_dependence", "amplifier_lowpass"),
    ("creep", "resonance"),
    ("amplifier_slew", "sensor_delay"),
    ("load_coupling", "amplifier_lowpass"),
    ("initial_state", "creep"),
    ("initial_state", "thermal_drift"),
)
"""Pairs of effects a bench commonly shows together."""
BAND_HOLDS = 0.5
MIN_STEP_V = 5.0
DEFAULT_RIG = embedded_rig()


def excitation(rng: np.random.Generator, duration_s: float = RECORD_S, rate_hz: float = RATE_HZ) -> Waveform:
    """The self-test drive (see the module docstring), scaled to ``duration_s``; every step and segment
    starts on a sample instant of ``rate_hz`` (a step between samples cannot be placed by any replay)."""
    k = duration_s / RECORD_S

    def on_grid(t: float) -> float:
        return round(t * rate_hz) / rate_hz

    rest, steps_end, sweep_end = on_grid(1.0 * k), on_grid(6.0 * k), on_grid(13.0 * k)
    dwell = on_grid(0.25 * k)
    n_steps = round((steps_end - rest) / dwell)
    levels = rng.uniform(5.0, 95.0, n_steps)
    for i in range(1, n_steps):  # every step a step: at least MIN_STEP_V, so the replay sees it as one
        if abs(levels[i] - levels[i - 1]) < MIN_STEP_V:
            levels[i] = levels[i - 1] + (2.0 * MIN_STEP_V if levels[i - 1] < 50.0 else -2.0 * MIN_STEP_V)
    times = [on_grid(i * dwell) for i in range(n_steps)]
    steps = signals.Steps(times, levels.tolist(), 0.0)
    sweep = signals.Chirp(40.0, 5.0, 120.0, sweep_end - steps_end, 50.0)
    multi = signals.MultiSine([1.0] * 5, [3.0, 11.0, 29.0, 67.0, 131.0], 50.0)
    peak = float(np.max(np.abs(multi.sample(np.linspace(0, 1.0 / 3.0, 20000)) - 50.0)))
    multi = signals.MultiSine([45.0 / peak] * 5, [3.0, 11.0, 29.0, 67.0, 131.0], 50.0)
    return Piecewise(
        [
            (0.0, signals.Steps([0.0], [0.0], 0.0), 0.0),
            (rest, steps, 0.0),
            (steps_end, sweep, 0.0),
            (sweep_end, multi, FADE_S),
        ]
    )


def selftest_twin_config(rig: Path = DEFAULT_RIG) -> PlantConfig:
    """The self-test's twin: the rig's ``[plant]`` with every effect of the vocabulary off."""
    from rtloop.config import load_rig

    return without_effects(load_rig(rig).config.plant)


def selftest_twin() -> Twin:
    """The twin the self-test diagnoses against (noise and quantisation off)."""
    return Twin(
        quiet(selftest_twin_config()),
        DEFAULT_RIG.parent,
        "rig",
        f"{DEFAULT_RIG.name} [plant] with every effect off (noise and quantisation off)",
    )


@dataclass
class Case:
    """One self-test case: what was withheld (an effect, ``a+b``, ``none`` or ``outside:<kind>``), the
    seed, the true parameters per effect (or of the disturbance), and for an outside case the disturbance
    itself (µm)."""

    truth: str
    seed: int
    params: dict[str, dict[str, float]]
    disturbance: np.ndarray | None = None

    @property
    def effects(self) -> list[str]:
        """The withheld effects (none for effect-free and outside cases)."""
        if self.truth == NONE or self.truth.startswith(OUTSIDE):
            return []
        return self.truth.split("+")

    @property
    def kind(self) -> str:
        """The case's kind (:data:`CASE_KINDS`)."""
        return case_kind(self.truth)


def case_kind(truth: str) -> str:
    """The kind of a case label."""
    if truth.startswith(OUTSIDE):
        return "outside"
    if "+" in truth:
        return "pairs"
    if truth == "initial_state":
        return "initial_state"
    return "single"


def _stream(truth: str, seed: int) -> list[int]:
    """The case's random stream: single effects keep the streams of earlier self-tests."""
    if truth.startswith(OUTSIDE):
        from rtloop.diagnose.outside import KINDS

        return [200 + KINDS.index(truth[len(OUTSIDE) :]), seed]
    if "+" in truth:
        a, b = truth.split("+")
        return [100 + EFFECT_NAMES.index(a), 100 + EFFECT_NAMES.index(b), seed]
    return [EFFECT_NAMES.index(truth) + 1 if truth != NONE else 0, seed]


def make_case(truth: str, seed: int, duration_s: float = RECORD_S) -> tuple[Case, list[Trace]]:
    """The recording of one case (see the module docstring)."""
    from sim_backends.synthetic import synthesize

    base = selftest_twin_config()
    rng = np.random.default_rng(_stream(truth, seed))
    case = Case(truth, seed, {})
    cfg = base
    for name in case.effects:
        p = EFFECTS[name].sample(rng)
        cfg = with_effect(cfg, name, p)
        case.params[name] = {k: float(v) for k, v in p.model_dump().items() if k != "enabled"}
    cfg = cfg.model_copy(update={"seed": 1000 + seed})
    rec = synthesize(cfg, excitation(rng, duration_s), RATE_HZ, duration_s, DEFAULT_RIG.parent)
    x = rec["x_um"]
    if truth.startswith(OUTSIDE):
        from rtloop.diagnose.outside import disturb

        x, d, dp = disturb(truth[len(OUTSIDE) :], rec["t_s"], x, rec["x_true_um"], rng)
        case.params["disturbance"] = dp
        case.disturbance = d
    f = rec["f_n"] if np.all(np.isfinite(rec["f_n"])) else None
    tr = Trace(rec["t_s"], rec["u_v"], x, f, f"selftest:{truth}:{seed}")
    return case, [tr]


COMPARED: dict[str, tuple[str, ...]] = {
    "amplifier_slew": ("slew_v_per_s",),
    "initial_state": ("remanence_um",),
    "creep": ("creep_1s_pct",),
}
"""The quantities whose intervals are scored, where an effect's parameters are not what the data identify:
the slew rate I_max/C (the fit varies the current at the configured capacitance), the remanence of an
initial state (Bouc–Wen remembers one number, whatever path left it), the creep one second after a step
(the fit holds the longest time constant, which γ and the shortest then trade against). Every other
effect: its fitted parameters."""


def true_quantities(
    name: str, params: dict[str, float], others: dict[str, dict[str, float]] | None = None
) -> dict[str, float]:
    """The true values of what :data:`COMPARED` scores for effect ``name``; ``others``: the case's other
    effects (a remanence is read through them: creep's settled modes add γ·log₁₀(τ_max/τ_min)·n/(n − 1)
    of it)."""
    if name == "amplifier_slew":
        return {"slew_v_per_s": params["current_max_a"] / (params["capacitance_uf"] * 1e-6)}
    if name == "creep":
        from rtloop.diagnose.derived import creep_after_pct

        pct = creep_after_pct(
            params["gamma_per_decade"], params["tau_min_s"], params["tau_max_s"], int(params["n_modes"])
        )
        return {"creep_1s_pct": float(pct[0])}
    if name == "initial_state":
        from sim_backends.plant import Plant

        cfg = quiet(selftest_twin_config())
        for other, p in (others or {}).items():
            cfg = with_effect(cfg, other, p) if other != name and other in EFFECTS else cfg
        t, u = np.array([0.0, cfg.internal_step_s]), np.zeros(2)
        on = Plant(with_effect(cfg, name, params), DEFAULT_RIG.parent).simulate(t, u)["x_um"][0]
        off = Plant(cfg, DEFAULT_RIG.parent).simulate(t, u)["x_um"][0]
        return {"remanence_um": float(on - off)}
    return dict(params)


def coverage(res: dict[str, Any], case: Case) -> list[dict[str, Any]]:
    """For each correctly named effect of a case, each compared quantity: its true value, interval and
    whether the interval holds it."""
    out = []
    steps = {st["effect"]: st for st in res["verdict"].get("steps", [])}
    for name in case.effects:
        st = steps.get(name)
        if st is None:
            continue
        truth = true_quantities(name, case.params[name], case.params)
        for q in COMPARED.get(name, tuple(st["intervals"])):
            iv = st["derived_intervals"].get(q) if q in COMPARED.get(name, ()) else st["intervals"].get(q)
            if iv is None or q not in truth:
                continue
            out.append(
                {
                    "effect": name,
                    "quantity": q,
                    "true": truth[q],
                    "interval": iv,
                    "covered": bool(iv[0] <= truth[q] <= iv[1]),
                }
            )
    return out


def visible_disturbance(
    traces: list[Trace], disturbance: np.ndarray, twin: Twin, residuals: Sequence[np.ndarray], hold: Hold
) -> list[np.ndarray]:
    """What a disturbance (µm) leaves in the calibrated twin's residual ``residuals``: they less the
    residuals of the same twin calibrated on the recording without it. Calibration takes up part of it
    (a cubic of the reading: its drive-frequency part, by the gain and the loop shape), so the band a
    diagnosis can report is the band of what is left, not of the disturbance as added."""
    from rtloop.diagnose.dataset import make_dataset
    from rtloop.diagnose.fit import calibrate, score

    clean = [Trace(tr.t_s, tr.u_v, tr.x_um - disturbance, tr.f_n, tr.source) for tr in traces]
    data = make_dataset(clean, twin.config.internal_step_s, hold)
    cal, _ = calibrate(twin, data)
    return [r - r0 for r, r0 in zip(residuals, score(cal, data).residuals, strict=True)]


def run_case(args: tuple[str, int, float, Sequence[str] | None]) -> dict[str, Any]:
    """Generate and diagnose one case (in a worker process)."""
    import time

    from rtloop.diagnose.run import Options, diagnose
    from rtloop.diagnose.unexplained import spectrum

    truth, seed, duration_s, effects = args
    t0 = time.perf_counter()
    case, traces = make_case(truth, seed, duration_s)
    twin = selftest_twin()
    t1 = time.perf_counter()
    d = diagnose(traces, Options(twin=twin, effects=effects, progress=False))
    res = d.result
    v = res["verdict"]
    named = v["effects"]
    out: dict[str, Any] = {
        "truth": truth,
        "kind": case.kind,
        "seed": seed,
        "truth_params": case.params,
        "verdict": named,
        "first": named[0] if named else NONE,
        "shrink_pct": v["shrink_pct"],
        "fitted": v["params"],
        "steps": [
            {
                k: st[k]
                for k in (
                    "effect",
                    "closed_pct",
                    "closed_interval_pct",
                    "intervals",
                    "derived",
                    "derived_intervals",
                )
            }
            for st in v["steps"]
        ],
        "unexplained_pct": v["unexplained_pct"],
        "unexplained_band_hz": v.get("unexplained_band_hz"),
        "unexplained_coherent": v.get("unexplained_coherent"),
        "gap": res["gap"],
        "coverage": coverage(res, case),
        "seconds": time.perf_counter() - t1,
        "generate_seconds": t1 - t0,
    }
    if case.disturbance is not None:
        from rtloop.diagnose.outside import COHERENT

        band = v.get("unexplained_band_hz")
        held = raw = 0.0
        if band is not None:
            seen = visible_disturbance(traces, case.disturbance, twin, d.calibrated.residuals, d.data.hold)
            held = spectrum(seen, traces, d.data.splits, 0.0).share_in(band[0], band[1], excess=False)
            spec = spectrum([case.disturbance], traces, d.data.splits, 0.0)
            raw = spec.share_in(band[0], band[1], excess=False)
        kind = truth[len(OUTSIDE) :]
        out["band_holds"] = held
        out["band_holds_raw"] = raw
        out["right"] = not named and held >= BAND_HOLDS
        out["coherent_right"] = band is not None and bool(v.get("unexplained_coherent")) == COHERENT[kind]
    return out


def plan(
    effects: Sequence[str] | None, cases: Sequence[str] | None, seeds: int, first_seed: int = 0
) -> list[tuple[str, int]]:
    """The (truth, seed) cases of a self-test: ``cases`` the kinds (default: every kind, or without
    ``outside`` when ``effects`` narrows the test), ``effects`` the effects they may involve (pairs: both)."""
    from rtloop.diagnose.outside import KINDS

    kinds = (
        list(cases)
        if cases is not None
        else (list(CASE_KINDS) if effects is None else ["single", "pairs", "initial_state"])
    )
    allowed = list(effects) if effects is not None else list(EFFECT_NAMES)
    truths: list[str] = []
    if "single" in kinds:
        truths += [n for n in allowed if n != "initial_state"] + [NONE]
    if "initial_state" in kinds and "initial_state" in allowed:
        truths.append("initial_state")
    if "pairs" in kinds:
        truths += [f"{a}+{b}" for a, b in PAIRS if a in allowed and b in allowed]
    if "outside" in kinds:
        truths += [OUTSIDE + k for k in KINDS]
    return [(t, s) for t in truths for s in range(first_seed, first_seed + seeds)]


def _rate(flags: list[bool]) -> float:
    return float(np.mean(flags)) if flags else math.nan


def summarise(cases: list[dict[str, Any]], truths: Sequence[str]) -> dict[str, Any]:
    """The scores of the module docstring and the confusion tables."""
    single = [c for c in cases if c["kind"] == "single"]
    with_effect_cases = [c for c in single if c["truth"] != NONE]
    none_cases = [c for c in single if c["truth"] == NONE]
    pairs = [c for c in cases if c["kind"] == "pairs"]
    initial = [c for c in cases if c["kind"] == "initial_state"]
    outside = [c for c in cases if c["kind"] == "outside"]
    single_truths = [t for t in truths if case_kind(t) in ("single", "initial_state")]
    labels = [*single_truths, NONE] if NONE not in single_truths else list(single_truths)
    confusion = {t: {p: 0 for p in labels} for t in single_truths}
    for c in single + initial:
        confusion[c["truth"]][c["first"] if c["first"] in labels else NONE] += 1
    pair_table: dict[str, dict[str, int]] = {}
    for c in pairs:
        row = pair_table.setdefault(c["truth"], {"set": 0, "one of them": 0, "other": 0})
        got, want = set(c["verdict"]), set(c["truth"].split("+"))
        row["set" if got == want else "one of them" if got and got < want else "other"] += 1
    outside_table: dict[str, dict[str, int]] = {}
    for c in outside:
        row = outside_table.setdefault(c["truth"], {"right": 0, "effect named": 0, "band missed": 0})
        row["right" if c["right"] else "effect named" if c["verdict"] else "band missed"] += 1
    cov = [q for c in cases for q in c["coverage"]]
    return {
        "top1_accuracy": _rate([c["first"] == c["truth"] for c in single]),
        "median_shrink_pct": float(np.median([c["shrink_pct"] for c in with_effect_cases]))
        if with_effect_cases
        else math.nan,
        "false_positive_rate": _rate([bool(c["verdict"]) for c in none_cases]),
        "pairs_set_accuracy": _rate([set(c["verdict"]) == set(c["truth"].split("+")) for c in pairs]),
        "pairs_median_shrink_pct": float(np.median([c["shrink_pct"] for c in pairs])) if pairs else math.nan,
        "initial_state_named": _rate(["initial_state" in c["verdict"] for c in initial]),
        "initial_state_alone": _rate([c["verdict"] == ["initial_state"] for c in initial]),
        "outside_right": _rate([bool(c["right"]) for c in outside]),
        "outside_no_effect_named": _rate([not c["verdict"] for c in outside]),
        "outside_coherence_right": _rate([bool(c["coherent_right"]) for c in outside]),
        "interval_coverage": _rate([q["covered"] for q in cov]),
        "interval_coverage_n": len(cov),
        "confusion": confusion,
        "pairs_table": pair_table,
        "outside_table": outside_table,
        "median_seconds": float(np.median([c["seconds"] for c in cases])) if cases else math.nan,
        "max_seconds": float(np.max([c["seconds"] for c in cases])) if cases else math.nan,
    }


def selftest(
    effects: Sequence[str] | None = None,
    seeds: int = 5,
    duration_s: float = RECORD_S,
    workers: int = 2,
    progress: bool = True,
    cases: Sequence[str] | None = None,
    first_seed: int = 0,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """Every case of :func:`plan`, diagnosed on ``executor`` (any :class:`concurrent.futures.Executor` the
    caller owns; ``rtloop diagnose selftest --executor`` passes the one :mod:`rtloop.app.executors`
    opened), else on ``workers`` local processes. A case is one task that carries its truth, seed and
    duration and makes its own recording from them (its random numbers come from those alone), so the
    answers are the same on any executor; they come back in case order."""
    from tqdm import tqdm

    jobs = [(t, s, duration_s, None) for t, s in plan(effects, cases, seeds, first_seed)]
    truths = list(dict.fromkeys(t for t, *_ in jobs))
    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(jobs), desc="selftest", unit="case", disable=None if progress else True, leave=False)
    if executor is None and workers <= 1:
        for j in jobs:
            results.append(run_case(j))
            bar.update(1)
    else:
        ex = executor if executor is not None else ProcessPoolExecutor(max_workers=workers)
        try:
            futures = [ex.submit(run_case, j) for j in jobs]
            for fut in as_completed(futures):
                fut.result()
                bar.update(1)
            results = [f.result() for f in futures]
        finally:
            if executor is None:
                ex.shutdown()
    bar.close()
    out = summarise(results, truths)
    out["cases"] = results
    out["seeds"] = seeds
    out["first_seed"] = first_seed
    out["duration_s"] = duration_s
    out["rate_hz"] = RATE_HZ
    return out


SHORT = {
    "rate_dependence": "rate",
    "load_coupling": "load",
    "creep": "creep",
    "amplifier_lowpass": "a_lp",
    "amplifier_slew": "a_slew",
    "sensor_delay": "delay",
    "resonance": "reson",
    "thermal_drift": "drift",
    "sensor_gain_offset": "g_off",
    "initial_state": "init",
    NONE: "none",
}


def _pct(x: float | None, scale: float = 100.0) -> str:
    """A rate (scale 100) or a percentage (scale 1) for the text; '–' when there were no cases."""
    return "–" if x is None or not math.isfinite(x) else f"{scale * x:.1f} %"


def format_selftest(out: dict[str, Any]) -> str:
    """The self-test for people: the targets' figures and the confusion tables (singles: rows the withheld
    effect, columns the first effect named; pairs: named as the set, one of them only, otherwise; outside:
    right, an effect named, the band missing the disturbance)."""
    conf = out["confusion"]
    seeds = f"seeds {out['first_seed']}–{out['first_seed'] + out['seeds'] - 1}"
    lines = [
        f"self-test: {len(out['cases'])} cases ({seeds} per kind of case, {out['duration_s']:g} s at "
        f"{out['rate_hz']:g} Hz each)",
        f"  single effects: top-1 accuracy {_pct(out['top1_accuracy'])}, median held-out shrink "
        f"{_pct(out['median_shrink_pct'], 1.0)}, false positives {_pct(out['false_positive_rate'])} of "
        "effect-free cases",
        f"  pairs named as the set {_pct(out['pairs_set_accuracy'])} (median shrink "
        f"{_pct(out['pairs_median_shrink_pct'], 1.0)}); initial_state named "
        f"{_pct(out['initial_state_named'])}",
        f"  outside the vocabulary: right {_pct(out['outside_right'])}, no effect named "
        f"{_pct(out['outside_no_effect_named'])}, coherence with the drive told right "
        f"{_pct(out['outside_coherence_right'])}",
        f"  intervals hold the true value in {_pct(out['interval_coverage'])} of "
        f"{out['interval_coverage_n']} compared quantities of correctly named effects",
        f"  diagnosis time per case: median {out['median_seconds'] or 0.0:.1f} s, max "
        f"{out['max_seconds'] or 0.0:.1f} s",
    ]
    if conf:
        cols = list(next(iter(conf.values())))
        width = 7
        lines.append("confusion (rows: withheld effect; columns: first effect named):")
        lines.append(" " * 20 + "".join(f"{SHORT.get(c, c)[:width]:>{width}s}" for c in cols))
        for t in conf:
            lines.append(f"{t:20s}" + "".join(f"{conf[t][c]:>{width}d}" for c in cols))
    for title, table in (("pairs", out["pairs_table"]), ("outside the vocabulary", out["outside_table"])):
        if not table:
            continue
        cols = list(next(iter(table.values())))
        lines.append(f"{title}:" + " " * max(1, 38 - len(title)) + "".join(f"{c:>14s}" for c in cols))
        for t, row in table.items():
            lines.append(f"  {t:38s}" + "".join(f"{row[c]:>14d}" for c in cols))
    for c in out["cases"]:
        wrong = (
            (c["kind"] in ("single", "initial_state") and c["first"] != c["truth"])
            or (c["kind"] == "pairs" and set(c["verdict"]) != set(c["truth"].split("+")))
            or (c["kind"] == "outside" and not c["right"])
        )
        if wrong:
            extra = f", band {c['unexplained_band_hz']}" if c["kind"] == "outside" else ""
            lines.append(f"  miss: {c['truth']} seed {c['seed']} → {c['verdict'] or 'none'}{extra}")
    return "\n".join(lines)
