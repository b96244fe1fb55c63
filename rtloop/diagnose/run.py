"""``rtloop diagnose``: the sim-to-real gap of recorded data against a twin.

1. **Split** every recording into fitting and held-out time blocks (:mod:`rtloop.diagnose.split`).
2. **Gap**: held-out RMSE of the twin as configured, of the twin with its own parameters refitted on the
   fitting part (calibrated: what remains is structural), and the noise floor
   (:mod:`rtloop.diagnose.noise`), all in µm.
3. **Where**: the calibrated twin's held-out residual by band, region and time
   (:mod:`rtloop.diagnose.where`).
4. **Which**: every effect of the vocabulary the data can reveal is added in turn to the calibrated twin,
   fitted on the fitting part (:func:`rtloop.diagnose.fit.fit_effect`) and scored held out. Definitions:

   - *gap closed* by a candidate = (MSE_before − MSE_candidate) / (MSE_before − floor²) · 100 %: the share
     of the gap *above the noise floor*, in mean squared error (squares add for independent parts; RMSEs do
     not), MSE_before being the calibrated twin's;
   - *penalty*: candidates are ranked by gap closed − ``PENALTY_PCT`` percentage points per fitted
     parameter of the effect, unless the one closing most is significantly better on the held-out chunks
     than the first so ranked (the Wilcoxon test below between the two): the penalty decides between what
     the held-out data cannot tell apart (a sensor delay mimics an amplifier's low-pass to 98 %);
   - *significant*: the candidate closes at least ``MIN_CLOSED_PCT`` % of the gap and lowers the held-out
     MSE consistently, a one-sided Wilcoxon signed-rank test over the held-out chunks (about 0.1 s each)
     giving p < ``P_MAX``;
   - the structural gap itself is significant when the calibrated twin's held-out MSE exceeds floor² by
     more than ``MIN_EXCESS`` (its RMSE by about 10 %). Without a significant structural gap, or without
     a significant candidate, the answer is that the twin has no significant structural gap — not the least
     bad effect;
   - *explained*: the effects chosen must together close at least ``EXPLAINED_MIN_PCT`` % of the gap;
     otherwise none is named and the gap is unexplained: effects that mimic a disturbance from outside the
     vocabulary close a significant part of it (a third, a half), real ones close nearly all of theirs;
   - a second (third) effect is tried while the gap that remains is still significant (above the noise
     floor as the structural gap must be: however small a share of the first effect's it is), each
     candidate fitted *jointly* with the effects chosen so far (theirs refitted with its own,
     :func:`rtloop.diagnose.fit.fit_effect`; its search starting where its fit of the round before
     ended), and added when it closes a significant share of what remains,
     judged by the same rule and penalty against the twin with the effects chosen so far. Before the
     next round its joint fit is completed; an effect that, so completed, no longer passes the rule is
     dropped again. The chosen effects are reported in order, each with what it closed.

   An effect the data cannot reveal is reported as not identifiable: one needing a column the data lacks
   (``load_coupling`` without ``f_n``), and one a calibrated twin absorbs exactly
   (``sensor_gain_offset``: the weights take the gain, the zero the offset) when the twin was itself
   identified on this data. For a configured twin (rig or model file) such an effect is judged against the
   twin *as configured* instead: when there is no structural gap but the as-configured twin is
   significantly off, and the effect on the as-configured twin closes at least ``PARAMETRIC_CLOSED_PCT`` %
   of that gap, it is the answer (it cannot be told from a mis-set stack gain and zero).
5. **How far**: held-out RMSE before (calibrated; as configured for the last case) and after the chosen
   effects, the share of the gap closed (as above: *shrink*), the fitted parameters with their units.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.bootstrap import (
    LEVEL,
    Intervals,
    closed_interval,
    gain_offset_intervals,
    parameter_intervals,
    resamples,
)
from rtloop.diagnose.chain import (
    MAX_EFFECTS,
    MIN_CLOSED_PCT,
    MIN_EXCESS,
    P_MAX,
    PENALTY_PCT,
    Candidate,
    chain,
    gap_above_floor,
    gap_closed,
    paired_p,
    unit_of,
)
from rtloop.diagnose.dataset import Dataset, make_dataset
from rtloop.diagnose.derived import derived_of
from rtloop.diagnose.fit import (
    Scored,
    calibrate,
    fit_gain_offset,
    score,
)
from rtloop.diagnose.memo import forget
from rtloop.diagnose.noise import NoiseFloor, noise_floor
from rtloop.diagnose.replay import Hold
from rtloop.diagnose.split import describe, split_trace
from rtloop.diagnose.tasks import DataRecipe
from rtloop.diagnose.twin import Twin, make_twin, replay_zero_um
from rtloop.diagnose.unexplained import (
    COHERENT_MIN,
    REST_RATIO,
    Unexplained,
    narrowest_band,
    predictability,
    rest_ratio,
    spectrum,
)
from rtloop.diagnose.where import Place, dominant, localise
from rtloop.diagnose.words import format_text
from rtloop.errors import BadInputError
from rtloop.telemetry.tables import Trace
from sim_backends.config import EFFECT_NAMES
from sim_backends.effects import EFFECTS

FloatArray = NDArray[np.float64]

PARAMETRIC_CLOSED_PCT = 80.0
UNEXPLAINED_LARGE_PCT = 5.0
EXPLAINED_MIN_PCT = 75.0
MIN_SAMPLES = 400

DEFINITIONS = {
    "gap_closed_pct": "(MSE_before - MSE_candidate) / (MSE_before - noise_floor^2) * 100: the share of the "
    "gap above the noise floor, in mean squared error on the held-out part (the gap taken as at least "
    f"{100 * MIN_EXCESS:g} % of noise_floor^2)",
    "penalty": f"candidates are ranked by gap_closed_pct - {PENALTY_PCT:g} points per fitted effect "
    "parameter, unless the one closing most is significantly better on the held-out chunks",
    "significant": f"closes >= {MIN_CLOSED_PCT:g} % of the gap and lowers the held-out MSE "
    f"consistently: one-sided Wilcoxon signed-rank test over held-out chunks, p < {P_MAX:g}",
    "structural_gap": f"significant when the calibrated twin's held-out MSE exceeds noise_floor^2 by more "
    f"than {100 * MIN_EXCESS:g} %",
    "shrink_pct": "gap_closed_pct of the chosen effects together, against the twin before them",
    "explained": f"the chosen effects together close >= {EXPLAINED_MIN_PCT:g} % of the gap, else none is "
    "named",
    "chaining": "a further effect is tried while the remaining gap is significant, fitted jointly with the "
    "effects chosen so far, and accepted when it is significant against what remains; dropped again when, "
    "its joint fit completed before the next round, it no longer is",
    "unexplained_pct": "100 - shrink_pct: the share of the gap above the noise floor the chosen effects "
    "leave (0 when there is no significant structural gap and nothing is named: nothing to explain); "
    f"from {UNEXPLAINED_LARGE_PCT:g} % on, when the remainder is significant, unexplained_band_hz is "
    "the narrowest band holding 80 % of its energy above the noise and unexplained_coherent whether the "
    "drive predicts it (held out, nonlinear features: an unmodelled dynamic or nonlinearity; not: pickup, "
    "vibration)",
    "intervals": "95 % block bootstrap over the held-out chunks: one Gauss-Newton step of every fitted "
    "parameter per resample, widened to hold the fitted value",
}


@dataclass
class Options:
    """Settings of a diagnosis: the twin (``--twin``), how recorded inputs are replayed, which effects to
    try (default: the whole vocabulary), at most how many to chain, a progress bar, and where the candidates
    of a round are fitted side by side: ``executor``, any :class:`concurrent.futures.Executor` the caller
    owns (``rtloop diagnose --executor`` passes the one :mod:`rtloop.app.executors` opened), else a local
    pool of ``workers`` processes when ``workers`` > 1, else here. Each candidate task carries the data
    and the twin it starts from, so the answer is the same wherever it runs."""

    twin: str | Twin = "pi"
    hold: Hold = "spline"
    effects: Sequence[str] | None = None
    max_effects: int = MAX_EFFECTS
    progress: bool = True
    workers: int = 1
    executor: Executor | None = None


def check_traces(traces: list[Trace]) -> None:
    """Recordings long enough to split (bad input names the file)."""
    if not traces:
        raise BadInputError("--real", None, "expected at least one recording")
    for tr in traces:
        if len(tr) < MIN_SAMPLES:
            raise BadInputError(tr.source, None, f"expected at least {MIN_SAMPLES} samples, got {len(tr)}")
        d = np.diff(tr.t_s)
        if float(np.max(d)) > 1.5 * float(np.median(d)) + 1e-12:
            i = int(np.argmax(d)) + 1
            raise BadInputError(tr.source, f"line {i + 2}", "expected evenly spaced samples (a gap in t_s)")


def _progress(total: int, on: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="diagnose", unit="fit", disable=None if on else True, leave=False)


@dataclass
class Diagnosis:
    """A diagnosis: ``result`` (the JSON object, ``text`` for people included) and what the report plots —
    the data and the held-out scores of the twin as configured, calibrated and with the chosen effects."""

    result: dict[str, Any]
    data: Dataset
    as_configured: Scored
    calibrated: Scored
    final: Scored
    floor_um: float
    unexplained: Unexplained | None = None


def diagnose(traces: list[Trace], options: Options | None = None) -> Diagnosis:
    """The whole diagnosis (see the module docstring)."""
    opts = options or Options()
    start = time.perf_counter()
    check_traces(traces)
    forget()
    try:
        return _diagnose(traces, opts, start)
    finally:
        forget()  # a long-lived process (a dashboard, a campaign) need not hold this one's data


def _diagnose(traces: list[Trace], opts: Options, start: float) -> Diagnosis:
    splits = [split_trace(tr) for tr in traces]
    twin = opts.twin if isinstance(opts.twin, Twin) else make_twin(opts.twin, traces, [s.fit for s in splits])
    data = make_dataset(traces, twin.config.internal_step_s, opts.hold)
    recipe = DataRecipe(tuple(traces), twin.config.internal_step_s, opts.hold)
    if "f_n" in data.columns and twin.kind == "rig":
        twin.zero_um = replay_zero_um(twin.config)

    vocabulary = list(opts.effects) if opts.effects is not None else list(EFFECT_NAMES)
    in_twin = [n for n in vocabulary if getattr(twin.config, n).enabled]
    not_identifiable: list[dict[str, str]] = []
    structural: list[str] = []
    parametric: list[str] = []
    for n in vocabulary:
        e = EFFECTS[n]
        if n in in_twin:
            continue
        if not e.identifiable(data.columns):
            missing = [c for c in e.needs if c not in data.columns]
            not_identifiable.append({"effect": n, "reason": f"needs the {', '.join(missing)} column"})
        elif e.absorbed_by_calibration and twin.kind == "identified":
            not_identifiable.append(
                {
                    "effect": n,
                    "reason": "the twin was identified on this data: its weights and zero absorb it",
                }
            )
        elif e.absorbed_by_calibration:
            parametric.append(n)
        else:
            structural.append(n)

    bar = _progress(2 + len(structural) + len(parametric), opts.progress)
    s0 = score(twin, data)
    cal, _ = calibrate(twin, data)
    s1 = score(cal, data)
    bar.update(2)
    floor = noise_floor(traces, s1.residuals, splits)
    f2 = floor.floor_um**2
    data.floor_mse = f2
    structural_gap = s1.heldout_mse > (1.0 + MIN_EXCESS) * f2

    pool = list(structural)
    own_pool = opts.executor is None and opts.workers > 1 and len(pool) > 1
    workers: Executor | None = ProcessPoolExecutor(max_workers=opts.workers) if own_pool else opts.executor
    try:
        chosen, candidates = chain(
            pool, cal, s1, data, f2, structural_gap, opts.max_effects, workers, bar, recipe
        )
    finally:
        if own_pool and workers is not None:
            workers.shutdown()

    param_c: list[Candidate] = []
    for _ in parametric:  # sensor_gain_offset, the one effect calibration absorbs
        cf = fit_gain_offset(twin, data, s0.predictions)
        sc = score(cf.twin, data)
        param_c.append(Candidate(cf, sc, gap_closed(s0.heldout_mse, sc.heldout_mse, f2), paired_p(s0, sc), 1))
        bar.update(1)
    bar.close()
    candidates += param_c

    basis = "calibrated"
    before = s1
    short: list[Candidate] = []
    if chosen and gap_closed(s1.heldout_mse, chosen[-1].scored.heldout_mse, f2) < EXPLAINED_MIN_PCT:
        short, chosen = chosen, []  # together they explain a minority of the gap: a guess, not a verdict
    if chosen:
        after = chosen[-1].scored
        effects = [c.fit.effect for c in chosen]
    else:
        effects = []
        after = s1
        as_conf_gap = s0.heldout_mse > (1.0 + MIN_EXCESS) * f2
        for c in param_c:
            if as_conf_gap and c.p_value < P_MAX and c.gap_closed_pct >= PARAMETRIC_CLOSED_PCT:
                effects, after, before, basis = [c.fit.effect], c.scored, s0, "as_configured"
                chosen = [c]
    shrink = gap_closed(before.heldout_mse, after.heldout_mse, f2) if effects else 0.0
    places = localise(before.residuals, traces, splits)
    un = unexplained_part(before, after, floor.floor_um, data)
    if not effects and not structural_gap:
        un.pct = 0.0  # the gap is within the noise: nothing above the floor is left unexplained
    steps = _steps(chosen, basis, s1, before, f2, data, twin, s0, after)
    result = _result(
        traces,
        splits,
        twin,
        cal,
        data,
        s0,
        s1,
        floor,
        structural_gap,
        places,
        candidates,
        chosen,
        effects,
        before,
        after,
        shrink,
        basis,
        in_twin,
        not_identifiable,
        un,
        steps,
        short,
    )
    result["seconds"] = time.perf_counter() - start
    result["text"] = format_text(result)
    return Diagnosis(result, data, s0, s1, after, floor.floor_um, un)


def _params_of(chosen: list[Candidate]) -> dict[str, dict[str, float]]:
    """Each chosen effect's parameters in the final twin (later rounds refit the earlier effects)."""
    if not chosen:
        return {}
    final = chosen[-1].fit.twin.config
    return {
        c.fit.effect: {k: float(getattr(getattr(final, c.fit.effect), k)) for k in c.fit.params}
        for c in chosen
    }


