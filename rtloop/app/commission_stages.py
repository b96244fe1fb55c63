"""The stages of ``rtloop commission`` (:mod:`rtloop.app.commission` runs them in order): each takes the
commissioning's :class:`Context` and returns what it found, plain data for ``DIR/state.json``."""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rtloop.config import Rig, load_rig
from rtloop.errors import EXIT_FAULT, EXIT_INTERRUPTED

STAGES = ("probe", "excite", "identify", "diagnose", "tune", "verify", "write")
"""The stages, in order."""
Progress = Callable[[str, float, float], None]
"""Called with (stage, done, total) as a stage goes."""
NOMINAL_GAIN_UM_PER_V = 1.05


class Interrupted(Exception):
    """A stage ended on a signal (the daemon ramped to ``safe_v``)."""


class Faulted(Exception):
    """A stage's run faulted on the device (the daemon ramped to ``safe_v``)."""


@dataclass
class Context:
    """One commissioning: the rig, the output folder, the stages' results so far."""

    rig_path: Path
    overrides: list[str]
    out: Path
    quick: bool = False
    workers: int | None = None
    progress: Progress | None = None
    state: dict[str, Any] = field(default_factory=dict)

    @property
    def stages(self) -> dict[str, Any]:
        """The finished stages' results."""
        return self.state.setdefault("stages", {})

    def rig(self, extra: list[str] | None = None, replace: dict[str, Any] | None = None) -> Rig:
        """The rig with the commissioning's ``--set`` overrides (and ``extra``) applied; a ``replace``d
        driver section drops the ``driver.*`` overrides."""
        own = [
            o
            for o in self.overrides
            if not (replace and "driver" in replace and o.strip().startswith("driver."))
        ]
        return load_rig(self.rig_path, [*own, *(extra or [])], replace)

    @property
    def has_plant(self) -> bool:
        """The rig file has a ``[plant]``: its twin."""
        return "plant" in self.rig().raw

    @property
    def is_sim(self) -> bool:
        """The rig's driver is the in-process simulated plant."""
        return self.rig().config.driver.kind == "sim"

    def tick(self, stage: str, done: float, total: float) -> None:
        if self.progress is not None:
            self.progress(stage, done, total)

    def save(self) -> None:
        (self.out / "state.json").write_text(json.dumps(self.state, indent=1, default=str), encoding="utf-8")


# ------------------------------------------------------------------------------------------- device
def _run_through_device(ctx: Context, rig: Rig, record: Path) -> dict[str, Any]:
    """One closed-loop run of ``rig`` on its device through the daemon, which handles SIGINT/SIGTERM (a ramp
    to ``safe_v``); Interrupted / Faulted on exit 130 / 3."""
    from rtloop.app.compile_helper import TickCompileHelp  # a DAQ card's first run compiles its tick here
    from rtloop.app.wiring import build_clock, build_controller, build_driver
    from rtloop.runtime.daemon import Daemon

    driver = build_driver(rig, clock := build_clock(rig))
    summary, code = Daemon(
        rig, driver, build_controller(rig), clock, record_path=record, stream=None, tick_help=TickCompileHelp
    ).run()
    if code == EXIT_INTERRUPTED:
        raise Interrupted(f"interrupted; output at safe_v = {summary.get('final_u_v')} V")
    if code == EXIT_FAULT:
        kinds = "; ".join(f"{f['kind']}: {f.get('detail', '')}" for f in summary["faults"])
        raise Faulted(f"the device faulted ({kinds}); output ramped to safe_v")
    return summary


