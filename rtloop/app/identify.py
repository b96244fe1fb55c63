"""``rtloop identify`` and ``rtloop evaluate``: fit a hysteresis model to recorded data and write its
model file; score a model file on data (the paper's Table 1 figures); with a report folder, the plots of
the model against the measurement. Data comes in through the reader front door
(:mod:`rtloop.telemetry.readers`: CSV, MAT, HDF5, NPZ, recordings; other names and units by a
:class:`~rtloop.telemetry.columns.ColumnSpec`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rtloop.app.executors import ExecutorSpec, open_executor, parse_executor
from rtloop.errors import BadInputError
from rtloop.identify.checks import Progress
from rtloop.identify.fit import FitOptions
from rtloop.telemetry.columns import ColumnSpec


def check_report_dir(report_dir: str | Path | None, command: str) -> None:
    """Before the work: matplotlib is installed and the report folder can be made (one line if not)."""
    if report_dir is not None:
        from rtloop.telemetry.report import pyplot, report_folder

        pyplot(f"{command} --report")
        report_folder(report_dir)


def _fit(
    data: Sequence[str],
    window: tuple[float, float] | None,
    opts: FitOptions,
    delay_option: str,
    spec: ColumnSpec | None,
    progress: Progress | None = None,
) -> tuple[Any, dict[str, Any], dict[str, Any], Any]:
    """The model identified on the files ``data``, its model file's ``fit`` section, the summary
    ``--json`` prints (without ``out``) and the fit result. A module-level call: executors pickle it.
    With ``opts.initial_state`` auto, each recording's identified memory goes into the fit section next
    to its hash, and into the summary."""
    from rtloop.identify.fit import identify
    from rtloop.identify.memory import memory_record
    from rtloop.telemetry.readers import read_traces

    traces = read_traces(list(data), spec)
    res = identify(traces, window, opts, progress=progress)
    memory = [memory_record(res.model, tr, m) for tr, m in zip(traces, res.initial_turns_v, strict=True)]
    if opts.initial_state == "auto":  # the memory belongs to its recording: kept with its hash
        for d, mem in zip(res.data, memory, strict=True):
            d["initial_state"] = mem
    fit = {
        "data": res.data,
        "window_s": list(res.window) if res.window else None,
        "metrics": dict(res.metrics),
        "options": {
            "operators": opts.n_operators,
            "load_operators": opts.n_load_operators,
            "deadzones": opts.deadzones,
            "rate_tau_s": opts.rate_tau_s,
            "hidden": opts.hidden,
            "train": opts.network_method,
            "seed": opts.seed,
            "delay_s": delay_option,
            "initial_state": opts.initial_state,
        },
        "selection": res.selection,
        "seconds": res.seconds,
    }
    summary: dict[str, Any] = {
        "model": res.model.kind,
        "n_operators": res.model.n_operators,
        "input_delay_s": res.model.input_delay_s,
        "window_s": list(res.window) if res.window else None,
        "metrics": dict(res.metrics),
        "selection": res.selection,
        "seconds": res.seconds,
    }
    if opts.initial_state == "auto":
        summary["initial_state"] = [  # named as the fit section names the recording (as given, not resolved)
            {"path": d["path"], **(m or {"first_turn_v": None, "last_turn_v": None, "remanence_um": 0.0})}
            for d, m in zip(res.data, memory, strict=True)
        ]
    return res.model, fit, summary, (traces, res)


def _fit_task(
    path: str,
    window: tuple[float, float] | None,
    opts: FitOptions,
    delay_option: str,
    spec: ColumnSpec | None,
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """One file's model, fit section and summary (an ``identify --per-file`` task: the data stays here)."""
    model, fit, summary, _ = _fit([path], window, opts, delay_option, spec)
    return model, fit, summary


