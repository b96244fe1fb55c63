"""``rtloop bench paper [--rig RIG.toml]``: the paper's Tables 1 and 2, the dynamic excitations and the
baselines, on the default simulated rig (``configs/sim.toml``) or on any rig with a ``[plant]`` (a
commissioned ``DIR/rig.toml``), run on that plant (its twin: the ``sim`` driver, the rig's loop period,
safety, model and gains; the virtual clock).

Which signals do what (``signals`` in the result):

- **identify** — the rig's model (``controller.model``) was fitted on the record its file names: for the
  shipped and commissioned rigs the identification excitation of ``rtloop commission`` (amplitude ladder,
  minor loops, steps, log sweeps, multisines; ``rtloop.app.design``), never a fixed-frequency sine;
- **tune** — the MRAC gains and lead by ``rtloop tune --criterion tracking`` (a log sweep across the band,
  the load stack on its own multisine); the PID baseline's gains by the same test, here;
- **score** — everything below: fixed-frequency sines with the load locked to them, on a plant noise seed
  the identification never saw.

- **Table 1** — the model against the plant: u = 50 + 50 sin(2πft) V (the paper's 50 sin(2πft) shifted by
  50 V, because the stack takes −20 … 120 V) with a sinusoidal load of the same frequency (the load stack
  driven 50 ± 50 V), at 5, 20, 50, 100 Hz; and under the paper's dynamic excitation (a sine whose
  frequency sweeps 5 → 100 → 5 Hz). Errors over t ∈ [0.5 s, end) of each record, the model simulated
  from the record's start (from rest: the plant's creep, outside the CRPI family, builds up from zero).
- **Table 2** — closed-loop control error x − x_d, the rig's MRAC at its loop rate on the virtual clock,
  tracking x_d = 45 + 20 sin(2πft) µm (the reference model is the planned trajectory itself, x_m = x_d:
  (35)'s 8.8 Hz bandwidth cannot follow 100 Hz), the load of the same frequency; at the published 5, 20,
  50, 100 Hz and at frequencies between and around them that the paper did not publish, compared with the
  paper's figures interpolated in frequency (``rtloop.paperdata``); plus the time-varying sine
  (5 → 100 → 5 Hz) and a 10 Hz triangle, both 20 µm about 45 µm. Errors over t ∈ [0.5 s, end).
- **Baselines** — the same sines for the open-loop inverse-CRPI feedforward alone (the same model and
  lead) and for a PID with anti-windup and a derivative filter, no hysteresis model.

The paper reports "average error" larger than RMSE in several rows (impossible for a mean of |e|); its
figures are printed as given.
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtloop.app.executors import ExecutorSpec, open_executor
from rtloop.config import embedded_rig
from rtloop.errors import BadInputError
from rtloop.paperdata import PAPER, PUBLISHED_HZ, interpolated

FREQS_HZ = PUBLISHED_HZ
BETWEEN_HZ = (4.0, 7.0, 10.0, 14.0, 17.0, 23.0, 30.0, 40.0, 45.0, 55.0, 63.0, 77.0, 90.0, 110.0)
"""Table 2 also here: between the published four and around them (the paper did not publish these)."""
QUICK_BETWEEN_HZ = (7.0, 70.0)
SEED_OFFSET = (
    11  # the plant's noise seed in every scored run: the rig's + 11, one the identification never saw
)
SCORE_FROM_S = 0.5
AMPLITUDE_UM, OFFSET_UM = 20.0, 45.0
__all__ = ["PAPER", "format_text", "run"]


@dataclass(frozen=True)
class BenchRig:
    """The rig the bench runs: its file, the sections swapped in (a ``sim`` driver for a rig on other
    hardware: its twin), the scoring seed. Picklable: the cases carry it to the workers."""

    path: str
    replace: dict[str, Any] | None
    seed: int
    overrides: tuple[str, ...] = ()

    def load(self, overrides: list[str], replace: dict[str, Any] | None = None) -> Any:
        from rtloop.config import load_rig

        sections = {**(self.replace or {}), **(replace or {})}
        return load_rig(self.path, [*self.overrides, f"plant.seed={self.seed}", *overrides], sections or None)


def bench_rig(rig_path: str | Path | None, overrides: tuple[str, ...] = ()) -> BenchRig:
    """The rig to bench (None: the embedded default) with ``--set`` ``overrides`` (e.g. the paper's law
    alone: ``controller.delay_compensation='none'`` and its gains); bad input unless it has a ``[plant]``
    and a model."""
    from rtloop.config import load_rig

    path = Path(rig_path) if rig_path is not None else embedded_rig()
    rig = load_rig(path, list(overrides))
    if "plant" not in rig.raw:
        raise BadInputError(
            str(path), "plant", "the paper bench runs on the rig's [plant]; this rig has none"
        )
    model = rig.config.controller.model
    if not model or not rig.resolve(model).is_file():
        raise BadInputError(str(path), "controller.model", "the paper bench needs the rig's model file")
    replace = None if rig.config.driver.kind == "sim" else {"driver": {"kind": "sim"}}
    if replace is not None:  # the twin: the same rig on its own [plant]
        load_rig(path, list(overrides), replace)
    return BenchRig(str(path), replace, rig.config.plant.seed + SEED_OFFSET, tuple(overrides))


def _errors(pred: np.ndarray, meas: np.ndarray) -> dict[str, float]:
    e = np.asarray(pred, dtype=float) - np.asarray(meas, dtype=float)
    return {"mean_abs_um": float(np.mean(np.abs(e))), "rmse_um": float(np.sqrt(np.mean(e * e)))}


# ------------------------------------------------------------------------------------------- Table 1
def _table1_case(case: tuple[BenchRig, str, float]) -> dict[str, Any]:
    from rtloop.identify.modelfile import load_model
    from rtloop.signals import Sine, TimeVaryingSine, Waveform
    from sim_backends.synthetic import synthesize

    brig, kind, f = case
    load_f = f if kind == "sine" else 5.0
    rig = brig.load([f"plant.load_actuator.signal.freq_hz={load_f}"])
    model = load_model(rig.resolve(rig.config.controller.model or "sim-model.json"))
    wave: Waveform
    if kind == "sine":
        wave, duration = Sine(50.0, f, 50.0, phase_rad=-math.pi / 2), 2.0
    else:
        wave, duration = TimeVaryingSine(50.0, 5.0, 100.0, 2.0, 50.0, ramp_s=0.05), 2.5
    d = synthesize(rig.config.plant, wave, 10_000.0, duration, rig.base_dir)
    z = model.simulate(d["t_s"], d["u_v"], d["f_n"])
    m = d["t_s"] >= SCORE_FROM_S
    row: dict[str, Any] = {"freq_hz": f} if kind == "sine" else {"excitation": "tv_sine 5-100 Hz"}
    row.update(_errors(z[m], d["x_um"][m]))
    return row


# ------------------------------------------------------------------------------------------- Table 2
def _reference(kind: str, f: float) -> dict[str, Any]:
    common = {"amplitude_um": AMPLITUDE_UM, "offset_um": OFFSET_UM, "ramp_s": 0.1}
    if kind == "sine":
        return {"kind": "sine", "freq_hz": f, **common}
    if kind == "tv_sine":
        return {"kind": "tv_sine", "f0_hz": 5.0, "f1_hz": 100.0, "period_s": 2.0, **common}
    return {"kind": "triangle", "freq_hz": f, **common}


def _table2_case(case: tuple[BenchRig, str, str, float, tuple[str, ...]]) -> dict[str, Any]:
    from rtloop.app.run import run_rig
    from rtloop.telemetry.recording import read_recording

    brig, controller, kind, f, extra = case
    duration = 2.5 if kind == "tv_sine" else 1.5
    load_f = f if kind == "sine" else 5.0
    overrides = [
        "loop.clock='virtual'",
        f"loop.duration_s={duration}",
        f"plant.load_actuator.signal.freq_hz={load_f}",
        f"controller.kind='{controller}'",
        "controller.reference_model.kind='trajectory'",
        *extra,
    ]
    rig = brig.load(overrides, {"reference": _reference(kind, f)})
    with tempfile.TemporaryDirectory(prefix="rtloop-bench-") as tmp:
        rec_path = Path(tmp) / "run.rtrec"
        summary, code = run_rig(rig, rec_path, quiet=True)
        cols = read_recording(rec_path).columns
    t, x, ref = cols["t_s"], cols["x_um"], cols["ref_um"]
    m = (t >= SCORE_FROM_S) & (t < duration)
    row: dict[str, Any] = {"freq_hz": f} if kind == "sine" else {"reference": kind}
    if code != 0 or not np.all(np.isfinite(x[m])):
        row.update(
            {"mean_abs_um": math.inf, "rmse_um": math.inf, "fault": [x["kind"] for x in summary["faults"]]}
        )
        return row
    row.update(_errors(x[m], ref[m]))
    return row


def _beside(rows: list[dict[str, Any]], paper: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for row, ref in zip(rows, paper, strict=True):
        out.append(
            {
                **row,
                "paper_mean_abs_um": ref["mean_abs_um"],
                "paper_rmse_um": ref["rmse_um"],
                "vs_paper_rmse": row["rmse_um"] / ref["rmse_um"],
            }
        )
    return out


def _interpolated(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for row in rows:
        paper = interpolated("table2", "rmse_um", row["freq_hz"])
        out.append(
            {
                **row,
                "paper_rmse_interpolated_um": paper,
                "vs_paper_rmse": row["rmse_um"] / paper,
                "at_most_half": row["rmse_um"] <= 0.5 * paper,
            }
        )
    return out


def pid_baseline(brig: BenchRig, quick: bool, executor: Executor) -> dict[str, Any]:
    """The PID baseline's gains: the tracking test of ``rtloop tune`` (a log sweep; not the scored
    sines), the same ±20 % margin."""
    from rtloop.app.tune_tracking import tune_pid

    kp = (0.3, 1.0) if quick else None
    ki = (0.2, 0.5) if quick else None
    res = tune_pid(
        brig.path,
        [*brig.overrides, f"plant.seed={brig.seed - SEED_OFFSET}"],
        brig.replace,
        executor=executor,
        kp_grid=kp,
        ki_fractions=ki,
    )
    return {
        **res.params,
        "chosen_on": "tracking sweep (rtloop tune --criterion tracking)",
        "merit_um": res.best.merit_um,
    }


def controller_step_us(brig: BenchRig, n: int = 50_000) -> dict[str, float]:
    """Per-tick cost of the rig's controller (MRAC + inverse CRPI), through Python as the loop calls it,
    on a 100 Hz, 20 µm tracking stream: p50, p99, p99.9 (µs)."""
    import time

    from drivers.base import Measurement
    from rtloop.app.wiring import build_controller

    rig = brig.load(["controller.reference_model.kind='trajectory'", "controller.kind='mrac'"])
    cfg = rig.config
    ctrl = build_controller(rig)
    m = Measurement()
    T = cfg.loop.period_s
    refs = [OFFSET_UM + AMPLITUDE_UM * math.sin(2 * math.pi * 100.0 * i * T) for i in range(n)]
    loads = [300.0 + 100.0 * math.sin(2 * math.pi * 100.0 * i * T) for i in range(n)]
    times = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        m.t_s, m.x_um, m.f_n = i * T, refs[i - 1] if i else OFFSET_UM, loads[i]
        t0 = clock()
        ctrl.step(refs[i], m)
        times[i] = clock() - t0
    us = times[1000:] / 1e3  # after the first calls (caches, branch predictors)
    return {
        "p50": float(np.percentile(us, 50)),
        "p99": float(np.percentile(us, 99)),
        "p999": float(np.percentile(us, 99.9)),
        "n": int(us.size),
    }


def signals(brig: BenchRig) -> dict[str, Any]:
    """Which signals identified the model, chose the gains, and score (see the module docstring)."""
    import json

    rig = brig.load([])
    model_path = rig.resolve(rig.config.controller.model or "")
    fit: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        fit = json.loads(model_path.read_text(encoding="utf-8")).get("fit", {}) or {}
    excitation = fit.get("excitation")
    return {
        "identify": {
            "model": str(model_path),
            "data": [d.get("path") for d in fit.get("data", []) if isinstance(d, dict)],
            "excitation": [s["name"] for s in excitation["segments"]] if excitation else None,
            "sines_at_scored_frequencies": False if excitation else None,
        },
        "tune": "the rig's k, s, lag_s (rig file comments: rtloop tune --criterion tracking, a log sweep); "
        "the PID baseline's gains here, on the same sweep",
        "score": "fixed-frequency sines with the load locked to them (Tables 1-2), the tv_sine, a triangle; "
        f"plant seed {brig.seed}",
    }


def run(
    quick: bool = False,
    executor: str | ExecutorSpec | None = None,
    rig: str | Path | None = None,
    overrides: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Every figure of the paper bench on ``rig`` (None: the default rig); ``quick``: 5 and 100 Hz and
    two frequencies between, for a smoke test. The cases run on ``executor``
    (:mod:`rtloop.app.executors`; default processes on this machine, one per core), each a module-level
    call that carries its own case and seed; the controller-step timing runs here: it measures this
    machine."""
    brig = bench_rig(rig, overrides)
    freqs = (5.0, 100.0) if quick else FREQS_HZ
    between = QUICK_BETWEEN_HZ if quick else BETWEEN_HZ
    all_f = sorted(set(freqs) | set(between))
    with open_executor(executor) as fan:
        pid = pid_baseline(brig, quick, fan.executor)
        gains = ("kp_v_per_um", "ki_v_per_um_s", "kd_v_s_per_um")
        pid_set = tuple(f"controller.{k}={pid[k]!r}" for k in gains)
        pid_set += (f"controller.bias_v={OFFSET_UM / 1.05!r}",)
        t1_cases = [(brig, "sine", f) for f in freqs] + [(brig, "tv_sine", 0.0)]
        t2_cases = [
            (brig, c, "sine", f, pid_set if c == "pid" else ())
            for c in ("mrac", "feedforward", "pid")
            for f in all_f
        ]
        t2_cases += [(brig, "mrac", "tv_sine", 0.0, ()), (brig, "mrac", "triangle", 10.0, ())]
        t1 = fan.map_ordered(_table1_case, [(c,) for c in t1_cases], None)
        t2 = fan.map_ordered(_table2_case, [(c,) for c in t2_cases], None)
    n, na = len(freqs), len(all_f)
    by_f = {
        c: {r["freq_hz"]: r for r in t2[i * na : (i + 1) * na]}
        for i, c in enumerate(("mrac", "feedforward", "pid"))
    }
    paper_t1 = [r for r in PAPER["table1"] if r["freq_hz"] in freqs]
    paper_t2 = [r for r in PAPER["table2"] if r["freq_hz"] in freqs]
    table1 = _beside(t1[:n], paper_t1)
    table2 = _beside([by_f["mrac"][f] for f in freqs], paper_t2)
    table2_between = _interpolated([by_f["mrac"][f] for f in between])
    baselines = {c: [by_f[c][f] for f in freqs] for c in ("feedforward", "pid")}
    baselines_between = {c: [by_f[c][f] for f in between] for c in ("feedforward", "pid")}
    dynamic = {
        **t2[3 * na],
        "paper_mean_abs_um": PAPER["dynamic_sine"]["mean_abs_um"],
        "paper_rmse_um": PAPER["dynamic_sine"]["rmse_um"],
    }
    triangle = {
        **t2[3 * na + 1],
        "paper_mean_abs_um": PAPER["triangle"]["mean_abs_um"],
        "paper_rmse_um": PAPER["triangle"]["rmse_um"],
    }
    table1_dynamic = {
        **t1[n],
        "paper_mean_abs_um": PAPER["table1_dynamic"]["mean_abs_um"],
        "paper_rmse_um": PAPER["table1_dynamic"]["rmse_um"],
    }
    targets = {
        "table2_rmse_at_most_half_the_paper": [r["rmse_um"] <= 0.5 * r["paper_rmse_um"] for r in table2],
        "between_at_most_half_the_paper_interpolated": [r["at_most_half"] for r in table2_between],
        "mrac_ahead_of_baselines": [
            by_f["mrac"][f]["rmse_um"] < min(by_f["feedforward"][f]["rmse_um"], by_f["pid"][f]["rmse_um"])
            for f in all_f
        ],
    }
    ctl = brig.load([]).config.controller
    return {
        "rig": brig.path,
        "overrides": list(brig.overrides),
        "law": {"k": ctl.k, "s": ctl.s, "delay_compensation": ctl.delay_compensation},
        "twin": brig.replace is not None,
        "signals": signals(brig),
        "controller_step_us": controller_step_us(brig, 5_000 if quick else 50_000),
        "table1": table1,
        "table1_dynamic": table1_dynamic,
        "table2": table2,
        "table2_between": table2_between,
        "dynamic_sine": dynamic,
        "triangle": triangle,
        "baselines": baselines,
        "baselines_between": baselines_between,
        "pid_gains": pid,
        "paper": PAPER,
        "targets": targets,
    }