def play(ctx: Context, table: Path, duration_s: float, out: Path, load_column: str | None) -> dict[str, Any]:
    """Play the voltage column ``u_v`` of ``table`` open loop: on the simulated plant through
    ``rtloop.app.simulate`` (its fine grid), else through the rig's driver under the supervisor (the
    daemon, open loop), recorded to ``out``."""
    from rtloop.signals.config import waveform_spec

    spec = waveform_spec({"kind": "file", "path": str(table), "column": "u_v"}, "v")
    extra: list[str] = []
    if load_column is not None:
        extra.append(
            f"plant.load_actuator.signal={{kind = 'file', path = '{table}', column = '{load_column}'}}"
        )
    rig = ctx.rig(extra)
    if rig.config.driver.kind == "sim":
        from rtloop.app.simulate import simulate

        res = simulate(
            ctx.rig_path,
            spec,
            1.0 / rig.config.loop.period_s,
            duration_s,
            out,
            [*ctx.overrides, *extra],
            True,
        )
        return {"recording": str(out), "timing": "simulated plant (fine grid)", "samples": res["samples"]}
    from rtloop.app.excite import excite

    result, code = excite(rig, spec, duration_s, out, quiet=True, install_signals=True)
    if code == EXIT_INTERRUPTED:
        raise Interrupted(f"interrupted; output at safe_v = {rig.config.safety.safe_v} V")
    if code == EXIT_FAULT:
        raise Faulted(
            f"the device faulted during the excitation ({result.get('detail') or result.get('faults')})"
            "; output ramped to safe_v"
        )
    return {
        "recording": str(out),
        "timing": f"{result.get('timing', 'host')} (rtloop excite)",
        "excite": {k: v for k, v in result.items() if k not in ("columns",)},
    }


def _write_table(path: Path, t: np.ndarray, columns: dict[str, np.ndarray]) -> None:
    from rtloop.telemetry.tables import write_csv

    write_csv(path, {"t_s": t, **columns})


# ------------------------------------------------------------------------------------------- stages
def stage_probe(ctx: Context) -> dict[str, Any]:
    """The device at rest (:func:`rtloop.app.probe.probe`): its name, mean and noise of x and f_n, the
    round trip; a reading that would fault a run stops the commissioning here."""
    from rtloop.app.probe import probe

    r = probe(ctx.rig())
    ctx.tick("probe", 1, 1)
    if not r["ok"]:
        raise Faulted("probe: " + "; ".join(r["problems"]))
    return r


def _rec_name(ctx: Context, stem: str) -> str:
    return f"{stem}.csv" if ctx.is_sim else f"{stem}.rtrec"


def stage_excite(ctx: Context) -> dict[str, Any]:
    """The gain ramp, then the designed identification excitation, recorded."""
    from rtloop.app.design import GAIN_MARGIN, design_excitation
    from rtloop.telemetry.readers import read_traces

    rig = ctx.rig()
    c = rig.config
    s = c.safety
    T = c.loop.period_s
    x0 = float(ctx.stages["probe"]["mean_um"] or 0.0)
    # 1. the gain: a slow raised-cosine ramp to 15 % of the range and back, 0.6 s
    hi0 = s.safe_v + 0.15 * (s.u_max_v - max(s.u_min_v, s.safe_v))
    t = np.arange(0.0, 0.6, T)
    u = s.safe_v + (hi0 - s.safe_v) * 0.5 * (1 - np.cos(2 * np.pi * t / 0.6))
    ramp = ctx.out / "gain-ramp.csv"
    _write_table(ramp, t, {"u_v": u})
    rec = play(ctx, ramp, 0.6, ctx.out / _rec_name(ctx, "gain-ramp"), None)
    tr = read_traces([rec["recording"]])[0]
    du = float(np.ptp(tr.u_v))
    gain = float(np.ptp(tr.x_um)) / du if du > 0 else NOMINAL_GAIN_UM_PER_V
    ctx.tick("excite", 1, 3)
    # 2. the design, for the rig's reference about its operating point
    ref = c.reference
    amp = ref.peak_deviation()
    operating = None
    if math.isfinite(amp) and amp > 0 and gain > 0:
        large = GAIN_MARGIN * gain  # the large-signal gain: the ramp from rest sees the virgin curve's start
        operating = (s.safe_v + (ref.centre() - x0) / large, amp / large)
    has_load = c.driver.kind in ("sim",) or getattr(rig.driver_settings, "backend", None) == "emulated"
    has_load = has_load and c.plant.load_actuator.enabled
    d = design_excitation(
        s.u_min_v,
        s.u_max_v,
        s.safe_v,
        s.slew_v_per_s,
        T,
        s.x_min_um,
        s.x_max_um,
        gain,
        x0,
        has_load,
        operating_v=operating,
        scale=0.4 if ctx.quick else 1.0,
    )
    t = np.arange(0.0, d.duration_s, min(T, 1e-4))
    cols = {"u_v": d.sample(t)}
    if d.load is not None:
        from rtloop.signals.config import waveform_spec

        cols["load_v"] = waveform_spec(d.load, "v").build().sample(t)
    table = ctx.out / "excitation.csv"
    _write_table(table, t, cols)
    ctx.tick("excite", 2, 3)
    rec = play(ctx, table, d.duration_s, ctx.out / _rec_name(ctx, "excitation"), "load_v" if d.load else None)
    ctx.tick("excite", 3, 3)
    return {**rec, "gain_um_per_v": gain, "design": d.describe(), "table": str(table)}


