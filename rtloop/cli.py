"""The ``rtloop`` command line: the one place that wires concrete pieces together.

Each command prints for people by default and one JSON object with ``--json``. Exit status: 0 success,
2 bad input (config, data, arguments), 3 a safety fault or driver failure during a run, 130 interrupted.
A bad input prints one line naming the file, the field or line, and what was expected; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from rtloop import __version__
from rtloop.errors import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, BadInputError, RtloopError
from rtloop.jsonable import jsonable as _jsonable

if TYPE_CHECKING:
    from drivers.base import Driver
    from rtloop.config import Rig
    from rtloop.control.base import Controller
    from rtloop.runtime.clock import Clock

Handler = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse with DESIGN's contract for bad arguments: one line on stderr, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message}\n")


def emit(args: argparse.Namespace, obj: dict[str, Any], text: str) -> None:
    """Print ``obj`` as one JSON object with ``--json``, else ``text`` for people."""
    if getattr(args, "json", False):
        sys.stdout.write(json.dumps(_jsonable(obj), allow_nan=False) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def _add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a rig-file key (repeatable); VALUE is a TOML literal",
    )


# =========================================================================================== config
def _cmd_config_check(args: argparse.Namespace) -> int:
    from rtloop.config import load_rig

    rig = load_rig(args.rig, args.overrides)
    cfg = rig.config
    summary = {
        "ok": True,
        "rig": str(args.rig),
        "name": cfg.name,
        "driver": cfg.driver.kind,
        "controller": cfg.controller.kind,
        "period_s": cfg.loop.period_s,
        "duration_s": cfg.loop.duration_s,
        "u_min_v": cfg.safety.u_min_v,
        "u_max_v": cfg.safety.u_max_v,
    }
    text = (
        f"{args.rig}: ok — driver {cfg.driver.kind}, controller {cfg.controller.kind}, "
        f"period {cfg.loop.period_s:g} s, voltage [{cfg.safety.u_min_v:g}, {cfg.safety.u_max_v:g}] V"
    )
    emit(args, summary, text)
    return EXIT_OK


def _cmd_config_schema(args: argparse.Namespace) -> int:
    from rtloop.config import rig_schema

    sys.stdout.write(json.dumps(rig_schema(), indent=None if args.json else 2) + "\n")
    return EXIT_OK


def _add_config(sub: Any) -> None:
    p = sub.add_parser("config", help="check a rig file or print the rig-file schema")
    csub = p.add_subparsers(dest="config_command", required=True, parser_class=_Parser)
    c = csub.add_parser("check", help="validate a rig file")
    c.add_argument("rig", help="rig file (TOML)")
    _add_set(c)
    _add_json(c)
    c.set_defaults(handler=_cmd_config_check)
    s = csub.add_parser("schema", help="print the JSON schema of a rig file")
    _add_json(s)
    s.set_defaults(handler=_cmd_config_schema)


# =========================================================================================== run
def _positive_seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0, got {text!r}") from None
    if not v > 0 or not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0, got {text!r}")
    return v


def _build_clock(rig: Rig) -> Clock:
    from rtloop.runtime.clock import make_clock

    loop = rig.config.loop
    return make_clock(loop.clock, loop.spin_s, loop.min_sleep_s)


def _build_driver(rig: Rig, clock: Clock) -> Driver:
    """The driver the rig file names, on the loop's clock."""
    from drivers.base import DriverContext
    from drivers.registry import driver_class

    cls = driver_class(rig.config.driver.kind)  # load_rig has checked that the kind exists
    ctx = DriverContext(
        now=clock.now_s, base_dir=rig.base_dir, plant=rig.config.plant, seed=rig.config.plant.seed
    )
    return cls(rig.driver_settings, ctx)


def _build_controller(rig: Rig) -> Controller:
    """The controller ``[controller] kind`` names, with its hysteresis model file when it needs one."""
    from rtloop.control.build import build_controller
    from rtloop.identify.modelfile import load_model

    cfg = rig.config.controller
    source = str(rig.path) if rig.path is not None else "<defaults>"
    model = load_model(rig.resolve(cfg.model)) if cfg.model else None
    if model is None and cfg.kind in ("mrac", "feedforward"):
        raise BadInputError(
            source,
            "controller.model",
            f"controller {cfg.kind!r} needs a hysteresis model file (rtloop identify writes one), "
            "or choose controller.kind = 'pid'",
        )
    safety = rig.config.safety
    try:
        return build_controller(cfg, model, rig.config.loop.period_s, safety.u_min_v, safety.u_max_v)
    except ValueError as exc:
        raise BadInputError(source, "controller", str(exc)) from None


def run_rig(rig: Rig, record_path: Path | None = None, quiet: bool = False) -> tuple[dict[str, Any], int]:
    """One run of ``rig`` as ``rtloop run`` does it: clock, driver, controller, daemon. ``quiet``: no
    status stream and no signal handlers (for runs inside tune and bench workers)."""
    from rtloop.runtime.daemon import Daemon  # after the rig file is known good: numba

    clock = _build_clock(rig)
    driver = _build_driver(rig, clock)
    controller = _build_controller(rig)
    if quiet:
        return Daemon(
            rig, driver, controller, clock, record_path=record_path, stream=None, install_signals=False
        ).run()
    return Daemon(rig, driver, controller, clock, record_path=record_path).run()


