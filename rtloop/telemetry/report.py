"""``rtloop report``: plots of a recording (or any data file) and a one-page HTML summary.

PNG files in the output folder, each drawn when the file holds its columns (a run's recording holds them
all; one written by ``rtloop simulate`` or a measured CSV only t, u, x and maybe F): ``tracking.png``
(reference x_d, measured x, reference-model x_m over time; x alone when that is all there is),
``error.png`` (the tracking error x − x_d and the model-following error e = x − x_m), ``voltage.png``
(controller output and what the driver got), ``hysteresis.png`` (the loop x against u), ``load.png`` (the
load F over time), ``latency.png`` (histograms of wake latency and compute time per tick), and
``index.html`` that shows them under a table of the run summary. matplotlib comes with the ``plot``
extra and is imported only here."""

from __future__ import annotations

import html
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from rtloop.errors import BadInputError, RtloopError
from rtloop.telemetry.readers import Table
from rtloop.telemetry.recording import Recording

PLOTS = ("tracking", "error", "voltage", "hysteresis", "load", "latency")


class MissingExtra(RtloopError):
    """An optional dependency that this command needs is not installed (exit 2, one line)."""

    exit_code = 2


def pyplot(command: str = "rtloop report") -> Any:
    """matplotlib's pyplot on the Agg backend; :class:`MissingExtra` naming ``command`` without it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtra(
            f"{command} needs matplotlib: install the plot extra (pip install 'rtloop[plot]')"
        ) from None
    return plt


def report_folder(path: str | Path) -> Path:
    """The report's output folder, made if needed; one line of bad input when it cannot be."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInputError(
            str(out), None, f"cannot create the report folder ({exc.strerror or exc})"
        ) from None
    return out