MIN_SLOPE_FRACTION = 0.25
"""The identification's lower bound on every branch slope of H1, as a fraction of the record's mean slope
(``FitOptions.min_slope_fraction``): the weights of operators the excitation hardly moves (thresholds
beyond its loops) otherwise settle at ≈ 0 next to a compensating peak, and the inverse, through that
plateau, jumps volts in a tick (7.5 V at 28 µm on the sweep of a plant with wider loops)."""


def stage_identify(ctx: Context) -> dict[str, Any]:
    """The CRPI family on the excitation record; every candidate written to ``DIR/identify/``."""
    from rtloop.hysteresis.model import ModelKind
    from rtloop.identify.fit import FitOptions, identify
    from rtloop.identify.modelfile import save_model
    from rtloop.telemetry.readers import read_traces

    tr = read_traces([ctx.stages["excite"]["recording"]])[0]
    kinds: list[ModelKind] = ["pi", "rdpi"]
    if tr.has_load:
        kinds.append("crpi")
    folder = ctx.out / "identify"
    folder.mkdir(exist_ok=True)
    cands = []
    for i, kind in enumerate(kinds):
        opts = FitOptions(
            kind=kind,
            n_operators=32,
            deadzones=8,
            hidden=8,
            input_delay_s=None,
            max_delay_s=1e-3,
            min_slope_fraction=MIN_SLOPE_FRACTION,
        )
        res = identify([tr], None, opts)
        path = folder / f"{kind}.json"
        fit = {
            "data": res.data,
            "window_s": None,
            "metrics": dict(res.metrics),
            "seconds": res.seconds,
            "options": {
                "operators": 32,
                "deadzones": 8,
                "hidden": 8,
                "delay_s": "auto",
                "min_slope_fraction": MIN_SLOPE_FRACTION,
            },
            "excitation": ctx.stages["excite"]["design"],
            "source": "rtloop commission",
        }
        save_model(path, res.model, fit)
        cands.append(
            {
                "kind": kind,
                "model": str(path),
                "fit_rmse_um": res.metrics["rmse_um"],
                "input_delay_s": res.model.input_delay_s,
                "seconds": res.seconds,
            }
        )
        ctx.tick("identify", i + 1, len(kinds))
    return {"candidates": cands, "has_load": tr.has_load}


def stage_diagnose(ctx: Context) -> dict[str, Any]:
    """The excitation record against the rig's twin (at most 8 s of it)."""
    from rtloop.diagnose.run import Options, diagnose
    from rtloop.telemetry.readers import read_traces
    from rtloop.telemetry.tables import Trace

    if not ctx.has_plant:
        return {"skipped": "the rig file has no [plant] to be the twin"}
    tr = read_traces([ctx.stages["excite"]["recording"]])[0]
    t_end = float(tr.t_s[0]) + 8.0
    m = tr.t_s <= t_end
    part = uniform(Trace(tr.t_s[m], tr.u_v[m], tr.x_um[m], None if tr.f_n is None else tr.f_n[m], tr.source))
    effective = ctx.out / "twin.toml"
    from rtloop.app.commission_out import write_rig

    write_rig(effective, ctx.rig().raw, ctx.rig().base_dir, {}, ["the rig as commissioned: the twin"])
    hold: Literal["spline", "zoh"] = "spline" if ctx.is_sim else "zoh"
    d = diagnose(
        [part],
        Options(
            twin=str(effective),
            hold=hold,
            progress=False,
            workers=ctx.workers or 2,
            max_effects=1 if ctx.quick else 2,
        ),
    )
    ctx.tick("diagnose", 1, 1)
    r = dict(d.result)
    r.pop("text", None)
    return {"twin": str(effective), "window_s": [float(tr.t_s[0]), t_end], "result": r}


