"""``rtloop tune RIG.toml``: the MRAC gains k and s — the paper's step-response search (``--criterion
step``, the default) or tracking across the rig's band with a stability margin (``--criterion tracking``,
which also chooses the lead ``lag_s``)."""

from __future__ import annotations

import argparse
import math
from typing import Any

from rtloop.cli.common import add_executor, add_json, add_set, emit, executor_spec, progress_bar
from rtloop.errors import EXIT_OK, BadInputError


def add(sub: Any) -> None:
    p = sub.add_parser(
        "tune",
        help="the MRAC gains k, s: the paper's step search, or tracking across the band (--criterion)",
    )
    p.add_argument("rig", help="rig file (TOML) of the simulated rig to tune on")
    p.add_argument(
        "--criterion",
        choices=("step", "tracking"),
        default="step",
        help="step: the paper's step response (settling, overshoot); tracking: x − x_d on a log sweep across "
        "the band with the load, k ± 20 %% and s ± 20 %% must not ring (also chooses lag_s)",
    )
    p.add_argument(
        "--k-grid", metavar="A:B:STEP", help="k grid (default the paper's 5:50:5; tracking: k·T 0.05 … 0.4)"
    )
    p.add_argument(
        "--s-grid",
        metavar="A:B:STEP",
        help="s grid (default the paper's 0.1:10:0.1; tracking: 0.03 … 0.25 of k)",
    )
    p.add_argument(
        "--lag-grid",
        metavar="LIST",
        help="tracking: lag_s values, comma-separated (s; default -6e-5,-3e-5,0,3e-5)",
    )
    p.add_argument("--no-refine", action="store_true", help="step: skip the finer grid around the best pair")
    add_executor(p)
    add_set(p)
    add_json(p)
    p.set_defaults(handler=handle)


def grid(text: str | None, name: str, default: tuple[float, ...]) -> tuple[float, ...]:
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


def handle(args: argparse.Namespace) -> int:
    if args.criterion == "tracking":
        return tracking(args)
    if args.lag_grid is not None:
        raise BadInputError("--lag-grid", args.lag_grid, "only the tracking criterion chooses lag_s")
    from rtloop.app.tune import PAPER_K_GRID, PAPER_S_GRID, tune_evaluations, tune_rig

    ks = grid(args.k_grid, "--k-grid", PAPER_K_GRID)
    ss = grid(args.s_grid, "--s-grid", PAPER_S_GRID)
    spec = executor_spec(args)
    refine = not args.no_refine
    with progress_bar(args, tune_evaluations(ks, ss, refine), "tune", "pair") as bar:
        res = tune_rig(args.rig, args.overrides, ks, ss, refine, spec, bar.update)
    text = (
        f"best k = {res.k:g}, s = {res.s:g}: settling {res.settling_s * 1e3:.2f} ms, overshoot "
        f"{res.overshoot_pct:.2f} % ({res.stable} of {res.evaluated} pairs stable)\n"
        "  the paper found k = 21, s = 2.8: 0.02 s settling, 0.8 % overshoot"
    )
    emit(args, {"criterion": "step", **res.summary()}, text)
    return EXIT_OK


def tracking(args: argparse.Namespace) -> int:
    from rtloop.app.executors import open_executor
    from rtloop.app.tune_tracking import (
        K_FRACTIONS,
        LAG_GRID_S,
        S_FRACTIONS,
        SMITH_S_FRACTIONS,
        gains_text,
        tracking_evaluations,
        tune_tracking,
    )
    from rtloop.cli.common import floats

    ks = grid(args.k_grid, "--k-grid", ()) or None
    ss = grid(args.s_grid, "--s-grid", ()) or None
    lags = floats("--lag-grid", args.lag_grid)
    if lags is not None and (not lags or any(not (-1e-3 <= v <= 1e-2) for v in lags)):
        raise BadInputError("--lag-grid", args.lag_grid, "expected lags in -0.001 … 0.01 s")
    from rtloop.config import load_rig

    smith = load_rig(args.rig, args.overrides).config.controller.delay_compensation != "none"
    n_s = len(ss or (SMITH_S_FRACTIONS if smith else S_FRACTIONS))
    n = tracking_evaluations(len(ks or K_FRACTIONS), n_s, len(lags or LAG_GRID_S), smith)
    spec = executor_spec(args)
    with progress_bar(args, n, "tune", "run") as bar, open_executor(spec) as fan:
        res = tune_tracking(
            args.rig,
            args.overrides,
            None,
            ks,
            None,
            tuple(lags) if lags is not None else LAG_GRID_S,
            workers=fan.workers,
            executor=fan.executor,
            progress=bar.update,
            s_grid=ss,
        )
    p = res.params
    b = res.best
    edges = res.test.band_edges()
    text = (
        f"best {gains_text(p)}: mean band RMSE "
        f"{b.merit_um:.4f} µm, worst band {b.worst_band_um:.4f} µm ({edges[0]:.3g}–{edges[-1]:.3g} Hz log "
        f"sweep, ±{res.test.amplitude_um:g} µm about {res.test.centre_um:g} µm)\n"
        f"  ±20 % on k and s: {', '.join(f'{r.merit_um:.4f}' for r in res.margin)} µm, none rings; "
        f"{res.evaluated} runs"
    )
    emit(args, res.summary(), text)
    return EXIT_OK
