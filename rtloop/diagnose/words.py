"""The words of a diagnosis (:mod:`rtloop.diagnose.run`): how the text summary and the report name an
effect's parameters, say a quantity with its interval ("sensor delay 0.71 ms (0.68–0.74)"), each accepted
effect with what it closed, and what remains unexplained."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

PHRASES: dict[tuple[str, str], str] = {
    ("rate_dependence", "half_width_um_per_kv_s"): "loop half-width per kV/s",
    ("rate_dependence", "threshold_v"): "corner",
    ("rate_dependence", "rate_tau_s"): "rate filter",
    ("load_coupling", "gain_change_per_kn"): "gain change per kN",
    ("load_coupling", "compliance_um_per_kn"): "load-branch compliance",
    ("load_coupling", "threshold_n"): "load threshold",
    ("creep", "gamma_per_decade"): "creep per decade",
    ("creep", "tau_min_s"): "shortest time constant",
    ("creep", "tau_max_s"): "longest time constant",
    ("amplifier_lowpass", "bandwidth_hz"): "amplifier bandwidth",
    ("amplifier_lowpass", "damping_ratio"): "damping ratio",
    ("amplifier_slew", "slew_v_per_s"): "amplifier slew rate",
    ("sensor_delay", "delay_s"): "sensor delay",
    ("resonance", "f_res_hz"): "resonance",
    ("resonance", "damping_ratio"): "damping ratio",
    ("thermal_drift", "rate_um_per_s"): "drift rate",
    ("thermal_drift", "tau_s"): "time constant",
    ("sensor_gain_offset", "gain_error"): "sensor gain error",
    ("sensor_gain_offset", "offset_um"): "sensor offset",
    ("initial_state", "remanence_um"): "remanence",
    ("initial_state", "first_turn_v"): "earlier drive to",
    ("initial_state", "last_turn_v"): "then to",
}
"""How the text names an effect's parameters (its own words; the JSON keeps the field names)."""

HIDDEN = {("amplifier_slew", "current_max_a"), ("initial_state", "last_turn_v")}
"""Parameters the words leave to their derived quantity (the slew rate says what the current does; an
initial state's path is said once, with the remanence)."""

_SCALES: dict[str, list[tuple[float, str]]] = {
    "s": [(1e-3, "µs"), (1.0, "ms"), (math.inf, "s")],
    "Hz": [(1e3, "Hz"), (math.inf, "kHz")],
    "V/s": [(1e3, "V/s"), (math.inf, "kV/s")],
    "A": [(1.0, "mA"), (math.inf, "A")],
}
_FACTORS = {
    "µs": 1e6,
    "ms": 1e3,
    "s": 1.0,
    "Hz": 1.0,
    "kHz": 1e-3,
    "V/s": 1.0,
    "kV/s": 1e-3,
    "mA": 1e3,
    "A": 1.0,
}


def quantity_words(value: float, unit: str, interval: Sequence[float] | None = None) -> str:
    """``value`` with its unit scaled for reading (0.00071 s → 0.71 ms), to three significant figures or as
    many as its interval needs to show its ends apart, with the interval in the same unit:
    '0.71 ms (0.68–0.74)'."""
    shown = unit
    factor = 1.0
    for limit, name in _SCALES.get(unit, []):
        if abs(value) < limit:
            shown, factor = name, _FACTORS[name]
            break
    digits = 3
    if interval is not None:
        width = abs(interval[1] - interval[0])
        size = max(abs(value), abs(interval[0]), abs(interval[1]))
        if width > 0 and size > 0:
            digits = int(min(8, max(3, math.ceil(math.log10(size / width)) + 2)))
    text = f"{value * factor:.{digits}g}" + (f" {shown}" if shown else "")
    if interval is not None:
        sep = " to " if min(interval) < 0 else "–"  # '−1.6–−0.9' reads as a subtraction
        text += f" ({interval[0] * factor:.{digits}g}{sep}{interval[1] * factor:.{digits}g})"
    return text


_DERIVED_UNITS = {"slew_v_per_s": "V/s", "remanence_um": "µm"}


def step_words(st: dict[str, Any]) -> str:
    """One chosen effect in words: its parameters with their intervals and what it closed."""
    name = st["effect"]
    parts = []
    for k, val in st.get("derived", {}).items():
        iv = st.get("derived_intervals", {}).get(k)
        parts.append(f"{PHRASES.get((name, k), k)} {quantity_words(val, _DERIVED_UNITS.get(k, ''), iv)}")
    for k, val in st["params"].items():
        if (name, k) in HIDDEN:
            continue
        iv = st.get("intervals", {}).get(k)
        words = PHRASES.get((name, k), k.replace("_", " "))
        if name == "initial_state":  # the path the memory came from, as one phrase
            last = st["params"].get("last_turn_v")
            reversed_ = last is not None and last * val < 0  # on the same side it is no turning point
            parts.append(
                f"as left by an earlier drive to {val:.3g} V" + (f", then {last:.3g} V" if reversed_ else "")
            )
            continue
        parts.append(f"{words} {quantity_words(val, st['units'].get(k, ''), iv)}")
    ci = st.get("closed_interval_pct")
    iv = f" ({ci[0]:.1f}–{ci[1]:.1f})" if ci else ""
    if abs(st["closed_pct"] - st["closed_of_remaining_pct"]) < 0.05:
        closed = f"closed {st['closed_pct']:.1f} %{iv} of the gap"
    else:
        closed = (
            f"closed {st['closed_pct']:.1f} % of the gap, {st['closed_of_remaining_pct']:.1f} %{iv} of what "
            "remained before it"
        )
    return f"{name}: " + ", ".join(parts) + f"; {closed}"