def write_index(
    out: Path, title: str, heading: str, rows: Iterable[tuple[str, str]], figures: Iterable[str]
) -> Path:
    """``out/index.html``: a table of (label, value) ``rows`` and each ``figures`` name's ``NAME.png`` below
    it, with a caption; the page a run report and a fit report share."""
    body = "\n".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    imgs = "\n".join(
        f'<figure><img src="{n}.png" alt="{n}"><figcaption>{n}</figcaption></figure>' for n in figures
    )
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; max-width: 1000px; }}
table {{ border-collapse: collapse; margin-bottom: 1em; }}
th, td {{ text-align: left; padding: 2px 10px; border-bottom: 1px solid #ddd; font-size: 0.9em; }}
figure {{ margin: 0.5em 0; }} img {{ max-width: 100%; }}
figcaption {{ font-size: 0.8em; color: #555; }}
</style></head><body>
<h1>{html.escape(heading)}</h1>
<table>
{body}
</table>
{imgs}
</body></html>
"""
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index


def _fmt(v: Any, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}{unit}"
    return f"{v}{unit}"


def _finite(cols: dict[str, Any], name: str) -> bool:
    """True when column ``name`` is there and holds a finite value."""
    c = cols.get(name)
    return c is not None and c.ndim == 1 and c.dtype.kind in "biuf" and bool(np.any(np.isfinite(c)))


def summary_rows(rec: Table | Recording) -> list[tuple[str, str]]:
    """(label, value) rows of the report's table: from the summary frame when there is one, else from
    the columns (a recording cut short by a crash has no summary)."""
    if isinstance(rec, Recording):
        rec = Table.from_recording(rec)
    s = rec.summary or {}
    cols = rec.columns
    rows: list[tuple[str, str]] = [("recording", rec.source), ("ticks recorded", str(rec.n_rows))]
    if rec.torn:
        rows.append(("torn tail", rec.torn_detail))
    period = rec.header.get("period_s")
    rows.append(("period", _fmt(period, " s")))
    meta = rec.header.get("meta", {})
    meta = meta if isinstance(meta, dict) else {}
    if "source" in meta:
        rows.append(("written by", str(meta["source"])))
    for key in ("driver", "controller", "clock"):
        if key in meta:
            rows.append((key, str(meta[key])))
    if s:
        rows.append(("outcome", str(s.get("outcome", ""))))
        for ch in ("latency_us", "compute_us"):
            d = s.get(ch) or {}
            rows.append(
                (
                    ch.replace("_us", " (µs)"),
                    " / ".join(f"{k} {_fmt(d.get(k))}" for k in ("p50", "p99", "p999", "max")),
                )
            )
        rows.append(("overruns", str(s.get("overruns", ""))))
        tr = s.get("tracking") or {}
        rows.append(("tracking error x − x_d, RMSE", _fmt(tr.get("rmse_um"), " µm")))
        rows.append(("tracking error x − x_d, mean |·|", _fmt(tr.get("mean_abs_um"), " µm")))
        rows.append(("model-following error x − x_m, RMSE", _fmt(tr.get("model_rmse_um"), " µm")))
        if tr.get("from_s"):
            rows.append(
                ("tracking figures", f"after the {_fmt(tr.get('from_s'), ' s')} fade-in, no ramp-down")
            )
        for f in s.get("faults") or []:
            rows.append((f"fault {f.get('kind')}", f"t = {_fmt(f.get('t_s'), ' s')}: {f.get('detail', '')}"))
        for w in s.get("warnings") or []:
            rows.append(("warning", str(w)))
    elif rec.n_rows:
        if rec.torn:
            rows.append(("outcome", "no summary frame (the run did not end cleanly)"))
        elif rec.format == "recording":
            rows.append(("outcome", "no summary frame (not the recording of a run)"))
        if _finite(cols, "x_um") and _finite(cols, "ref_um"):
            e = cols["x_um"] - cols["ref_um"]
            e = e[np.isfinite(e)]
            rows.append(("tracking error x − x_d, RMSE", _fmt(float(np.sqrt(np.mean(e * e))), " µm")))
        if _finite(cols, "latency_us"):
            lat = cols["latency_us"][np.isfinite(cols["latency_us"])]
            rows.append(
                ("latency (µs)", f"p50 {_fmt(float(np.percentile(lat, 50)))} / max {_fmt(float(lat.max()))}")
            )
        for name, label, unit in (("u_v", "u", " V"), ("x_um", "x", " µm"), ("f_n", "F", " N")):
            if _finite(cols, name):
                c = cols[name][np.isfinite(cols[name])]
                rows.append(
                    (f"{label} range", f"{_fmt(float(c.min()), unit)} to {_fmt(float(c.max()), unit)}")
                )
    return rows


def write_report(rec: Table | Recording, out_dir: str | Path) -> list[Path]:
    """Write the plots the data allows and ``index.html`` into ``out_dir``; returns the files written."""
    if isinstance(rec, Recording):
        rec = Table.from_recording(rec)
    plt = pyplot()
    if rec.n_rows == 0:
        raise BadInputError(rec.source, None, "the recording holds no ticks to plot")
    c = rec.columns
    if not _finite(c, "t_s"):
        raise BadInputError(rec.source, None, f"no time column 't_s' to plot against (found: {', '.join(c)})")
    drawable = [n for n in ("x_um", "u_v", "u_raw_v", "ref_um", "f_n", "latency_us") if _finite(c, n)]
    if not drawable:
        raise BadInputError(
            rec.source, None, f"none of x_um, u_v, ref_um, f_n, latency_us to plot (found: {', '.join(c)})"
        )
    out = report_folder(out_dir)
    t = c["t_s"]
    files: list[Path] = []
    drawn: list[str] = []

    def has(*names: str) -> bool:
        return all(_finite(c, n) for n in names)

    def save(fig: Any, name: str) -> None:
        p = out / f"{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)
        drawn.append(name)

    if has("x_um"):
        fig, ax = plt.subplots(figsize=(9, 3.6))
        if has("ref_um"):
            ax.plot(t, c["ref_um"], label="reference x_d", lw=1.0)
        ax.plot(t, c["x_um"], label="measured x", lw=1.0)
        if has("xm_um"):
            ax.plot(t, c["xm_um"], label="reference model x_m", lw=0.8, ls="--")
        title = "Tracking" if has("ref_um") else "Displacement"
        ax.set(xlabel="t (s)", ylabel="displacement (µm)", title=title)
        ax.legend(loc="upper right", fontsize=8)
        save(fig, "tracking")

    if has("x_um", "ref_um") or has("e_um"):
        fig, ax = plt.subplots(figsize=(9, 3.2))
        if has("x_um", "ref_um"):
            ax.plot(t, c["x_um"] - c["ref_um"], label="tracking error x − x_d", lw=0.8)
        if has("e_um"):
            ax.plot(t, c["e_um"], label="model-following error x − x_m", lw=0.8)
        ax.set(xlabel="t (s)", ylabel="error (µm)", title="Tracking error")
        ax.legend(loc="upper right", fontsize=8)
        save(fig, "error")

    if has("u_raw_v") or has("u_v"):
        fig, ax = plt.subplots(figsize=(9, 3.2))
        if has("u_raw_v"):
            ax.plot(t, c["u_raw_v"], label="controller u_raw", lw=0.8)
        if has("u_v"):
            ax.plot(t, c["u_v"], label="to the driver u" if has("u_raw_v") else "drive u", lw=1.0)
        ax.set(xlabel="t (s)", ylabel="voltage (V)", title="Voltage")
        ax.legend(loc="upper right", fontsize=8)
        save(fig, "voltage")

    if has("u_v", "x_um"):
        fig, ax = plt.subplots(figsize=(5, 4.5))
        ax.plot(c["u_v"], c["x_um"], lw=0.6)
        ax.set(xlabel="u (V)", ylabel="x (µm)", title="Hysteresis loop")
        save(fig, "hysteresis")

    if has("f_n") and bool(np.nanmax(np.abs(c["f_n"])) > 0.0):  # a load sensor reading zero: nothing to see
        fig, ax = plt.subplots(figsize=(9, 3.2))
        ax.plot(t, c["f_n"], lw=0.8)
        ax.set(xlabel="t (s)", ylabel="load F (N)", title="Load")
        save(fig, "load")

    if has("latency_us") or has("compute_us"):
        fig, ax = plt.subplots(figsize=(9, 3.2))
        for name, label in (("latency_us", "wake latency"), ("compute_us", "compute")):
            if name not in c:
                continue
            v = c[name][np.isfinite(c[name])]
            if v.size:
                hi = max(float(v.max()), 1e-3)
                bins = np.linspace(0.0, hi, 120)
                ax.hist(v, bins=bins, alpha=0.6, label=label, log=True)
        ax.set(xlabel="µs", ylabel="ticks", title="Per-tick latency and compute time")
        ax.legend(loc="upper right", fontsize=8)
        save(fig, "latency")

    name = Path(rec.source).name
    files.append(write_index(out, f"rtloop report — {name}", "rtloop run report", summary_rows(rec), drawn))
    return files