def unexplained_part(before: Scored, after: Scored, floor_um: float, data: Dataset) -> Unexplained:
    """What the chosen effects leave (:mod:`rtloop.diagnose.unexplained`): its share of the gap; when that
    is at least ``UNEXPLAINED_LARGE_PCT`` % and the remainder is itself significantly above the noise floor,
    the band holding most of it and whether the drive predicts it."""
    f2 = floor_um**2
    pct = max(0.0, min(100.0, 100.0 - gap_closed(before.heldout_mse, after.heldout_mse, f2)))
    spec = spectrum(after.residuals, data.traces, data.splits, floor_um)
    if pct < UNEXPLAINED_LARGE_PCT or not after.heldout_mse > (1.0 + MIN_EXCESS) * f2:
        return Unexplained(pct, None, None, None, spec)
    band = narrowest_band(spec)
    if band is None:
        return Unexplained(pct, None, None, None, spec)
    pr = predictability(after.residuals, after.predictions, data.traces, data.splits, band, floor_um)
    rr = rest_ratio(after.residuals, data.traces, data.splits, band, floor_um)
    coherent = pr >= COHERENT_MIN or (rr is not None and rr < REST_RATIO)
    return Unexplained(pct, band, coherent, pr, spec, rr)


def _steps(
    chosen: list[Candidate],
    basis: str,
    s1: Scored,
    before: Scored,
    f2: float,
    data: Dataset,
    twin: Twin,
    s0: Scored,
    after: Scored,
) -> list[dict[str, Any]]:
    """The chosen effects in order, each with what it closed (of the whole gap and of what remained) and
    its parameters, with intervals (:mod:`rtloop.diagnose.bootstrap`)."""
    if not chosen:
        return []
    weights = resamples(before.chunk_mse.size)
    if basis == "as_configured":
        c = chosen[0]
        g, o = c.fit.params["gain_error"], c.fit.params["offset_um"]
        box = gain_offset_intervals(s0.predictions, data, g, o, weights)
        iv = Intervals({c.fit.effect: box}, {})
    else:
        iv = parameter_intervals(chosen[-1].fit.twin, [c.fit.effect for c in chosen], data, weights)
    params = _params_of(chosen)
    out = []
    prev = before
    for c in chosen:
        name = c.fit.effect
        derived = c.fit.derived if c is chosen[-1] else derived_of(name, chosen[-1].fit.twin)
        out.append(
            {
                "effect": name,
                "round": c.round,
                # of the whole gap (the steps' shares add up to the shrink) and of what remained before it
                "closed_pct": 100.0
                * (prev.heldout_mse - c.scored.heldout_mse)
                / gap_above_floor(before.heldout_mse, f2),
                "closed_interval_pct": list(closed_interval(prev, c.scored, f2, weights, MIN_EXCESS)),
                "closed_of_remaining_pct": c.gap_closed_pct,
                "p_value": c.p_value,
                "params": params[name],
                "intervals": {k: list(v) for k, v in iv.params.get(name, {}).items()},
                "units": {k: unit_of(name, k) for k in params[name]},
                "derived": derived,
                "derived_intervals": {k: list(v) for k, v in iv.derived.get(name, {}).items()},
            }
        )
        prev = c.scored
    out[-1]["shrink_interval_pct"] = list(closed_interval(before, after, f2, weights, MIN_EXCESS))
    return out