def uniform(tr: Any) -> Any:
    """``tr`` on an even grid at its median period: a host-timed record's skipped ticks leave gaps, across
    which the drive was held (u by the previous value) and x moved on (linear)."""
    from rtloop.telemetry.tables import Trace

    dt = float(np.median(np.diff(tr.t_s)))
    if np.allclose(np.diff(tr.t_s), dt, rtol=1e-3, atol=1e-9):
        return tr
    t = np.arange(float(tr.t_s[0]), float(tr.t_s[-1]) + 0.5 * dt, dt)
    held = np.clip(np.searchsorted(tr.t_s, t, side="right") - 1, 0, len(tr.t_s) - 1)
    f = None if tr.f_n is None else np.interp(t, tr.t_s, tr.f_n)
    return Trace(t, tr.u_v[held], np.interp(t, tr.t_s, tr.x_um), f, tr.source)


def _twin_replace(ctx: Context) -> dict[str, Any] | None:
    return {"driver": {"kind": "sim"}} if ctx.has_plant and not ctx.is_sim else None


def stage_tune(ctx: Context) -> dict[str, Any]:
    """Model choice, then the tracking search (on the twin when there is one)."""
    from concurrent.futures import ProcessPoolExecutor

    from rtloop.app import tune_tracking as TT

    replace = _twin_replace(ctx)
    where = "twin ([plant], sim driver, virtual clock)" if ctx.has_plant else "device"
    cands = ctx.stages["identify"]["candidates"]
    has_load = bool(ctx.stages["identify"]["has_load"])
    rig = ctx.rig(replace=replace)
    rate = 1.0 / rig.config.loop.period_s
    test = TT.tracking_test_for(rig, sweep_s=1.2 if ctx.quick else 2.0)
    smith = rig.config.controller.delay_compensation != "none"

    own = [o for o in ctx.overrides if not (replace and o.strip().startswith("driver."))]

    def base(c: dict[str, Any]) -> list[str]:
        comp = "'none'" if has_load else "'auto'"  # a model fitted under load has absorbed the load path
        return [
            *own,
            "controller.kind='mrac'",
            f"controller.model='{c['model']}'",
            f"controller.load_compensation={comp}",
            "controller.preset='quasistatic'",
        ]

    workers = ctx.workers or 2
    with ProcessPoolExecutor(max_workers=workers) as ex:
        choice = []
        pairs = [{"k": 0.15 * rate, "s": 0.06 * 0.15 * rate}, {"k": 0.3 * rate, "s": 0.03 * 0.3 * rate}]
        for i, c in enumerate(cands):
            with tempfile.TemporaryDirectory() as tmp:
                files = TT.write_test_files(test, rig.config.loop.period_s, Path(tmp))
                ev = TT.Evaluator(
                    str(ctx.rig_path),
                    base(c),
                    replace,
                    test,
                    (str(files[0]), str(files[1])),
                    ex,
                    workers,
                    None,
                )
                merit = min(r.rank() for r in ev([{k: round(v, 6) for k, v in p.items()} for p in pairs]))
            choice.append({"kind": c["kind"], "model": c["model"], "merit_um": merit})
            ctx.tick("tune", i + 1, len(cands) + 40)
        best = min(choice, key=lambda c: c["merit_um"])
        if not math.isfinite(best["merit_um"]):
            raise Faulted("no identified model tracked the sweep on the twin without a fault")
        done = [len(cands)]

        def prog(n: int) -> None:
            done[0] += n
            ctx.tick("tune", done[0], len(cands) + 40)

        k_grid = None
        if ctx.quick:
            k_grid = [round(f * rate, 6) for f in (0.1, 0.2, 0.3)]
        res = TT.tune_tracking(
            str(ctx.rig_path),
            base(best),
            replace,
            k_grid,
            ((TT.SMITH_S_FRACTIONS[1:] if smith else TT.S_FRACTIONS[1:3]) if ctx.quick else None),
            (-3e-5, 0.0) if ctx.quick else TT.LAG_GRID_S,
            test,
            workers,
            ex,
            prog,
        )
    model = ctx.out / "model.json"
    model.write_bytes(Path(best["model"]).read_bytes())
    return {
        "on": where,
        "model_choice": choice,
        "model_kind": best["kind"],
        "model": str(model),
        "load_compensation": "none" if has_load else "auto",
        "params": res.params,
        "summary": res.summary(),
        "results": [{"params": r.params, "ok": r.ok, "merit_um": r.merit_um} for r in res.results],
    }