def _cmd_run(args: argparse.Namespace) -> int:
    from rtloop.config import load_rig, resolve_path

    overrides = list(args.overrides)
    if args.duration is not None:
        overrides.append(f"loop.duration_s={args.duration!r}")
    rig = load_rig(args.rig, overrides)
    from rtloop.runtime.daemon import summary_text

    record: Path | None = None
    if args.record is not None:
        record = Path(args.record)  # on the command line: relative to the working directory
    elif rig.config.telemetry.record:
        record = resolve_path(rig.base_dir, rig.config.telemetry.record)  # in the rig file: to the file
    summary, code = run_rig(rig, record)
    emit(args, summary, summary_text(summary))
    return code


def _add_run(sub: Any) -> None:
    p = sub.add_parser("run", help="run a rig: the fixed-rate loop with safety supervisor and recording")
    p.add_argument("rig", help="rig file (TOML)")
    p.add_argument(
        "--duration", type=_positive_seconds, metavar="S", help="run length (s), overrides loop.duration_s"
    )
    p.add_argument("--record", metavar="PATH", help="native recording to write (overrides telemetry.record)")
    _add_set(p)
    _add_json(p)
    p.set_defaults(handler=_cmd_run)


# =========================================================================================== export, report
def _cmd_export(args: argparse.Namespace) -> int:
    from rtloop.telemetry.export import export_csv, export_npz
    from rtloop.telemetry.recording import read_recording

    rec = read_recording(args.recording)
    if args.csv:
        n, out, fmt = export_csv(rec, args.csv), args.csv, "csv"
    else:
        n, out, fmt = export_npz(rec, args.npz), args.npz, "npz"
    result = {"recording": args.recording, "out": out, "format": fmt, "ticks": n, "torn": rec.torn}
    text = f"{args.recording}: {n} ticks → {out}" + (f" (torn tail: {rec.torn_detail})" if rec.torn else "")
    emit(args, result, text)
    return EXIT_OK


def _add_export(sub: Any) -> None:
    p = sub.add_parser("export", help="convert a native recording to CSV or NPZ")
    p.add_argument("recording", help="native recording (.rtrec)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--csv", metavar="OUT", help="write CSV (header row, one row per tick)")
    g.add_argument(
        "--npz", metavar="OUT", help="write NPZ (one array per column, header and summary as JSON)"
    )
    _add_json(p)
    p.set_defaults(handler=_cmd_export)


def _cmd_report(args: argparse.Namespace) -> int:
    from rtloop.telemetry.recording import read_recording
    from rtloop.telemetry.report import write_report

    rec = read_recording(args.recording)
    files = write_report(rec, args.out)
    result = {"recording": args.recording, "out": args.out, "files": [str(f) for f in files]}
    emit(args, result, f"{args.recording}: report in {args.out} ({len(files)} files, open index.html)")
    return EXIT_OK


def _add_report(sub: Any) -> None:
    p = sub.add_parser("report", help="plots and a one-page HTML summary of a recording")
    p.add_argument("recording", help="native recording (.rtrec)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNG plots and index.html")
    _add_json(p)
    p.set_defaults(handler=_cmd_report)


# =========================================================================================== identify
def parse_window(text: str | None) -> tuple[float, float] | None:
    """``T0:T1`` (s) → (t0, t1); either side may be empty (``:5``, ``3:``)."""
    if text is None:
        return None
    t0s, sep, t1s = text.partition(":")
    try:
        if not sep:
            raise ValueError
        t0 = float(t0s) if t0s.strip() else -math.inf
        t1 = float(t1s) if t1s.strip() else math.inf
    except ValueError:
        raise BadInputError("--window", text, "expected T0:T1 in seconds, e.g. 4:7") from None
    if not t1 > t0:
        raise BadInputError("--window", text, "expected T1 > T0")
    return (t0, t1)


def _delay_arg(text: str) -> float | None:
    """``--delay-s``: seconds ≥ 0, or ``auto`` (searched, None)."""
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise BadInputError("--delay-s", text, "expected seconds >= 0 or 'auto'") from None
    if not (math.isfinite(value) and 0.0 <= value < 1.0):
        raise BadInputError("--delay-s", text, "expected seconds in [0, 1) or 'auto'")
    return value


