"""``--report DIR`` of ``identify`` and ``evaluate``: how a model's output compares with the measurement.

PNG files: ``loop.png`` (measured and modelled displacement against the drive, x over u),
``residual_time.png`` (e = x_measured − x_model over time), ``residual_u.png`` (e against u, rising and
falling samples apart) and ``branches.png`` (the error on the rising and the falling branch: its mean
and spread along u, and RMSE / mean |e| / max |e| per branch), with ``index.html`` showing them under a
table of the figures. Only the samples inside the scored window are drawn. matplotlib (the ``plot``
extra) is imported only when a report is written.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.telemetry.report import pyplot, report_folder, write_index

FloatArray = NDArray[np.float64]
FIT_PLOTS = ("loop", "residual_time", "residual_u", "branches")
_MAX_DRAWN = 200_000  # samples per line drawn; more adds nothing visible and costs seconds
_RISING, _FALLING = "rising", "falling"


@dataclass
class FitSeries:
    """One file's window samples: time (s), drive (V), measured and modelled displacement (µm)."""

    source: str
    t_s: FloatArray
    u_v: FloatArray
    x_um: FloatArray
    model_um: FloatArray

    @property
    def error_um(self) -> FloatArray:
        """e = x_measured − x_model (µm)."""
        return np.asarray(self.x_um - self.model_um)


def branch_direction(u: FloatArray, deadband: float | None = None) -> NDArray[np.int8]:
    """+1 on a rising branch, −1 on a falling one. A branch ends at the extreme of the drive that it is
    later seen to have turned back from by more than ``deadband`` (V; default 0.5 % of its span), so
    noise does not flip it; the samples after that extreme are given to the new branch. Samples before
    the first such move take that move's direction."""
    u = np.asarray(u, dtype=float)
    out = np.zeros(u.size, dtype=np.int8)
    if u.size == 0:
        return out
    band = float(deadband) if deadband is not None else 0.005 * (float(np.ptp(u)) or 1.0)
    direction = 0
    lo = hi = extreme = float(u[0])
    lo_i = hi_i = ext_i = 0
    for i, v in enumerate(u.tolist()):
        if direction == 0:  # undecided: the first move by more than the band decides
            if v < lo:
                lo, lo_i = v, i
            if v > hi:
                hi, hi_i = v, i
            if v > lo + band:
                direction, extreme, ext_i = 1, v, i
                out[: lo_i + 1] = -1 if lo_i > 0 else 1
                out[lo_i + 1 : i] = 1
            elif v < hi - band:
                direction, extreme, ext_i = -1, v, i
                out[: hi_i + 1] = 1 if hi_i > 0 else -1
                out[hi_i + 1 : i] = -1
        elif (direction > 0 and v > extreme) or (direction < 0 and v < extreme):
            extreme, ext_i = v, i
        elif abs(v - extreme) > band:  # turned back from the extreme: a new branch began right after it
            direction = -direction
            out[ext_i + 1 : i] = direction
            extreme, ext_i = v, i
        out[i] = direction
    if direction == 0:
        out[:] = 1
    return out


def _figures(e: FloatArray) -> dict[str, float]:
    if e.size == 0:
        return {
            "n_samples": 0,
            "rmse_um": float("nan"),
            "mean_abs_um": float("nan"),
            "max_abs_um": float("nan"),
        }
    a = np.abs(e)
    return {
        "n_samples": int(e.size),
        "rmse_um": float(np.sqrt(np.mean(e * e))),
        "mean_abs_um": float(np.mean(a)),
        "max_abs_um": float(np.max(a)),
    }


def branch_figures(series: Sequence[FitSeries]) -> dict[str, dict[str, float]]:
    """Error figures (µm) on the rising and the falling branch, pooled over ``series``."""
    es = {_RISING: [], _FALLING: []}  # type: dict[str, list[FloatArray]]
    for s in series:
        d = branch_direction(s.u_v)
        es[_RISING].append(s.error_um[d > 0])
        es[_FALLING].append(s.error_um[d < 0])
    return {k: _figures(np.concatenate(v) if v else np.zeros(0)) for k, v in es.items()}