def identify_files(
    data: Sequence[str | Path],
    window: tuple[float, float] | None,
    opts: FitOptions,
    out: str | Path,
    delay_option: str = "0",
    spec: ColumnSpec | None = None,
    progress: Progress | None = None,
    report_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Identify a model of ``opts.kind`` from the files ``data`` on ``window`` (s) and write it to ``out``;
    the object ``rtloop identify --json`` prints. ``delay_option``: the ``--delay-s`` the user gave
    (recorded in the model file's fit options); ``spec``: the files' columns and units; ``progress``:
    told each step; ``report_dir``: where to write the fit's plots. The options, the output location
    and the report folder are checked before the data is read and fitted. One model from all files is
    one fit: it runs here (:func:`identify_each` fans files out)."""
    from rtloop.identify.checks import check_options
    from rtloop.identify.modelfile import save_model
    from rtloop.telemetry.outfiles import check_output

    check_options(opts)
    check_output(out, "model file")
    check_report_dir(report_dir, "rtloop identify")
    model, fit, summary, (traces, res) = _fit(
        [str(p) for p in data], window, opts, delay_option, spec, progress
    )
    save_model(out, model, fit)
    obj: dict[str, Any] = {"model": summary["model"], "out": str(out)}
    obj.update({k: v for k, v in summary.items() if k != "model"})
    if report_dir is not None:
        from rtloop.identify.fitplots import write_model_report

        files = write_model_report(
            report_dir, res.model, traces, res.window, f"rtloop identify — {out}", res.metrics
        )
        obj["report"] = str(files[-1])
    return obj


def per_file_outputs(data: Sequence[str | Path], out_dir: str | Path) -> list[Path]:
    """``OUT_DIR/<stem>.json`` for each file (bad input when two files share a stem)."""
    seen: dict[str, str] = {}
    outs = []
    for p in data:
        stem = Path(p).stem
        if stem in seen:
            raise BadInputError(str(p), None, f"has the same name as {seen[stem]}: their models would clash")
        seen[stem] = str(p)
        outs.append(Path(out_dir) / f"{stem}.json")
    return outs


def identify_each(
    data: Sequence[str | Path],
    window: tuple[float, float] | None,
    opts: FitOptions,
    out_dir: str | Path,
    delay_option: str = "0",
    spec: ColumnSpec | None = None,
    executor: str | ExecutorSpec | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """``rtloop identify --per-file``: one model per file (the fleet's case: each recording its own stage),
    written to ``OUT_DIR/<stem>.json``; the files are identified side by side on ``executor``
    (:mod:`rtloop.app.executors`). Each task carries the file's absolute path (on a cluster, a path every
    worker can read) and returns the model; the model files are written here. The fits themselves stay
    serial: one fit is seconds, and a file per task keeps every worker busy without nested pools."""
    from rtloop.identify.checks import check_options
    from rtloop.identify.modelfile import save_model
    from rtloop.telemetry.outfiles import check_output
    from rtloop.telemetry.readers import read_traces

    check_options(opts)
    ex = parse_executor(executor)
    outs = per_file_outputs(data, out_dir)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    for out in outs:
        check_output(out, "model file")
    read_traces([str(p) for p in data], spec)  # bad input is found here, before any worker starts
    tasks = [(str(Path(p).resolve()), window, opts, delay_option, spec) for p in data]
    with open_executor(ex) as fan:
        results = fan.map_ordered(_fit_task, tasks, progress)
    models = []
    for p, out, (model, fit, summary) in zip(data, outs, results, strict=True):
        # the model file names the data as the user did, as rtloop identify FILE would
        fit["data"] = [
            {**d, "path": str(p)} if isinstance(d, dict) and "path" in d else d for d in fit["data"]
        ]
        save_model(out, model, fit)
        models.append({"path": str(p), "out": str(out), **summary})
    return {"out": str(out_dir), "models": models}


def evaluate_files(
    model_path: str | Path,
    data: Sequence[str | Path],
    window: tuple[float, float] | None,
    spec: ColumnSpec | None = None,
    report_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Score the model file on each of ``data`` and on all together (the model runs from each file's
    start, from the initial state the model file identified for it when it is one of the model's own
    recordings; ``window`` picks the scored part, an open end reaching the data's end); the object
    ``rtloop evaluate --json`` prints. ``spec`` and ``report_dir`` as for :func:`identify_files`."""
    from rtloop.identify.checks import resolve_window
    from rtloop.identify.fit import score
    from rtloop.identify.modelfile import load_model, recorded_initial_states
    from rtloop.telemetry.readers import read_traces

    model = load_model(model_path)
    check_report_dir(report_dir, "rtloop evaluate")
    traces = read_traces([str(p) for p in data], spec)
    window = resolve_window(traces, window)
    memory = recorded_initial_states(model_path, traces)  # a recording the model file knows starts from it
    overall = score(model, traces, window, None, memory)
    per_file = [
        {"path": tr.source, **score(model, [tr], window, None, [m])}
        for tr, m in zip(traces, memory, strict=True)
    ]
    obj: dict[str, Any] = {**overall, "model": model.kind, "files": per_file}
    if any(m is not None for m in memory):
        obj["initial_state_from_model_file"] = [tr.source for tr, m in zip(traces, memory, strict=True) if m]
    if report_dir is not None:
        from rtloop.identify.fitplots import write_model_report

        title = f"rtloop evaluate — {model_path}"
        files = write_model_report(report_dir, model, traces, window, title, overall)
        obj["report"] = str(files[-1])
    return obj