def _cmd_identify(args: argparse.Namespace) -> int:
    from rtloop.identify.fit import FitOptions, identify
    from rtloop.identify.modelfile import save_model
    from rtloop.telemetry.tables import read_traces

    window = parse_window(args.window)
    traces = read_traces(args.data)
    opts = FitOptions(
        kind=args.model,
        n_operators=args.operators,
        n_load_operators=args.load_operators,
        deadzones=args.deadzones,
        rate_tau_s=args.rate_tau_s,
        hidden=args.hidden,
        network_method=args.train,
        seed=args.seed,
        input_delay_s=_delay_arg(args.delay_s),
    )
    res = identify(traces, window, opts)
    fit = {
        "data": res.data,
        "window_s": list(window) if window else None,
        "metrics": dict(res.metrics),
        "options": {
            "operators": opts.n_operators,
            "load_operators": opts.n_load_operators,
            "deadzones": opts.deadzones,
            "rate_tau_s": opts.rate_tau_s,
            "hidden": opts.hidden,
            "train": opts.network_method,
            "seed": opts.seed,
            "delay_s": args.delay_s,
        },
        "selection": res.selection,
        "seconds": res.seconds,
    }
    save_model(args.out, res.model, fit)
    m = res.metrics
    obj = {
        "model": res.model.kind,
        "out": str(args.out),
        "n_operators": res.model.n_operators,
        "input_delay_s": res.model.input_delay_s,
        "metrics": dict(m),
        "selection": res.selection,
        "seconds": res.seconds,
    }
    text = (
        f"identified {res.model.kind} ({res.model.n_operators} operators) on {m['n_samples']} samples "
        f"in {res.seconds:.2f} s → {args.out}\n"
        f"  fit: RMSE {m['rmse_um']:.4f} µm, mean |e| {m['mean_abs_um']:.4f} µm, "
        f"max |e| {m['max_abs_um']:.4f} µm, NRMSE {m['nrmse_pct']:.3f} %"
    )
    if res.model.input_delay_s > 0:
        text += f"\n  input delay {res.model.input_delay_s * 1e6:.0f} µs"
    if res.selection and "heldout_rmse_um" in res.selection:
        sc = res.selection["heldout_rmse_um"]
        text += "\n  chosen over " + ", ".join(f"{k}: {v:.4f} µm held out" for k, v in sc.items())
    emit(args, obj, text)
    return EXIT_OK


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from rtloop.identify.fit import score
    from rtloop.identify.modelfile import load_model
    from rtloop.telemetry.tables import read_traces

    window = parse_window(args.window)
    model = load_model(args.model)
    traces = read_traces(args.data)
    overall = score(model, traces, window)
    per_file = [{"path": tr.source, **score(model, [tr], window)} for tr in traces]
    obj: dict[str, Any] = {**overall, "model": model.kind, "files": per_file}
    lines = [f"{args.model} ({model.kind}) on {overall['n_samples']} samples:"]
    lines.append(f"  {'file':40s} {'mean |e| µm':>12s} {'RMSE µm':>10s} {'max |e| µm':>11s} {'NRMSE %':>8s}")
    for row in per_file + ([{"path": "all", **overall}] if len(per_file) > 1 else []):
        lines.append(
            f"  {str(row['path'])[-40:]:40s} {row['mean_abs_um']:12.4f} {row['rmse_um']:10.4f} "
            f"{row['max_abs_um']:11.4f} {row['nrmse_pct']:8.3f}"
        )
    emit(args, obj, "\n".join(lines))
    return EXIT_OK


def _add_identify(sub: Any) -> None:
    from rtloop.identify import TRAIN_METHODS

    p = sub.add_parser("identify", help="identify a hysteresis model (pi, rdpi, crpi) from measured data")
    p.add_argument("data", nargs="+", help="CSV files (t_s, u_v, x_um[, f_n]) or native recordings")
    p.add_argument(
        "--model",
        choices=["pi", "rdpi", "crpi"],
        default=None,
        help="model kind (default: the one that serves the data best; crpi needs a load column)",
    )
    p.add_argument("--operators", type=int, default=24, help="play operators in H1 (default 24)")
    p.add_argument("--load-operators", type=int, default=8, help="play operators in H2 (crpi, default 8)")
    p.add_argument(
        "--deadzones",
        type=int,
        default=6,
        help="breakpoints of the asymmetric output operator; 0 keeps the classical symmetric PI",
    )
    p.add_argument("--rate-tau-s", type=float, default=5e-4, help="rate-estimate low-pass time constant (s)")
    p.add_argument("--hidden", type=int, default=8, help="hidden units of the coupling network (crpi)")
    p.add_argument(
        "--train",
        choices=list(TRAIN_METHODS),
        default="lbfgs",
        help="coupling-network training: lbfgs (default) or sdbp (the paper's)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the network initialisation")
    p.add_argument(
        "--delay-s",
        default="0",
        help="input delay of the model (s), or 'auto' to search it (whole samples up to 2 ms); default 0",
    )
    p.add_argument("--window", help="fit window T0:T1 in seconds")
    p.add_argument("--out", required=True, help="model file to write (JSON)")
    _add_json(p)
    p.set_defaults(handler=_cmd_identify)

    e = sub.add_parser("evaluate", help="score a model file on data (the paper's Table 1 metrics)")
    e.add_argument("model", help="model file (JSON)")
    e.add_argument("data", nargs="+", help="CSV files or native recordings")
    e.add_argument("--window", help="score window T0:T1 in seconds (the model runs from each file's start)")
    _add_json(e)
    e.set_defaults(handler=_cmd_evaluate)


# =========================================================================================== simulate
EXCITATIONS = ("sine", "multisine", "chirp", "triangle", "steps", "tv_sine")
LOAD_KINDS = ("none", "constant", "sine", "triangle")  # others: [plant.load_actuator.signal] in the rig