def format_text(r: dict[str, Any]) -> str:
    """The tables for people."""

    def rows(title: str, data: list[dict[str, Any]], key: str = "freq_hz") -> list[str]:
        out = [
            title,
            f"  {'f (Hz)':>8s} {'mean |e| µm':>12s} {'RMSE µm':>9s}   {'paper mean':>10s} {'paper RMSE':>10s}",  # noqa: E501
        ]
        for d in data:
            paper_rmse = d.get("paper_rmse_um", d.get("paper_rmse_interpolated_um", math.nan))
            out.append(
                f"  {d[key]:8g} {d['mean_abs_um']:12.4f} {d['rmse_um']:9.4f}   "
                f"{d.get('paper_mean_abs_um', math.nan):10.4f} {paper_rmse:10.4f}"
            )
        return out

    c = r["controller_step_us"]
    sig = r["signals"]
    lines = [
        "paper bench on "
        + ("the twin of " if r["twin"] else "the simulated rig ")
        + r["rig"]
        + "".join(f" --set {o}" for o in r["overrides"]),
        f"  MRAC k = {r['law']['k']:g}, s = {r['law']['s']:g}, delay compensation "
        + (
            "off (the paper's law)"
            if r["law"]["delay_compensation"] == "none"
            else r["law"]["delay_compensation"]
        ),
        f"  identify: {sig['identify']['model']} fitted on "
        + (
            ", ".join(sig["identify"]["excitation"])
            if sig["identify"]["excitation"]
            else "the data its file names"
        ),
        f"  tune: {sig['tune']}",
        f"  score: {sig['score']}",
        f"controller step (MRAC + inverse CRPI): p50 {c['p50']:.2f} µs, p99 {c['p99']:.2f} µs, "
        f"p99.9 {c['p999']:.2f} µs over {c['n']} ticks",
    ]
    lines += rows(
        "Table 1: the identified CRPI model against the plant (u = 50 + 50 sin 2πft V, load of f)",
        r["table1"],
    )
    d = r["table1_dynamic"]
    lines.append(
        f"  dynamic excitation: mean |e| {d['mean_abs_um']:.4f} µm, RMSE {d['rmse_um']:.4f} µm "
        f"(paper {d['paper_mean_abs_um']}, {d['paper_rmse_um']})"
    )
    lines += rows("Table 2: MRAC control error x − x_d (20 µm about 45 µm)", r["table2"])
    lines += rows("Table 2 between and around (paper: interpolated in frequency)", r["table2_between"])
    for name in ("dynamic_sine", "triangle"):
        d = r[name]
        lines.append(
            f"  {name}: mean |e| {d['mean_abs_um']:.4f} µm, RMSE {d['rmse_um']:.4f} µm "
            f"(paper {d['paper_mean_abs_um']}, {d['paper_rmse_um']})"
        )
    for name, data in r["baselines"].items():
        lines += rows(f"baseline {name}", data + r["baselines_between"][name])
    g = r["pid_gains"]
    lines.append(
        f"  PID gains: K_p {g['kp_v_per_um']:g} V/µm, K_i {g['ki_v_per_um_s']:g} V/(µm·s) ({g['chosen_on']})"
    )
    t = r["targets"]
    lines.append(
        f"targets: Table 2 RMSE ≤ half the paper's: {t['table2_rmse_at_most_half_the_paper']}; between and "
        f"around: {t['between_at_most_half_the_paper_interpolated']}; MRAC ahead of both baselines: "
        f"{sum(t['mrac_ahead_of_baselines'])} of {len(t['mrac_ahead_of_baselines'])} frequencies"
    )
    return "\n".join(lines)
