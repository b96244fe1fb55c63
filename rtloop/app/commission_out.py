"""What ``rtloop commission`` leaves in its folder besides the model: the effective rig file (TOML with a
comment on every value commissioning set), the one-page HTML report with a plot per stage, and the TOML
writer both need (rig files are plain tables, arrays and scalars)."""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

PATH_KEYS = frozenset({"dbc", "path", "record", "status_file"})
"""Keys whose string values name files relative to the rig file: made absolute in the effective rig."""


def toml_value(v: Any) -> str:
    """One TOML value (strings, numbers, booleans, arrays, inline tables)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))


def toml_text(tree: Mapping[str, Any], notes: Mapping[str, str], header: list[str]) -> str:
    """``tree`` as a TOML document; ``notes`` maps dotted keys to a comment written beside the value."""
    lines = [f"# {h}" if h else "#" for h in header]

    def table(prefix: str, node: Mapping[str, Any]) -> None:
        scalars = [(k, v) for k, v in node.items() if not isinstance(v, Mapping)]
        subs = [(k, v) for k, v in node.items() if isinstance(v, Mapping)]
        if prefix:
            lines.append("")
            lines.append(f"[{prefix}]")
        for k, v in scalars:
            key = f"{prefix}.{k}" if prefix else k
            text = f"{k} = {toml_value(v)}"
            note = notes.get(key)
            lines.append(f"{text:<40s} # {note}" if note else text)
        for k, v in subs:
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", tree)
    return "\n".join(lines) + "\n"


def absolute_paths(node: Any, base: Path) -> Any:
    """``node`` with the file names of :data:`PATH_KEYS` made absolute against ``base``."""
    if isinstance(node, Mapping):
        out: dict[str, Any] = {}
        for k, v in node.items():
            if k in PATH_KEYS and isinstance(v, str) and v and not Path(v).expanduser().is_absolute():
                out[k] = str((base / Path(v).expanduser()).resolve())
            else:
                out[k] = absolute_paths(v, base)
        return out
    if isinstance(node, list):
        return [absolute_paths(v, base) for v in node]
    return node


def set_key(tree: dict[str, Any], dotted: str, value: Any) -> None:
    """``tree[a][b]... = value`` for ``dotted`` = ``a.b...`` (tables made as needed)."""
    parts = dotted.split(".")
    node = tree
    for p in parts[:-1]:
        child = node.get(p)
        if not isinstance(child, dict):
            child = {}
            node[p] = child
        node = child
    node[parts[-1]] = value


def write_rig(
    path: Path,
    raw: Mapping[str, Any],
    base: Path,
    values: Mapping[str, tuple[Any, str]],
    header: list[str],
) -> None:
    """The effective rig: ``raw`` (the merged tree, ``--set`` applied) with ``values`` (dotted key →
    (value, where it came from)) set, relative file names made absolute against ``base``."""
    tree = absolute_paths(json.loads(json.dumps(raw, default=str)), base)
    notes = {}
    for key, (value, why) in values.items():
        set_key(tree, key, value)
        notes[key] = why
    path.write_text(toml_text(tree, notes, header), encoding="utf-8")


# ------------------------------------------------------------------------------------------- report
def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _figures(state: Mapping[str, Any], out: Path) -> dict[str, str]:
    """One plot per stage with data on disk (empty without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return {}
    import numpy as np

    figs: dict[str, str] = {}
    stages = state.get("stages", {})
    ex = stages.get("excite")
    if ex and Path(ex.get("recording", "")).is_file():
        from rtloop.telemetry.readers import read_traces

        tr = read_traces([ex["recording"]])[0]
        fig, ax = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
        ax[0].plot(tr.t_s, tr.u_v, lw=0.5)
        ax[0].set_ylabel("u (V)")
        ax[1].plot(tr.t_s, tr.x_um, lw=0.5)
        ax[1].set_ylabel("x (µm)")
        ax[1].set_xlabel("t (s)")
        for seg in ex.get("design", {}).get("segments", []):
            ax[0].axvline(seg["start_s"], color="k", lw=0.3)
        figs["excite"] = _png(fig)
        plt.close(fig)
        idn = stages.get("identify")
        if idn and Path(idn.get("model", "")).is_file():
            from rtloop.identify.modelfile import load_model

            z = load_model(idn["model"]).simulate(tr.t_s, tr.u_v, tr.f_n)
            fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
            ax[0].plot(tr.u_v, tr.x_um, lw=0.3, label="measured")
            ax[0].plot(tr.u_v, z, lw=0.3, label="model")
            ax[0].set_xlabel("u (V)")
            ax[0].set_ylabel("x (µm)")
            ax[0].legend()
            ax[1].plot(tr.t_s, tr.x_um - z, lw=0.3)
            ax[1].set_xlabel("t (s)")
            ax[1].set_ylabel("measured − model (µm)")
            figs["identify"] = _png(fig)
            plt.close(fig)
    tune = stages.get("tune")
    if tune and tune.get("results"):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        pts = [r for r in tune["results"] if r.get("ok") and "lag_s" not in r["params"]]
        if pts:
            sc = ax.scatter(
                [r["params"]["k"] for r in pts],
                [r["params"]["s"] for r in pts],
                c=[r["merit_um"] for r in pts],
                cmap="viridis_r",
            )
            fig.colorbar(sc, label="merit (µm)")
        ax.plot([tune["params"]["k"]], [tune["params"]["s"]], "r*", ms=12)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("k (1/s)")
        ax.set_ylabel("s (1/s)")
        figs["tune"] = _png(fig)
        plt.close(fig)
    ver = stages.get("verify")
    if ver and ver.get("rows"):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        f = [r["freq_hz"] for r in ver["rows"]]
        plain = ver.get("rows_without_repetitive")
        if ver.get("repetitive") and plain:
            ax.loglog(f, [r["rmse_um"] for r in plain], "s:", label="MRAC without the repetitive correction")
            ax.loglog(f, [r["rmse_um"] for r in ver["rows"]], "o-", label="MRAC with it (kept)")
        else:
            ax.loglog(f, [r["rmse_um"] for r in ver["rows"]], "o-", label="MRAC, x − x_d")
        ax.loglog(f, [r["half_paper_rmse_um"] for r in ver["rows"]], "k--", label="half the paper (interp.)")
        ax.set_xlabel("f (Hz)")
        ax.set_ylabel("RMSE (µm)")
        ax.legend()
        figs["verify"] = _png(fig)
        plt.close(fig)
    _ = np
    return figs


def write_report(path: Path, state: Mapping[str, Any]) -> None:
    """``report.html``: each stage's figures, a table and a plot where there is data."""
    figs = _figures(state, path.parent)
    parts = [
        "<!doctype html><meta charset='utf-8'><title>rtloop commission</title>",
        "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto}pre{background:#f4f4f4;"
        "padding:.5em;overflow:auto}</style>",
        f"<h1>rtloop commission: {html.escape(str(state.get('rig', '')))}</h1>",
    ]
    if not figs:
        parts.append("<p>(no plots: install the plot extra, <code>pip install 'rtloop[plot]'</code>)</p>")
    for name, res in state.get("stages", {}).items():
        parts.append(f"<h2>{html.escape(name)}</h2>")
        if name in figs:
            parts.append(f"<img src='{figs[name]}'>")
        shown = {k: v for k, v in res.items() if k not in ("results", "recording_columns")}
        parts.append("<pre>" + html.escape(json.dumps(shown, indent=1, default=str)[:6000]) + "</pre>")
    path.write_text("\n".join(parts), encoding="utf-8")