def _result(
    traces: list[Trace],
    splits: list[Any],
    twin: Twin,
    cal: Twin,
    data: Dataset,
    s0: Scored,
    s1: Scored,
    floor: NoiseFloor,
    structural_gap: bool,
    places: list[Place],
    candidates: list[Candidate],
    chosen: list[Candidate],
    effects: list[str],
    before: Scored,
    after: Scored,
    shrink: float,
    basis: str,
    in_twin: list[str],
    not_identifiable: list[dict[str, str]],
    un: Unexplained,
    steps: list[dict[str, Any]],
    short: list[Candidate],
) -> dict[str, Any]:
    if effects:
        answer = " + ".join(effects)
    elif short:
        best = " + ".join(c.fit.effect for c in short)
        closed = gap_closed(s1.heldout_mse, short[-1].scored.heldout_mse, floor.floor_um**2)
        answer = (
            f"no effect of the vocabulary explains the structural gap: the best, {best}, close only "
            f"{closed:.0f} % of it together (at least {EXPLAINED_MIN_PCT:g} % needed)"
        )
    elif structural_gap:
        answer = "no effect of the vocabulary closes a significant part of the structural gap"
    elif s0.heldout_mse > (1.0 + MIN_EXCESS) * floor.floor_um**2:
        answer = "no significant structural gap: the twin's own parameters, refitted, close the gap"
    else:
        answer = "no significant structural gap"
    return {
        "twin": {"label": twin.label, "kind": twin.kind, "notes": twin.notes},
        "split": describe(splits, traces),
        "replay": data.hold,
        "gap": {
            "as_configured_rmse_um": s0.heldout_rmse_um,
            "calibrated_rmse_um": s1.heldout_rmse_um,
            "noise_floor_um": floor.floor_um,
            "noise_floor_method": floor.method,
            "noise_quiescent_um": floor.quiescent_um,
            "noise_high_frequency_um": floor.high_frequency_um,
            "structural_gap_significant": structural_gap,
        },
        "where": [p.as_dict() for p in places],
        "where_words": dominant(places),
        "candidates": [c.as_dict() for c in sorted(candidates, key=lambda c: (c.round, -c.penalised_pct))],
        "in_twin": in_twin,
        "not_identifiable": not_identifiable,
        "verdict": {
            "effects": effects,
            "answer": answer,
            "against": basis,
            "heldout_rmse_before_um": before.heldout_rmse_um,
            "heldout_rmse_after_um": after.heldout_rmse_um,
            "shrink_pct": shrink,
            "shrink_interval_pct": steps[-1]["shrink_interval_pct"] if steps else None,
            "params": _params_of(chosen),
            "steps": steps,
            "interval_level": LEVEL,
            "unexplained_pct": un.pct,
            **(
                {
                    "unexplained_band_hz": list(un.band_hz),
                    "unexplained_coherent": un.coherent,
                    "unexplained_predictability": un.predictability,
                    "unexplained_rest_ratio": un.rest_ratio,
                }
                if un.band_hz is not None
                else {}
            ),
        },
        "definitions": DEFINITIONS,
    }


__all__ = ["DEFINITIONS", "Diagnosis", "Options", "diagnose", "format_text"]