def verify_freqs(band: tuple[float, float], quick: bool) -> list[float]:
    """Sine frequencies across the band that are not the paper's four (Hz)."""
    from rtloop.paperdata import PUBLISHED_HZ

    lo, hi = band
    fs = np.geomspace(max(2.0 * lo, 3.0), 0.8 * hi, 4 if quick else 9)
    out = []
    for f in fs:
        g = round(float(f), 1)
        if any(abs(g - p) < 0.05 * p for p in PUBLISHED_HZ):
            g = round(g * 1.1, 1)
        out.append(g)
    return out


BACKOFFS = 2
"""How many times verification halves k and s when a run faults on the device (a transport delay the
twin lacks, a machine that cannot hold the loop's rate)."""


def _verify_runs(
    ctx: Context, params: dict[str, Any], freqs: list[float], tag: str = ""
) -> list[dict[str, Any]]:
    from rtloop.paperdata import half_table2_rmse
    from rtloop.telemetry.recording import read_recording

    tune = ctx.stages["tune"]
    ref = ctx.rig().config.reference
    centre, amp = ref.centre(), ref.peak_deviation()
    if not (math.isfinite(amp) and amp > 0):
        centre, amp = 45.0, 20.0
    extra = [
        "controller.kind='mrac'",
        f"controller.model='{tune['model']}'",
        f"controller.load_compensation='{tune['load_compensation']}'",
        "controller.reference_model.kind='trajectory'",
        *(f"controller.{k}={v!r}" for k, v in params.items()),
    ]
    if ctx.is_sim:
        extra.append("loop.clock='virtual'")
    folder = ctx.out / "verify"
    folder.mkdir(exist_ok=True)
    rows = []
    settle = 0.3
    for i, f in enumerate(freqs):
        dur = settle + max(0.5, 10.0 / f) if not ctx.quick else settle + max(0.3, 5.0 / f)
        reference = {"kind": "sine", "amplitude_um": amp, "freq_hz": f, "offset_um": centre, "ramp_s": 0.1}
        more = [f"loop.duration_s={dur!r}"]
        if ctx.rig().config.plant.load_actuator.enabled:
            more.append(f"plant.load_actuator.signal.freq_hz={f!r}")  # the load locked to x_d, as scored
        rec = folder / f"sine-{f:g}hz{tag}.rtrec"
        summary = _run_through_device(ctx, ctx.rig([*extra, *more], {"reference": reference}), rec)
        cols = read_recording(rec).columns
        t, x, r = cols["t_s"], cols["x_um"], cols["ref_um"]
        e = (x - r)[(t >= settle) & (t < dur)]
        rmse = float(np.sqrt(np.mean(e * e)))
        rows.append(
            {
                "freq_hz": f,
                "rmse_um": rmse,
                "mean_abs_um": float(np.mean(np.abs(e))),
                "half_paper_rmse_um": half_table2_rmse(f),
                "ok": rmse <= half_table2_rmse(f),
                "skipped_ticks": summary["skipped_ticks"],
            }
        )
        ctx.tick("verify", i + 1, len(freqs))
    return rows


REPETITIVE_SLACK = 1.05
"""The repetitive correction is kept when no verification sine's RMSE grows by more than this factor."""


def repetitive_helps(rows: list[dict[str, Any]], rows_rc: list[dict[str, Any]]) -> bool:
    """Whether verification with the repetitive correction (``rows_rc``) beats the rows without it: a
    lower mean RMSE over the band, and no frequency worse by more than :data:`REPETITIVE_SLACK`."""
    a = [r["rmse_um"] for r in rows]
    b = [r["rmse_um"] for r in rows_rc]
    if len(a) != len(b) or not all(math.isfinite(x) for x in b):
        return False
    return sum(b) < sum(a) and all(y <= REPETITIVE_SLACK * x for x, y in zip(a, b, strict=True))