def _floats(option: str, text: str | None) -> list[float] | None:
    """A comma-separated list of numbers given to ``option``; None when not given."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise BadInputError(option, text, "expected comma-separated numbers, e.g. 1,5,20") from None


def _signal_from_args(
    args: argparse.Namespace, kind: str, prefix: str, duration_s: float
) -> tuple[Any, dict[str, Any]]:
    """The validated ``SignalConfig`` of ``--{prefix}excitation``-style options, and its fields."""
    from pydantic import ValidationError

    from sim_backends.config import SignalConfig

    def opt(name: str) -> Any:
        return getattr(args, prefix.replace("-", "_") + name)

    fields: dict[str, Any] = {
        "kind": kind,
        "amplitude_v": opt("amplitude_v"),
        "offset_v": opt("offset_v"),
        "freq_hz": opt("freq_hz"),
    }
    if kind == "sine":
        fields["phase_deg"] = opt("phase_deg")
    if not prefix:
        fields["ramp_s"] = args.ramp_s
        fields["f1_hz"] = args.f1_hz
        if args.sweep_s is not None:
            fields["sweep_s"] = args.sweep_s
        elif kind == "chirp":
            fields["sweep_s"] = duration_s
        freqs = _floats("--freqs-hz", args.freqs_hz)
        fields["freqs_hz"] = freqs if freqs is not None else [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
        times = _floats("--times-s", args.times_s)
        levels = _floats("--levels-v", args.levels_v)
        if kind == "steps" and times is None and levels is None:
            # a square wave between offset ± amplitude, one level every half period
            dwell = 0.5 / fields["freq_hz"] if fields["freq_hz"] > 0 else duration_s
            n = max(1, int(duration_s / dwell)) if dwell > 0 else 1
            times = [dwell * (k + 1) for k in range(n)]
            sign = [1.0 if k % 2 == 0 else -1.0 for k in range(n)]
            levels = [fields["offset_v"] + sg * fields["amplitude_v"] for sg in sign]
        fields["times_s"] = times or []
        fields["levels_v"] = levels or []
    try:
        return SignalConfig.model_validate(fields), fields
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = [str(x) for x in first.get("loc", ())]
        msg = str(first.get("msg", "invalid value")).removeprefix("Value error, ")
        msg = msg.replace("Input should be", "expected")
        if not loc:  # a check across fields: name the first field its message mentions
            loc = [k for k in sorted(fields, key=msg.find) if k in msg][:1]
        option = f"--{prefix}{loc[0].replace('_', '-')}" if loc else f"--{prefix}excitation"
        got = first.get("input")
        shown = None if isinstance(got, dict | list) or got is None else str(got)
        raise BadInputError(option, shown, msg) from None


def _cmd_simulate(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from rtloop.config import load_rig
    from rtloop.telemetry.recording import RecordingWriter
    from rtloop.telemetry.tables import write_csv

    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise BadInputError("--duration", str(args.duration), "expected a number of seconds > 0")
    if not (args.rate_hz > 0 and math.isfinite(args.rate_hz)):
        raise BadInputError("--rate-hz", str(args.rate_hz), "expected a sample rate > 0 (Hz)")
    n = round(args.duration * args.rate_hz)
    if n < 2:
        raise BadInputError("--duration", str(args.duration), "expected at least 2 samples at --rate-hz")
    if n > 50_000_000:
        raise BadInputError("--duration", str(args.duration), f"{n} samples is too many (at most 5e7)")
    excitation, _ = _signal_from_args(args, args.excitation, "", args.duration)
    nyquist = 0.5 * args.rate_hz
    if excitation.max_freq_hz() >= nyquist:
        raise BadInputError(
            "--rate-hz",
            str(args.rate_hz),
            f"expected more than twice the excitation's highest frequency ({excitation.max_freq_hz():g} Hz)",
        )
    overrides = list(args.overrides)
    if args.load is not None:
        if args.load == "none":
            overrides.append("plant.load_actuator.enabled=false")
        else:
            _, load_fields = _signal_from_args(args, args.load, "load-", args.duration)
            overrides.append("plant.load_actuator.enabled=true")
            for key in ("kind", "amplitude_v", "offset_v", "freq_hz", "phase_deg"):
                if key not in load_fields:
                    continue
                overrides.append(f"plant.load_actuator.signal.{key}={json.dumps(load_fields[key])}")
    rig = load_rig(args.rig, overrides)
    plant_cfg = rig.config.plant
    from sim_backends.synthetic import synthesize  # numba: only once the arguments are good

    res = synthesize(plant_cfg, excitation.build(), args.rate_hz, n / args.rate_hz, rig.base_dir)
    out = Path(args.out)
    has_load = bool(np.any(np.isfinite(res["f_n"])))
    columns = {"t_s": res["t_s"], "u_v": res["u_v"], "x_um": res["x_um"]}
    if has_load:
        columns["f_n"] = res["f_n"]
    fmt = "csv" if out.suffix.lower() == ".csv" else "recording"
    try:
        if fmt == "csv":
            write_csv(out, columns)
        else:
            header = {
                "rig": rig.raw,
                "rig_path": str(args.rig),
                "model": None,
                "period_s": 1.0 / args.rate_hz,
                "meta": {
                    "source": "rtloop simulate",
                    "excitation": excitation.model_dump(),
                    "seed": plant_cfg.seed,
                },
            }
            cols = {**columns, "f_n": res["f_n"]}
            with RecordingWriter(out, dict.fromkeys(cols, "<f8"), header) as rec:
                block = 65536
                for a in range(0, n, block):
                    rec.write_block({k: v[a : a + block] for k, v in cols.items()})
    except OSError as exc:
        raise BadInputError(str(out), None, f"cannot write the output ({exc.strerror or exc})") from None
    x = res["x_um"]
    obj: dict[str, Any] = {
        "ok": True,
        "out": str(out),
        "format": fmt,
        "samples": n,
        "duration_s": n / args.rate_hz,
        "rate_hz": args.rate_hz,
        "excitation": args.excitation,
        "columns": list(columns) if fmt == "csv" else ["t_s", "u_v", "x_um", "f_n"],
        "load": has_load,
        "effects": plant_cfg.enabled_effects(),
        "seed": plant_cfg.seed,
        "x_min_um": float(np.min(x)),
        "x_max_um": float(np.max(x)),
        "f_min_n": float(np.min(res["f_n"])) if has_load else None,
        "f_max_n": float(np.max(res["f_n"])) if has_load else None,
    }
    text = (
        f"simulated {n} samples ({n / args.rate_hz:g} s at {args.rate_hz:g} Hz, {args.excitation}) → {out} "
        f"({fmt})\n  x {obj['x_min_um']:.3f} … {obj['x_max_um']:.3f} µm"
        + (f", F {obj['f_min_n']:.2f} … {obj['f_max_n']:.2f} N" if has_load else ", no load")
        + f"\n  effects: {', '.join(obj['effects']) or 'none'}"
    )
    emit(args, obj, text)
    return EXIT_OK


def _add_simulate(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="record synthetic data from a rig's simulated plant (CSV or native recording)",
        description="Drive the rig's [plant] with an excitation and record t_s, u_v, x_um (and f_n). "
        "The excitation is played as a function generator would (on the plant's fine internal grid), so a "
        "reading at t[k] lags the drive by one internal step, not by a recorded sample.",
    )
    p.add_argument("rig", help="rig file (TOML) whose [plant] to simulate")
    p.add_argument("--excitation", required=True, choices=EXCITATIONS, help="excitation voltage waveform")
    p.add_argument("--amplitude-v", type=float, default=50.0, help="amplitude (V, default 50)")
    p.add_argument("--offset-v", type=float, default=50.0, help="offset (V, default 50: 0–100 V)")
    p.add_argument("--freq-hz", type=float, default=5.0, help="frequency; start of a sweep (Hz, default 5)")
    p.add_argument(
        "--phase-deg",
        type=float,
        default=-90.0,
        help="sine phase at t = 0 (deg; default −90: from the bottom)",
    )
    p.add_argument("--f1-hz", type=float, default=100.0, help="end frequency of chirp and tv_sine (Hz)")
    p.add_argument("--sweep-s", type=float, default=None, help="chirp sweep / tv_sine period (s)")
    p.add_argument("--freqs-hz", default=None, help="multisine frequencies, comma-separated (Hz)")
    p.add_argument("--times-s", default=None, help="steps: switching times, comma-separated (s)")
    p.add_argument("--levels-v", default=None, help="steps: levels after each time, comma-separated (V)")
    p.add_argument("--ramp-s", type=float, default=0.0, help="raised-cosine fade-in (s)")
    p.add_argument("--duration", type=float, required=True, help="length of the record (s)")
    p.add_argument("--rate-hz", type=float, default=10000.0, help="sample rate (Hz, default 10000)")
    p.add_argument(
        "--load",
        choices=LOAD_KINDS,
        default=None,
        help="load actuator signal, overriding the rig's [plant.load_actuator.signal]",
    )
    p.add_argument("--load-amplitude-v", type=float, default=50.0, help="load signal amplitude (V)")
    p.add_argument("--load-offset-v", type=float, default=50.0, help="load signal offset (V)")
    p.add_argument("--load-freq-hz", type=float, default=5.0, help="load signal frequency (Hz)")
    p.add_argument("--load-phase-deg", type=float, default=-90.0, help="load sine phase at t = 0 (deg)")
    p.add_argument("--out", required=True, help="output: .csv for CSV, any other name for a recording")
    _add_set(p)
    _add_json(p)
    p.set_defaults(handler=_cmd_simulate)


# =========================================================================================== tune
def _grid_arg(text: str | None, name: str, default: tuple[float, ...]) -> tuple[float, ...]:
    """``A:B:STEP`` (inclusive of B) → the grid; None → ``default``."""
    if text is None:
        return default
    try:
        a, b, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise BadInputError(name, text, "expected START:STOP:STEP, e.g. 5:50:5") from None
    if not (step > 0 and b >= a > 0):
        raise BadInputError(name, text, "expected 0 < START <= STOP and STEP > 0")
    n = math.floor((b - a) / step + 1e-9) + 1
    if n > 10_000:
        raise BadInputError(name, text, f"{n} values is too many (at most 10000)")
    return tuple(round(a + i * step, 10) for i in range(n))


def _cmd_tune(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from rtloop.config import load_rig
    from rtloop.control.tune import PAPER_K_GRID, PAPER_S_GRID, tune

    ks = _grid_arg(args.k_grid, "--k-grid", PAPER_K_GRID)
    ss = _grid_arg(args.s_grid, "--s-grid", PAPER_S_GRID)
    rig = load_rig(args.rig, args.overrides)  # bad input is found here, before any worker starts
    if rig.config.controller.model is None:
        raise BadInputError(str(args.rig), "controller.model", "tuning the MRAC needs its hysteresis model")
    _build_controller(rig)  # the model file loads and is invertible
    workers = args.workers or None
    total = len(ks) * len(ss) + (0 if args.no_refine else 171)
    from tqdm import tqdm

    with (
        ProcessPoolExecutor(max_workers=workers) as ex,
        tqdm(
            total=total,
            desc="tune",
            unit="pair",
            disable=args.json or not sys.stderr.isatty(),
            file=sys.stderr,
        ) as bar,
    ):
        res = tune(
            str(args.rig),
            run_rig,
            args.overrides,
            ks,
            ss,
            refine=not args.no_refine,
            executor=ex,
            progress=bar.update,
        )
    obj = res.summary()
    text = (
        f"best k = {res.k:g}, s = {res.s:g}: settling {res.settling_s * 1e3:.2f} ms, overshoot "
        f"{res.overshoot_pct:.2f} % ({res.stable} of {res.evaluated} pairs stable)\n"
        "  the paper found k = 21, s = 2.8: 0.02 s settling, 0.8 % overshoot"
    )
    emit(args, obj, text)
    return EXIT_OK


def _add_tune(sub: Any) -> None:
    p = sub.add_parser("tune", help="the paper's step-response search for the MRAC gains k and s")
    p.add_argument("rig", help="rig file (TOML) of the simulated rig to tune on")
    p.add_argument("--k-grid", metavar="A:B:STEP", help="k grid (default the paper's 5:50:5)")
    p.add_argument("--s-grid", metavar="A:B:STEP", help="s grid (default the paper's 0.1:10:0.1)")
    p.add_argument("--no-refine", action="store_true", help="skip the finer grid around the best pair")
    p.add_argument("--workers", type=int, default=0, help="worker processes (default: one per core)")
    _add_set(p)
    _add_json(p)
    p.set_defaults(handler=_cmd_tune)


# =========================================================================================== bench
BENCH_SUBJECTS: dict[str, str] = {
    "hysteresis": "rtloop.bench.hysteresis",
    "loop": "rtloop.bench.loop",
    "plant": "rtloop.bench.plant",
    "paper": "rtloop.bench.paper",
    "drivers": "rtloop.bench.drivers",
}


def _cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    mod = importlib.import_module(BENCH_SUBJECTS[args.subject])
    result = mod.run(quick=args.quick)
    emit(args, result, mod.format_text(result))
    return EXIT_OK


def _add_bench(sub: Any) -> None:
    p = sub.add_parser("bench", help="measure speed and jitter (figures for the closing notes)")
    p.add_argument("subject", choices=sorted(BENCH_SUBJECTS), help="what to measure")
    p.add_argument("--quick", action="store_true", help="a short run (smaller sizes), for a smoke test")
    _add_json(p)
    p.set_defaults(handler=_cmd_bench)


# =========================================================================================== diagnose
def _effect_list(option: str, text: str | None) -> list[str] | None:
    """A comma-separated list of effects of the vocabulary; None when not given."""
    if text is None:
        return None
    from sim_backends.config import EFFECT_NAMES

    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in EFFECT_NAMES:
            raise BadInputError(option, n, f"expected effects among {', '.join(EFFECT_NAMES)}")
    if not names:
        raise BadInputError(option, text, "expected at least one effect")
    return names


def _cmd_diagnose(args: argparse.Namespace) -> int:
    if args.diagnose_command == "selftest":
        return _cmd_diagnose_selftest(args)
    if not args.real:
        raise BadInputError("diagnose", None, "expected --real DATA... (or the selftest subcommand)")
    from rtloop.telemetry.tables import read_traces

    effects = _effect_list("--effects", args.effects)
    if args.max_effects < 1:
        raise BadInputError("--max-effects", str(args.max_effects), "expected at least 1")
    traces = read_traces(args.real)
    if args.report is not None:
        from rtloop.telemetry.report import pyplot

        pyplot("rtloop diagnose --report")  # fail now, in one line, not after the work
    from rtloop.diagnose.run import Options, diagnose

    opts = Options(
        twin=args.twin,
        hold=args.replay,
        effects=effects,
        max_effects=args.max_effects,
        workers=max(1, args.workers),
    )
    d = diagnose(traces, opts)
    result = dict(d.result)
    text = result.pop("text")
    if args.report is not None:
        from rtloop.diagnose.report import write_report

        path = write_report(args.report, d)
        result["report"] = str(path)
        text += f"\nreport: {path}"
    emit(args, result, text)
    return EXIT_OK


def _cmd_diagnose_selftest(args: argparse.Namespace) -> int:
    effects = _effect_list("--effects", args.effects)
    if args.seeds < 1:
        raise BadInputError("--seeds", str(args.seeds), "expected at least 1")
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise BadInputError("--duration", str(args.duration), "expected a number of seconds > 0")
    from rtloop.diagnose.selftest import format_selftest, selftest

    out = selftest(effects, args.seeds, args.duration, max(1, args.workers))
    emit(args, out, format_selftest(out))
    return EXIT_OK


def _add_diagnose(sub: Any) -> None:
    from rtloop.diagnose import HOLDS  # a light module: no numba at parse time

    p = sub.add_parser(
        "diagnose",
        help="the sim-to-real gap: where it lies, which unmodelled effect causes it, how far it shrinks",
        description="Replay recorded inputs through a twin and compare with the recorded displacement on "
        "held-out time blocks: the gap as configured, calibrated and against the noise floor, where it "
        "lies, which effect of the vocabulary closes it, and how much.",
    )
    p.add_argument(
        "--real", nargs="+", metavar="DATA", help="recordings (CSV t_s, u_v, x_um[, f_n] or native)"
    )
    p.add_argument(
        "--twin",
        default="pi",
        help="RIG.toml ([plant], noise off), MODEL.json (in an ideal plant), or pi, rdpi, crpi identified on "
        "the fitting part (default pi)",
    )
    p.add_argument(
        "--replay",
        choices=list(HOLDS),
        default="spline",
        help="recorded inputs are a sampled continuous drive (spline, default) or a loop's held commands "
        "(zoh)",
    )
    p.add_argument(
        "--effects", default=None, help="effects to try, comma-separated (default: the vocabulary)"
    )
    p.add_argument("--max-effects", type=int, default=3, help="at most this many effects chained (default 3)")
    p.add_argument("--report", default=None, metavar="DIR", help="write DIR/index.html with the plots")
    p.add_argument(
        "--workers", type=int, default=2, help="processes fitting candidates side by side (default 2)"
    )
    _add_json(p)
    p.set_defaults(handler=_cmd_diagnose)
    dsub = p.add_subparsers(dest="diagnose_command", required=False, parser_class=_Parser)
    st = dsub.add_parser(
        "selftest",
        help="recordings with a known withheld effect: is it named, and how far does the gap shrink",
    )
    st.add_argument("--effects", default=None, help="effects to test, comma-separated (default: all)")
    st.add_argument("--seeds", type=int, default=5, help="cases per effect (default 5)")
    st.add_argument("--duration", type=float, default=20.0, help="length of each recording (s, default 20)")
    st.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    _add_json(st)
    st.set_defaults(handler=_cmd_diagnose)


# =========================================================================================== virtual-device
def _parse_tcp(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6, ``:PORT`` for 127.0.0.1; port 0: any free port)."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        raise BadInputError("--tcp", text, "expected HOST:PORT")
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise BadInputError("--tcp", text, "expected HOST:PORT with an integer port") from None
    if not 0 <= port <= 65535:
        raise BadInputError("--tcp", text, "expected a port in 0..65535")
    return host, port


class _StopSignals:
    """SIGINT/SIGTERM set an event instead of raising, so a device closes its endpoints in order."""

    def __init__(self) -> None:
        import threading

        self.event = threading.Event()
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopSignals:
        import signal

        def handler(signum: int, frame: Any) -> None:
            self.signal = signum
            self.event.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)

    def wait(self, duration_s: float | None) -> int:
        """Block until a signal or ``duration_s``; the exit status that ends the command."""
        self.event.wait(duration_s)
        return EXIT_INTERRUPTED if self.signal is not None else EXIT_OK


def _rig_plant(rig: Any) -> Any:
    from sim_backends.virtual.plant_link import make_plant

    return make_plant(rig.config.plant, rig.base_dir)


def _device_settings(args: argparse.Namespace, rig: Any, kind: str, no_endpoint: str) -> Any:
    """The rig's driver settings for a device that serves the driver ``kind`` and takes no
    ``--tcp``/``--pty`` (``no_endpoint`` says why)."""
    if rig.config.driver.kind != kind:
        raise BadInputError(
            args.rig,
            "driver.kind",
            f"expected {kind!r} for a {args.device} virtual device, got {rig.config.driver.kind!r}",
        )
    if args.tcp or args.pty:
        raise BadInputError("--tcp/--pty", None, no_endpoint)
    return rig.driver_settings


def _serve_gcs(args: argparse.Namespace, rig: Any, stop: _StopSignals) -> int:
    from drivers.gcs import GcsSettings
    from sim_backends.virtual.gcs import DEFAULT_PORT, GcsController, GcsServer

    s = rig.driver_settings  # a gcs rig names the axis and channel its driver will use
    ids = (s.axis, str(s.channel)) if isinstance(s, GcsSettings) else ("1", "1")
    endpoint = _parse_tcp(args.tcp) if args.tcp else ("127.0.0.1", DEFAULT_PORT)
    server = GcsServer(GcsController(_rig_plant(rig), axis=ids[0], channel=ids[1]))
    info: dict[str, Any] = {"device": "gcs", "rig": str(args.rig)}
    if args.pty:
        path = server.open_pty()
        info.update(transport="pty", pty=path, url=path)
        text = f"gcs virtual device on pseudo-terminal {path} (driver.url = {path!r})"
    else:
        try:
            host, port = server.listen_tcp(*endpoint)
        except OSError as exc:
            where = f"{endpoint[0]}:{endpoint[1]}"
            raise BadInputError("--tcp", where, f"cannot listen there ({exc.strerror})") from None
        url = f"socket://{host}:{port}"
        info.update(transport="tcp", host=host, port=port, url=url)
        text = f"gcs virtual device listening on {host}:{port} (driver.url = {url!r})"
    server.start()
    emit(args, info, text)
    try:
        return stop.wait(args.duration)
    finally:
        server.stop()


def _serve_can(args: argparse.Namespace, rig: Any, stop: _StopSignals) -> int:
    from drivers.base import DriverError
    from drivers.can_controller import CanSettings, DbcError, open_bus
    from sim_backends.virtual.can_node import CanNode

    s = _device_settings(args, rig, "can", "a CAN node serves the rig's bus (driver.interface)")
    assert isinstance(s, CanSettings)
    try:
        bus = open_bus(s)
    except DriverError as exc:
        raise BadInputError(args.rig, "driver.interface", str(exc)) from None
    try:
        try:
            node = CanNode(bus, rig.resolve(s.dbc), _rig_plant(rig), id_offset=s.id_offset)
        except DbcError as exc:
            raise BadInputError(args.rig, "driver.dbc", str(exc)) from None
        node.start()
        info = {
            "device": "can",
            "rig": str(args.rig),
            "interface": s.interface,
            "channel": s.resolved_channel(),
            "dbc": str(rig.resolve(s.dbc)),
            "ids": node.ids,
        }
        emit(args, info, f"can virtual node on {s.interface}:{s.resolved_channel()} ({rig.resolve(s.dbc)})")
        try:
            return stop.wait(args.duration)
        finally:
            node.stop()
    finally:
        bus.shutdown()


def _serve_daq(args: argparse.Namespace, rig: Any, stop: _StopSignals) -> int:
    import math
    import time

    from drivers.base import DriverContext, DriverError
    from drivers.pci1716 import Pci1716Driver, Pci1716Settings
    from rtloop.errors import RunFault

    s = _device_settings(args, rig, "pci1716", "the DAQ card emulator is in-process with its driver")
    assert isinstance(s, Pci1716Settings)
    s = s.model_copy(update={"backend": "emulated"})
    context = DriverContext(now=time.monotonic, base_dir=rig.base_dir, plant=_rig_plant(rig))
    driver = Pci1716Driver(s, context)
    period_s = rig.config.loop.period_s
    ticks = 0
    x_lo = f_lo = math.inf
    x_hi = f_hi = -math.inf
    try:
        with driver:
            info = {
                "device": "daq",
                "rig": str(args.rig),
                "transport": "in-process",
                "card": driver.describe(),
            }
            card = driver.describe()
            emit(
                args,
                info,
                f"daq card emulator ({card['board']}) behind the pci1716 driver; self-check loop at "
                f"{1.0 / period_s:g} Hz until interrupted",
            )
            lim = driver.limits
            mid, amp = 0.5 * (lim.u_min_v + lim.u_max_v), 0.4 * (lim.u_max_v - lim.u_min_v)
            t0 = time.monotonic()
            deadline = t0
            end = math.inf if args.duration is None else t0 + args.duration
            while not stop.event.is_set() and deadline < end:
                m = driver.read()
                driver.write(mid + amp * math.sin(2.0 * math.pi * (m.t_s - t0)))  # 1 Hz over 10..90 %
                ticks += 1
                x_lo, x_hi = min(x_lo, m.x_um), max(x_hi, m.x_um)
                if math.isfinite(m.f_n):
                    f_lo, f_hi = min(f_lo, m.f_n), max(f_hi, m.f_n)
                deadline += period_s
                delay = deadline - time.monotonic()
                if delay > 0:
                    stop.event.wait(delay)
            driver.safe_state(rig.config.safety.safe_v)
    except DriverError as exc:
        raise RunFault(f"daq self-check: {exc}") from None
    sys.stderr.write(
        f"daq self-check: {ticks} ticks, x in [{x_lo:.3f}, {x_hi:.3f}] µm, F in [{f_lo:.3f}, {f_hi:.3f}] N\n"
    )
    return EXIT_INTERRUPTED if stop.signal is not None else EXIT_OK


def _cmd_virtual_device(args: argparse.Namespace) -> int:
    from rtloop.config import load_rig

    if args.duration is not None and not args.duration > 0:
        raise BadInputError("--duration", str(args.duration), "expected a number of seconds > 0")
    rig = load_rig(args.rig, args.overrides)
    serve = {"gcs": _serve_gcs, "can": _serve_can, "daq": _serve_daq}[args.device]
    with _StopSignals() as stop:
        return serve(args, rig, stop)


def _add_virtual_device(sub: Any) -> None:
    p = sub.add_parser(
        "virtual-device",
        help="serve a virtual device (the rig's plant behind a DAQ card, GCS controller or CAN node)",
        description="Serve one virtual device until SIGINT/SIGTERM (or --duration). As soon as it is ready "
        "it prints where it listens (with --json as one JSON line). gcs: TCP (default 127.0.0.1:50000) or a "
        "pseudo-terminal; can: the rig's driver.interface/channel; daq: the card emulator is in-process with "
        "the pci1716 driver, so this runs the driver against it in a self-check loop at the rig's period.",
    )
    p.add_argument("device", choices=["daq", "gcs", "can"], help="which device")
    p.add_argument("--rig", required=True, help="rig file (TOML): its [plant], and [driver] for can/daq")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--tcp", metavar="HOST:PORT", help="gcs: listen here (port 0: any free port)")
    where.add_argument("--pty", action="store_true", help="gcs: serve a pseudo-terminal instead of TCP")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (exit 0)")
    _add_set(p)
    _add_json(p)
    p.set_defaults(handler=_cmd_virtual_device)


# =========================================================================================== main
COMMANDS: list[Callable[[Any], None]] = [
    _add_run,
    _add_config,
    _add_identify,
    _add_simulate,
    _add_tune,
    _add_bench,
    _add_export,
    _add_report,
    _add_virtual_device,
    _add_diagnose,
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    parser = _Parser(prog="rtloop", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"rtloop {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; return its exit status."""
    parser = build_parser()
    args = parser.parse_args(list(argv) if argv is not None else None)
    handler: Handler = args.handler
    try:
        return handler(args)
    except BadInputError as exc:
        sys.stderr.write(f"rtloop: {exc}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("rtloop: interrupted\n")
        return EXIT_INTERRUPTED
    except RtloopError as exc:
        sys.stderr.write(f"rtloop: {exc}\n")
        return exc.exit_code