def _thin(n: int) -> slice:
    return slice(None, None, max(1, -(-n // _MAX_DRAWN)))


def _label(s: FitSeries, many: bool, what: str) -> str:
    return f"{what} ({Path(s.source).name})" if many else what


def write_fit_report(
    out_dir: str | Path,
    series: Sequence[FitSeries],
    title: str,
    rows: Sequence[tuple[str, str]] = (),
) -> list[Path]:
    """Write the plots and ``index.html`` into ``out_dir``; ``rows`` are extra (label, value) lines of
    the page's table. Returns the files written."""
    plt = pyplot("--report")
    out = report_folder(out_dir)
    many = len(series) > 1
    files: list[Path] = []
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    def save(fig: Any, name: str) -> None:
        p = out / f"{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    for k, s in enumerate(series):
        th = _thin(s.u_v.size)
        ax.plot(
            s.u_v[th],
            s.x_um[th],
            lw=1.6,
            color="0.65" if not many else colors[k % 10],
            alpha=0.9,
            label=_label(s, many, "measured"),
        )
        ax.plot(
            s.u_v[th],
            s.model_um[th],
            lw=0.9,
            ls="--",
            color="C3" if not many else "k",
            label=_label(s, many, "model"),
        )
    ax.set(xlabel="u (V)", ylabel="x (µm)", title="Measured and modelled loop")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    save(fig, "loop")

    fig, ax = plt.subplots(figsize=(9, 3.4))
    for k, s in enumerate(series):
        th = _thin(s.t_s.size)
        ax.plot(s.t_s[th], s.error_um[th], lw=0.7, color=colors[k % 10], label=Path(s.source).name)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set(xlabel="t (s)", ylabel="e = x − model (µm)", title="Residual over time")
    ax.grid(alpha=0.3)
    if many:
        ax.legend(loc="upper right", fontsize=8)
    save(fig, "residual_time")

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for branch, sign, color in ((_RISING, 1, "C3"), (_FALLING, -1, "C0")):
        us = [s.u_v[branch_direction(s.u_v) == sign] for s in series]
        es = [s.error_um[branch_direction(s.u_v) == sign] for s in series]
        u, e = np.concatenate(us), np.concatenate(es)
        th = _thin(u.size)
        ax.scatter(u[th], e[th], s=2, color=color, alpha=0.35, lw=0, label=f"{branch} u", rasterized=True)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set(xlabel="u (V)", ylabel="e = x − model (µm)", title="Residual against the drive")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, markerscale=4)
    save(fig, "residual_u")

    figures = branch_figures(series)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4.0), gridspec_kw={"width_ratios": [2, 1]})
    u_all = np.concatenate([s.u_v for s in series])
    edges = np.linspace(float(u_all.min()), float(u_all.max()), 31)
    for branch, sign, color in ((_RISING, 1, "C3"), (_FALLING, -1, "C0")):
        u = np.concatenate([s.u_v[branch_direction(s.u_v) == sign] for s in series])
        e = np.concatenate([s.error_um[branch_direction(s.u_v) == sign] for s in series])
        if u.size == 0:
            continue
        idx = np.clip(np.searchsorted(edges, u, side="right") - 1, 0, edges.size - 2)
        counts = np.bincount(idx, minlength=edges.size - 1)
        ok = counts > 0
        mean = np.bincount(idx, weights=e, minlength=edges.size - 1)[ok] / counts[ok]
        sq = np.bincount(idx, weights=e * e, minlength=edges.size - 1)[ok] / counts[ok]
        sd = np.sqrt(np.maximum(sq - mean * mean, 0.0))
        mid = 0.5 * (edges[:-1] + edges[1:])[ok]
        ax.plot(mid, mean, color=color, lw=1.5, marker="o", ms=3, label=f"{branch}: mean e")
        ax.fill_between(mid, mean - sd, mean + sd, color=color, alpha=0.18, lw=0)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set(xlabel="u (V)", ylabel="e (µm)", title="Error per branch along u (mean ± 1 sd)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    keys = (("rmse_um", "RMSE"), ("mean_abs_um", "mean |e|"), ("max_abs_um", "max |e|"))
    x = np.arange(len(keys))
    for j, (branch, color) in enumerate(((_RISING, "C3"), (_FALLING, "C0"))):
        vals = [figures[branch][k] for k, _ in keys]
        bars = bx.bar(x + (j - 0.5) * 0.38, vals, width=0.38, color=color, label=branch)
        bx.bar_label(bars, fmt="%.3g", fontsize=7, padding=1)
    bx.set_xticks(x, [lab for _, lab in keys])
    bx.set(ylabel="µm", title="Error per branch")
    bx.legend(loc="upper left", fontsize=8)
    bx.grid(alpha=0.3, axis="y")
    save(fig, "branches")

    table = list(rows)
    for branch in (_RISING, _FALLING):
        f = figures[branch]
        table.append(
            (
                f"{branch} branch",
                f"{f['n_samples']} samples: RMSE {f['rmse_um']:.4g} µm, mean |e| {f['mean_abs_um']:.4g} µm, "
                f"max |e| {f['max_abs_um']:.4g} µm",
            )
        )
    files.append(write_index(out, title, title, table, FIT_PLOTS))
    return files