def stage_verify(ctx: Context) -> dict[str, Any]:
    """Closed-loop MRAC sines of the reference's size across the band, on the device; when a run faults,
    k and s are halved and the runs repeated (at most :data:`BACKOFFS` times)."""
    from rtloop.app.design import band_of

    params = dict(ctx.stages["tune"]["params"])
    rig0 = ctx.rig()
    freqs = verify_freqs(band_of(rig0.config.loop.period_s), ctx.quick)
    backoffs: list[dict[str, Any]] = []
    while True:
        try:
            rows = _verify_runs(ctx, params, freqs)
            break
        except Faulted as exc:
            if len(backoffs) >= BACKOFFS:
                raise
            backoffs.append({"params": dict(params), "fault": str(exc)})
            params = {**params, "k": round(params["k"] / 2, 6), "s": round(params["s"] / 2, 6)}
    # the repetitive correction (not in the paper) on the same sines: kept when it lowers the band's mean
    # error and is nowhere more than REPETITIVE_SLACK worse (a run that faults with it: not kept)
    try:
        rows_rc: list[dict[str, Any]] | None = _verify_runs(
            ctx, {**params, "repetitive": "reference"}, freqs, "-repetitive"
        )
    except Faulted:
        rows_rc = None
    keep = rows_rc is not None and repetitive_helps(rows, rows_rc)
    chosen = rows_rc if (keep and rows_rc is not None) else rows
    return {
        "rows": chosen,
        "rows_without_repetitive": rows,
        "rows_repetitive": rows_rc,
        "repetitive": keep,
        "params": {**params, "repetitive": "reference"} if keep else params,
        "backoffs": backoffs,
        "all_within_half_the_paper": all(r["ok"] for r in chosen),
        "controller": "mrac",
        "device": rig0.config.driver.kind,
    }


def stage_write(ctx: Context) -> dict[str, Any]:
    """``rig.toml``, ``report.html``, ``summary.json``."""
    from rtloop.app.commission_out import write_report, write_rig

    tune = ctx.stages["tune"]
    p = ctx.stages["verify"].get("params", tune["params"])
    rig = ctx.rig()
    cmd = f"rtloop commission {ctx.rig_path} --out {ctx.out}" + "".join(f" --set {o}" for o in ctx.overrides)
    merit = tune["summary"]["merit_um"]
    why_tune = (
        f"tune --criterion tracking on the {tune['on']}: sweep merit {merit:.4f} µm, ±20 % margin checked"
    )
    if ctx.stages["verify"].get("backoffs"):
        n = len(ctx.stages["verify"]["backoffs"])
        why_tune += f"; halved {n}x after verification faulted on the device"
    ident = next(c for c in ctx.stages["identify"]["candidates"] if c["kind"] == tune["model_kind"])
    values: dict[str, tuple[Any, str]] = {
        "controller.kind": ("mrac", "the paper's MRAC with inverse-CRPI compensation"),
        "controller.model": (
            "model.json",
            f"{tune['model_kind']} identified on excitation "
            f"({ident['fit_rmse_um']:.3f} µm RMSE), chosen by the tracking merit",
        ),
        "controller.preset": ("quasistatic", "design model below the first resonance"),
        "controller.load_compensation": (
            tune["load_compensation"],
            "the model was fitted with the load on"
            if tune["load_compensation"] == "none"
            else "F/k_s when no load branch",
        ),
        "controller.k": (p["k"], why_tune),
        "controller.s": (p["s"], why_tune),
        "controller.lag_s": (p.get("lag_s", rig.config.controller.lag_s), why_tune),
        "controller.reference_model.kind": ("trajectory", "x_m = x_d: track the planned trajectory"),
    }
    for key in ("delay_lag_s", "delay_filter_s", "delay_filter_taps"):
        if key in p:
            values[f"controller.{key}"] = (p[key], why_tune)
    if p.get("repetitive") == "reference":
        values["controller.repetitive"] = (
            "reference",
            "learns the reference's harmonics over its periods (not in the paper): kept by verification",
        )
    header = [
        f"The effective rig of {cmd}",
        f"commissioned {time.strftime('%Y-%m-%d %H:%M:%S')}",
        f"source rig {ctx.rig_path}; overrides {ctx.overrides or 'none'}",
        "every value set by commissioning carries a comment; the rest is the source rig's",
    ]
    write_rig(ctx.out / "rig.toml", rig.raw, rig.base_dir, values, header)
    load_rig(ctx.out / "rig.toml")  # the written rig loads
    write_report(ctx.out / "report.html", ctx.state)
    ctx.tick("write", 1, 1)
    return {"rig": str(ctx.out / "rig.toml"), "report": str(ctx.out / "report.html")}