def unexplained_words(v: dict[str, Any]) -> str:
    """What remains, in words."""
    text = f"unexplained: {v['unexplained_pct']:.1f} % of the gap above the noise floor"
    band = v.get("unexplained_band_hz")
    if band is not None:
        kind = (
            "coherent with the drive: an unmodelled dynamic or nonlinearity"
            if v.get("unexplained_coherent")
            else "not coherent with the drive: input-independent (pickup, vibration, noise)"
        )
        why = f"the drive predicts {100 * (v.get('unexplained_predictability') or 0.0):.0f} % of it"
        rr = v.get("unexplained_rest_ratio")
        if rr is not None:
            why += f"; while the drive rests it has {100 * rr:.0f} % of its energy"
        text += f", most of it in {band[0]:.4g}–{band[1]:.4g} Hz, {kind} ({why})"
    return text


def format_text(r: dict[str, Any]) -> str:
    """The result for people."""
    from rtloop.diagnose.run import MIN_CLOSED_PCT, P_MAX, PENALTY_PCT

    g, v, sp = r["gap"], r["verdict"], r["split"]
    lines = [
        f"twin: {r['twin']['label']}",
        f"split: {sp['fit_samples']} fitting and {sp['heldout_samples']} held-out samples "
        f"({sp['heldout_share_pct']:.0f} % held out: {sp['method']}); inputs replayed: {r['replay']}",
        f"gap (held-out RMSE): as configured {g['as_configured_rmse_um']:.4g} µm, calibrated "
        f"{g['calibrated_rmse_um']:.4g} µm, noise floor {g['noise_floor_um']:.4g} µm "
        f"({g['noise_floor_method']})"
        + ("" if g["structural_gap_significant"] else " — no significant structural gap"),
    ]
    if r["where_words"]:
        lines.append("where: " + "; ".join(r["where_words"]))
    lines.append("candidates (held-out, gap closed above the noise floor, penalised, p):")
    for c in r["candidates"]:
        ps = ", ".join(
            f"{k} {val:.4g}{(' ' + c['units'][k]) if c['units'][k] else ''}" for k, val in c["params"].items()
        )
        mark = (
            "*" if c["effect"] in v["effects"] and c["round"] == v["effects"].index(c["effect"]) + 1 else " "
        )
        tag = f" [against the twin {c['against'].replace('_', ' ')}]" if c["against"] != "calibrated" else ""
        rd = f" (round {c['round']})" if c["round"] > 1 else ""
        lines.append(
            f" {mark} {c['effect']:20s} {c['heldout_rmse_um']:.4g} µm  {c['gap_closed_pct']:7.1f} %  "
            f"{c['penalised_pct']:7.1f}  p={c['p_value']:.1e}{rd}{tag}  [{ps}]"
        )
    for n in r["not_identifiable"]:
        lines.append(f"   {n['effect']:20s} not identifiable: {n['reason']}")
    for n in r["in_twin"]:
        lines.append(f"   {n:20s} already in the twin")
    lines.append(f"verdict: {v['answer']}")
    if v["effects"]:
        si = v.get("shrink_interval_pct")
        lines.append(
            f"  held-out RMSE {v['heldout_rmse_before_um']:.4g} → {v['heldout_rmse_after_um']:.4g} µm "
            f"(against the twin {v['against'].replace('_', ' ')}); {v['shrink_pct']:.1f} % of the gap above "
            "the noise floor closed" + (f" ({si[0]:.1f}–{si[1]:.1f})" if si else "")
        )
    for k, st in enumerate(v.get("steps", []), 1):
        lines.append(f"  {k}. {step_words(st)}")
    lines.append("  " + unexplained_words(v))
    lines.append(
        "definitions: gap closed = (MSE before − MSE after)/(MSE before − floor²); significant: ≥ "
        f"{MIN_CLOSED_PCT:g} % closed and Wilcoxon p < {P_MAX:g} over held-out chunks; penalty "
        f"{PENALTY_PCT:g} points per fitted parameter"
    )
    lines.append(f"({r.get('seconds', math.nan):.1f} s)")
    return "\n".join(lines)
