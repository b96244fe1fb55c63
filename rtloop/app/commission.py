"""``rtloop commission RIG.toml --out DIR``: from a rig file to a compensated closed loop, in stages.

1. **probe** — :func:`rtloop.app.probe.probe`: the device's name, x (and f_n) at rest at ``safe_v``;
2. **excite** — a short slow ramp measures the stack's gain, then the identification excitation designed
   for the rig (:mod:`rtloop.app.design`: amplitude ladder, minor loops, steps, sweeps, multisines, within
   the safety limits and the displacement envelope) is played open loop and recorded
   (:func:`rtloop.app.excite.excite` through a driver; on the ``sim`` driver ``rtloop simulate``'s grid);
3. **identify** — the CRPI family on that record: ``pi`` and ``rdpi``, and ``crpi`` (the load branch (8)
   and Λ (9)) when the record carries f_n; the input delay searched;
4. **diagnose** — the record against the rig's twin, when the rig file has a ``[plant]``;
5. **tune** — which identified model the MRAC runs, then its gains and lead, by the tracking criterion
   (:mod:`rtloop.app.tune_tracking`: a log sweep of the rig's reference amplitude across its band, the
   load stack on its own multisine, a ±20 % margin), on the twin when there is one, else on the device;
6. **verify** — closed-loop MRAC runs on the device, sines of the reference's size at frequencies across
   the band (none of them the paper's four), against half the paper's Table 2 interpolated in frequency;
   then the same sines with the repetitive correction (``controller.repetitive``, not in the paper), kept
   when it lowers the band's mean error and makes no sine more than 5 % worse;
7. **write** — ``DIR/rig.toml`` (the effective rig: every ``--set``, the model, the gains, a comment on
   each value saying where it came from), ``DIR/model.json``, ``DIR/report.html``, ``DIR/summary.json``.

Identification and scoring never share a signal: the model is fitted on stage 2's record; the gains are
chosen on stage 5's sweep; stage 6 and ``rtloop bench paper --rig DIR/rig.toml`` score on sines.

Every finished stage is written to ``DIR/state.json`` (and its files to ``DIR``); ``start`` (``--from``)
resumes from a stage with the earlier ones read back. The device is driven only through the daemon
(supervisor, ramp to ``safe_v`` at the end, on a fault and on a signal), so an interrupted commissioning
leaves the output at ``safe_v`` and the finished stages on disk (exit 130; a fault: exit 3).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from rtloop.app.commission_stages import (
    STAGES,
    Context,
    Faulted,
    Interrupted,
    Progress,
    stage_diagnose,
    stage_excite,
    stage_identify,
    stage_probe,
    stage_tune,
    stage_verify,
    stage_write,
)
from rtloop.errors import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, BadInputError, RunFault

__all__ = ["STAGES", "Progress", "commission", "commission_text"]


RUN = {
    "probe": stage_probe,
    "excite": stage_excite,
    "identify": stage_identify,
    "diagnose": stage_diagnose,
    "tune": stage_tune,
    "verify": stage_verify,
    "write": stage_write,
}


def _summary(ctx: Context, outcome: str, detail: str, seconds: float) -> dict[str, Any]:
    st = ctx.stages
    out: dict[str, Any] = {
        "ok": outcome == "ok",
        "outcome": outcome,
        "detail": detail,
        "rig": str(ctx.rig_path),
        "out": str(ctx.out),
        "stages_done": [s for s in STAGES if s in st],
        "seconds": seconds,
        "stage_seconds": ctx.state.get("seconds", {}),
    }
    if "tune" in st:
        out["model_kind"] = st["tune"]["model_kind"]
        out["gains"] = st.get("verify", {}).get("params", st["tune"]["params"])
    if "verify" in st:
        out["verify"] = st["verify"]["rows"]
        out["repetitive"] = bool(st["verify"].get("repetitive", False))
    for name in ("rig", "report"):
        if "write" in st:
            out[name + "_file"] = st["write"][name]
    out["model_file"] = str(ctx.out / "model.json") if "tune" in st else None
    return out


def commission(
    rig_path: str | Path,
    out: str | Path,
    overrides: list[str] | None = None,
    start: str = "probe",
    quick: bool = False,
    workers: int | None = None,
    progress: Progress | None = None,
) -> tuple[dict[str, Any], int]:
    """Commission the rig into ``out`` from stage ``start`` (see the module docstring); the summary
    (``summary.json``, the object ``--json`` prints) and the exit status."""
    if start not in STAGES:
        raise BadInputError("--from", start, f"expected one of {', '.join(STAGES)}")
    # the output folder as the user named it from here: the stages write tables there that rig files
    # elsewhere name by path, which a relative path would resolve against the rig file's folder
    ctx = Context(Path(rig_path), list(overrides or []), Path(out).resolve(), quick, workers, progress)
    ctx.rig()  # a bad rig file or --set is bad input before anything moves
    try:
        ctx.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInputError(
            str(out), None, f"cannot make the output folder ({exc.strerror or exc})"
        ) from None
    state_file = ctx.out / "state.json"
    if start != STAGES[0]:
        try:
            ctx.state = json.loads(state_file.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            raise BadInputError(
                str(state_file), None, f"no finished stages to resume from {start!r}"
            ) from None
        missing = [s for s in STAGES[: STAGES.index(start)] if s not in ctx.stages]
        if missing:
            raise BadInputError("--from", start, f"stage {missing[0]!r} has not finished in {ctx.out}")
        if ctx.state.get("rig") != str(ctx.rig_path) or ctx.state.get("overrides") != ctx.overrides:
            raise BadInputError(
                str(ctx.out), None, "holds a commissioning of another rig or other --set values"
            )
        for s in STAGES[STAGES.index(start) :]:
            ctx.stages.pop(s, None)
    else:
        ctx.state = {"rig": str(ctx.rig_path), "overrides": ctx.overrides, "quick": quick, "stages": {}}
    t0 = time.perf_counter()
    outcome, detail, code = "ok", "", EXIT_OK
    try:
        for name in STAGES[STAGES.index(start) :]:
            ts = time.perf_counter()
            ctx.stages[name] = RUN[name](ctx)
            ctx.state.setdefault("seconds", {})[name] = time.perf_counter() - ts
            ctx.save()
    except (Interrupted, KeyboardInterrupt) as exc:
        outcome, detail, code = "interrupted", str(exc) or "interrupted", EXIT_INTERRUPTED
    except (Faulted, RunFault) as exc:
        outcome, detail, code = "fault", str(exc), EXIT_FAULT
    summary = _summary(ctx, outcome, detail, time.perf_counter() - t0)
    (ctx.out / "summary.json").write_text(json.dumps(summary, indent=1, default=str), encoding="utf-8")
    return summary, code


def commission_text(s: dict[str, Any]) -> str:
    """The summary for people."""
    lines = [
        f"commission {s['rig']} → {s['out']}: {s['outcome']}" + (f" ({s['detail']})" if s["detail"] else ""),
        f"  stages done: {', '.join(s['stages_done']) or 'none'} in {s['seconds']:.0f} s",
    ]
    if "gains" in s:
        from rtloop.app.tune_tracking import gains_text

        lines.append(f"  model {s['model_kind']}; {gains_text(s['gains'])}")
    for r in s.get("verify", []):
        mark = "ok" if r["ok"] else "over"
        lines.append(
            f"  {r['freq_hz']:7g} Hz: x − x_d RMSE {r['rmse_um']:.4f} µm (half the paper "
            f"{r['half_paper_rmse_um']:.4f}: {mark})"
        )
    if "rig_file" in s:
        lines.append(f"  rig: {s['rig_file']}   report: {s['report_file']}")
    return "\n".join(lines)
