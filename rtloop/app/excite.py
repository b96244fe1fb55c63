"""``rtloop excite``: an open-loop voltage excitation played through the rig's driver, under the safety
supervisor, recorded as a standard recording (``t_s, u_v, x_um, f_n``, jitter and flags) that
``identify``, ``evaluate`` and ``diagnose`` read.

Before anything moves, the excitation is checked against the rig: sampled as it will be played (at the
loop period; for a device-timed run also on the device's own grid), its peak voltages must lie inside
``[safety] u_min_v … u_max_v`` (narrowed to the hardware's range, as the supervisor narrows it) and its
slew, the largest step between consecutive samples over their interval, must not exceed
``slew_v_per_s``: a waveform the supervisor would have to cut is refused (:class:`BadInputError`, exit
2), so what is recorded is what was asked for. The step from ``safe_v`` to the waveform's first value is
the supervisor's to take (at its slew limit), as at the start of every run.

Host-timed (the default): the daemon's fixed-rate loop at the rig's period, the controller
:class:`rtloop.control.openloop.VoltageFeedthrough` (u = the waveform, V), the supervisor between it and
the driver (clamp, slew, envelope, lost samples; a fault or a signal ramps to ``safe_v``; the end of the
waveform ramps there too), the recorder writing every tick. The recording is the daemon's: ``ref_um`` holds
the waveform (V), ``u_v`` the voltage the driver got.

Device-timed (``device_timed=True``, drivers with ``Driver.device_timed``): the device times the
waveform itself (a GCS controller's wave generator and data recorder at its servo rate; the simulated
plant on its fine grid). The host samples the waveform on the device's grid, passes it through the same
supervisor kernel offline (clamp, slew, then the ramp to ``safe_v`` appended), plays it, watches the
position while it plays (outside the envelope, or a signal, stops the device and ramps to ``safe_v``
from the host) and writes what the device recorded, on the device's clock, in the same columns (no
latency or compute figures: the host did not time it).

``rtloop simulate`` is this module's device-timed playback on the ``sim`` driver of the rig's
``[plant]`` (whatever the rig's driver is), unsupervised: a function generator on the plant's fine grid,
as it always was (:func:`timed_playback` with ``supervise=False``).
"""

from __future__ import annotations

import copy
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import Driver, DriverError, HardwareLimits, TimedGrid, TimedRecord
from rtloop.config import Rig
from rtloop.errors import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, BadInputError, RunFault
from rtloop.signals.config import WaveformSpec

if TYPE_CHECKING:
    from rtloop.signals import Waveform

Progress = Callable[[float, float], None]
"""Called now and then with (seconds played, seconds in all)."""


def _effective_range(rig: Rig, limits: HardwareLimits) -> tuple[float, float]:
    s = rig.config.safety
    return max(s.u_min_v, limits.u_min_v), min(s.u_max_v, limits.u_max_v)


def check_excitation(
    rig: Rig, limits: HardwareLimits, u_v: np.ndarray, period_s: float, where: str = "the loop period"
) -> dict[str, float]:
    """Refuse (:class:`BadInputError`) samples ``u_v`` of an excitation, ``period_s`` apart, whose peaks
    leave the rig's voltage range or whose slew exceeds ``safety.slew_v_per_s``; its figures otherwise."""
    s = rig.config.safety
    src = str(rig.path) if rig.path is not None else "<defaults>"
    lo, hi = _effective_range(rig, limits)
    if not hi > lo:
        raise BadInputError(
            src, "safety", f"the safety range [{s.u_min_v:g}, {s.u_max_v:g}] V and the hardware range "
            f"[{limits.u_min_v:g}, {limits.u_max_v:g}] V do not overlap"
        )  # fmt: skip
    u = np.asarray(u_v, dtype=float)
    if not np.all(np.isfinite(u)):
        raise BadInputError("--excitation", None, "the excitation is not finite everywhere")
    u_min, u_max = float(u.min()), float(u.max())
    slew = float(np.max(np.abs(np.diff(u)))) / period_s if u.size > 1 else 0.0
    if u_max > hi + 1e-9 or u_min < lo - 1e-9:
        bound = f"u_max_v = {hi:g}" if u_max > hi else f"u_min_v = {lo:g}"
        raise BadInputError(
            "--excitation",
            None,
            f"the excitation spans {u_min:.4g} … {u_max:.4g} V, beyond {bound} V of {src} "
            "(safety, narrowed to the hardware's range): refused before anything moved",
        )
    if slew > s.slew_v_per_s * (1 + 1e-9):
        raise BadInputError(
            "--excitation",
            None,
            f"the excitation slews at {slew:.4g} V/s sampled at {where}, beyond safety.slew_v_per_s = "
            f"{s.slew_v_per_s:g} V/s of {src} (steps: at most {s.slew_v_per_s * period_s:.3g} V a sample): "
            "refused before anything moved",
        )
    return {"u_min_v": u_min, "u_max_v": u_max, "slew_v_per_s": slew}


def _sample_period(duration_s: float, period_s: float) -> np.ndarray:
    return np.arange(max(2, math.ceil(duration_s / period_s - 1e-9)), dtype=float) * period_s


# ----------------------------------------------------------------------------------- device-timed
@dataclass
class TimedPlayback:
    """A device-timed playback: the grid, the table played, where the waveform proper ended (points),
    and what the device recorded."""

    grid: TimedGrid
    table: np.ndarray
    n_main: int
    record: TimedRecord

    @property
    def duration_s(self) -> float:
        """Seconds of waveform proper (before the ramp to ``safe_v``)."""
        return self.n_main / self.grid.points_per_s


def supervised_table(rig: Rig, limits: HardwareLimits, u_raw: np.ndarray, points_per_s: float) -> np.ndarray:
    """``u_raw`` (V, one per device point) through the safety supervisor's kernel on the device's grid
    (clamp, slew), then its ramp to ``safe_v`` appended, as the loop's supervisor would play them. The
    sample checks (envelope, stale and stuck sensor) are the live watch's business, not the table's."""
    from rtloop.runtime.safety import Supervisor

    cfg = rig.config.safety.model_copy(
        update={"x_min_um": -math.inf, "x_max_um": math.inf, "stale_ticks": 0, "stuck_ticks": 0}
    )
    period = 1.0 / points_per_s
    sup = Supervisor(cfg, period, limits)
    sup.warm_up()
    sup.arm()
    out = [sup.filter(float(v), 0.0, 0, k * period) for k, v in enumerate(u_raw)]
    t = len(out) * period
    sup.stop(t, "end of the excitation")
    while not sup.done:
        out.append(sup.filter(math.nan, 0.0, 0, t))
        t += period
    return np.asarray(out, dtype=float)


def timed_playback(
    rig: Rig,
    driver: Driver,
    wave: Waveform,
    duration_s: float,
    rate_hz: float | None = None,
    *,
    supervise: bool = True,
    watch: Callable[[float, float, float], str | None] | None = None,
) -> TimedPlayback:
    """Plan, compute and play ``duration_s`` of ``wave`` timed by the (open) ``driver``. ``supervise``:
    the table goes through :func:`supervised_table` and is checked on the device's grid (refused: exit 2,
    before it plays); without it the waveform is played as sampled, like a function generator."""
    grid = driver.plan_timed(duration_s, rate_hz)
    table = np.zeros(0)
    n_main = 0
    for _ in range(4):  # the appended ramp may need a longer plan, whose grid may differ
        pps = grid.points_per_s
        n_main = min(grid.n_points, max(2, round(duration_s * pps)))
        raw = wave.sample(grid.point_times()[:n_main])
        if supervise:
            check_excitation(rig, driver.limits, raw, 1.0 / pps, "the device's grid")
            table = supervised_table(rig, driver.limits, raw, pps)
        else:
            table = raw
        if table.shape[0] <= grid.n_points:
            break
        grid = driver.plan_timed(table.shape[0] / pps + grid.record_period_s, rate_hz)  # whole records
    else:
        raise RunFault(f"{driver.transport}: no plan of the device fits the excitation and its ramp to safe")
    if table.shape[0] < grid.n_points:  # the device plays whole records: hold the last value
        table = np.concatenate((table, np.full(grid.n_points - table.shape[0], table[-1])))
    try:
        record = driver.play_timed(table, grid, watch)
    except DriverError as exc:
        if exc.partial is None:
            raise
        raise PlaybackFault(exc, TimedPlayback(grid, table, n_main, exc.partial)) from exc
    return TimedPlayback(grid, table, n_main, record)


class PlaybackFault(DriverError):
    """A driver failure during a device-timed playback (``cause``), with what the device had recorded
    before it (``playback``: its record is ``DriverError.partial``)."""

    def __init__(self, cause: DriverError, playback: TimedPlayback) -> None:
        super().__init__(str(cause))
        self.cause = cause
        self.playback = playback


# ----------------------------------------------------------------------------------- the command
def _recording_columns(play: TimedPlayback, wave: Waveform) -> dict[str, np.ndarray]:
    """The device's record in the daemon recording's columns (:data:`rtloop.telemetry.recorder.COLUMNS`)."""
    from rtloop.telemetry.recorder import FLAG_BITS

    rec = play.record
    n = rec.t_s.shape[0]
    ref = wave.sample(rec.t_s)
    main = rec.t_s < play.duration_s
    nan = np.full(n, math.nan)
    return {
        "t_s": rec.t_s,
        "ref_um": ref,
        "x_um": rec.x_um,
        "f_n": rec.f_n,
        "u_raw_v": np.where(main, ref, math.nan),
        "u_v": rec.u_v,
        "xm_um": nan,
        "e_um": nan,
        "latency_us": np.zeros(n),
        "compute_us": np.zeros(n),
        "flags": np.where(main, 0, FLAG_BITS["stopping"]).astype(np.int32),
    }


def _check_writable(out: Path) -> None:
    """Create ``out`` (empty) now, so a path that cannot be written is bad input before anything moves."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with out.open("wb"):
            pass
    except OSError as exc:
        raise BadInputError(str(out), None, f"cannot create the recording ({exc.strerror or exc})") from None


def _write_timed_recording(
    out: Path,
    rig: Rig,
    play: TimedPlayback | None,
    wave: Waveform,
    meta: dict[str, Any],
    summary: dict[str, Any],
) -> None:
    """The native recording of a device-timed run: the daemon's header and columns, the device's record
    period, the summary frame."""
    from rtloop.runtime.clock import make_clock
    from rtloop.runtime.daemon import recording_header
    from rtloop.telemetry.recorder import COLUMN_DTYPES, FLAG_BITS
    from rtloop.telemetry.recording import RecordingWriter

    header = recording_header(rig, make_clock("virtual"), "open loop", meta)
    header["flag_bits"] = FLAG_BITS
    if play is not None:
        header["period_s"] = play.grid.record_period_s
        header["meta"]["device_timing"] = json_safe(play.grid.info)
    try:
        with RecordingWriter(out, COLUMN_DTYPES, header) as writer:
            if play is not None:
                _write_timed_blocks(writer, play, wave)
            writer.write_summary(json_safe(summary))
    except OSError as exc:
        raise BadInputError(str(out), None, f"cannot write the recording ({exc.strerror or exc})") from None


def _write_timed_blocks(writer: Any, play: TimedPlayback, wave: Waveform) -> None:
    cols = _recording_columns(play, wave)
    block = 8192
    n = cols["t_s"].shape[0]
    for a in range(0, n, block):
        writer.write_block({k: v[a : a + block] for k, v in cols.items()})


def json_safe(obj: Any) -> Any:
    """``obj`` as plain msgpack/JSON types (numbers, strings, lists, maps)."""
    import json

    return json.loads(json.dumps(obj, default=str))


def _ranges(path: Path) -> dict[str, Any]:
    """Samples and the u and x ranges of a recording, read back (also proves it reads)."""
    from rtloop.telemetry.recording import read_recording

    rec = read_recording(path)
    u, x = rec.columns.get("u_v"), rec.columns.get("x_um")
    if u is None or x is None or u.size == 0:
        return {"samples": 0, "u_range_v": None, "x_range_um": None}
    fin = x[np.isfinite(x)]
    return {
        "samples": int(u.size),
        "u_range_v": [float(np.nanmin(u)), float(np.nanmax(u))],
        "x_range_um": [float(fin.min()), float(fin.max())] if fin.size else None,
    }


def excite(
    rig: Rig,
    excitation: WaveformSpec,
    duration_s: float,
    out: str | Path,
    *,
    device_timed: bool = False,
    rate_hz: float | None = None,
    progress: Progress | None = None,
    quiet: bool = True,
    install_signals: bool = True,
) -> tuple[dict[str, Any], int]:
    """Play ``excitation`` (a voltage waveform spec) for ``duration_s`` through ``rig``'s driver and record
    it to ``out`` (see the module docstring). ``rate_hz``: device-timed only, the record rate asked for
    (None: as fast as the device's memory allows; the ``sim`` device: its ``timed_rate_hz``).
    ``progress(done_s, total_s)`` is called a few times a second; ``quiet``: no status lines on stderr.

    Returns the result (the object ``rtloop excite --json`` prints) and the exit status: 0, 3 (a fault:
    the output was ramped to ``safe_v``, the recording holds what came before it), 130 (a signal).
    Raises :class:`BadInputError` (nothing moved) for an excitation outside the rig's limits, a driver that
    cannot time a waveform when ``device_timed``, or an unwritable output, and :class:`RunFault` when the
    device cannot be reached."""
    from rtloop.app.wiring import build_clock, build_driver

    out = Path(out)
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise BadInputError("--duration", str(duration_s), "expected a number of seconds > 0")
    wave = excitation.build(rig.base_dir)
    period = rig.config.loop.period_s
    if excitation.max_freq_hz() >= 0.5 / period:
        raise BadInputError(
            "--excitation",
            None,
            f"its highest frequency ({excitation.max_freq_hz():g} Hz) is not below half the loop rate "
            f"({0.5 / period:g} Hz)",
        )
    clock = build_clock(rig)
    driver = build_driver(rig, clock)
    figures = check_excitation(rig, driver.limits, wave.sample(_sample_period(duration_s, period)), period)
    if device_timed and not driver.device_timed:
        raise BadInputError("--device-timed", None, f"the {driver.kind} driver cannot time a waveform itself")
    meta = {
        "source": "rtloop excite",
        "excitation": excitation.model_dump(),
        "duration_s": duration_s,
        "timing": "device" if device_timed else "host",
    }
    if device_timed:
        return _excite_device_timed(rig, driver, wave, excitation, duration_s, out, rate_hz, progress, meta,
                                    figures, install_signals)  # fmt: skip
    return _excite_host_timed(rig, driver, clock, wave, excitation, duration_s, out, progress, meta, figures,
                              quiet, install_signals)  # fmt: skip


def _excite_host_timed(
    rig: Rig,
    driver: Driver,
    clock: Any,
    wave: Waveform,
    excitation: WaveformSpec,
    duration_s: float,
    out: Path,
    progress: Progress | None,
    meta: dict[str, Any],
    figures: dict[str, float],
    quiet: bool,
    install_signals: bool,
) -> tuple[dict[str, Any], int]:
    import sys

    from rtloop.control.openloop import VoltageFeedthrough
    from rtloop.runtime.daemon import Daemon

    rig = copy.copy(rig)  # the caller's rig keeps its own duration
    rig.config = rig.config.model_copy(deep=True)
    rig.config.loop.duration_s = duration_s
    device: list[str] = []
    daemon = Daemon(
        rig,
        driver,
        VoltageFeedthrough(),
        clock,
        record_path=out,
        stream=None if quiet else sys.stderr,
        install_signals=install_signals,
        reference=wave,
        on_open=lambda d: device.append(d.identity()),
        controller_name="open loop",
        meta=meta,
    )
    done = threading.Event()
    period = rig.config.loop.period_s

    def report() -> None:
        while not done.wait(0.25):
            if progress is not None:
                progress(min(daemon.jitter.ticks * period, duration_s), duration_s)

    reporter = threading.Thread(target=report, name="rtloop-excite-progress", daemon=True)
    reporter.start()
    try:
        summary, code = daemon.run()
    finally:
        done.set()
        reporter.join()
    open_faults = [f for f in summary["faults"] if f["detail"].startswith("open:")]
    if open_faults and not device:
        out.unlink(missing_ok=True)  # nothing was recorded: no file that looks like a run
        detail = open_faults[0]["detail"].removeprefix("open: ")
        raise RunFault(f"cannot reach the {driver.kind} device over {driver.transport}: {detail}")
    if progress is not None and code == EXIT_OK:
        progress(duration_s, duration_s)
    result = {
        "ok": summary["ok"],
        "outcome": summary["outcome"],
        "timing": "host",
        "rig": summary["rig"],
        "device": device[0] if device else None,
        "transport": driver.transport,
        "out": str(out),
        "excitation": excitation.kind,
        "spec": excitation.model_dump(),
        "duration_s": duration_s,
        "period_s": rig.config.loop.period_s,
        "rate_hz": 1.0 / rig.config.loop.period_s,
        "planned": figures,
        "ticks": summary["ticks"],
        "latency_us": summary["latency_us"],
        "overruns": summary["overruns"],
        "faults": summary["faults"],
        "stop": summary["stop"],
        "final_u_v": summary["final_u_v"],
        "warnings": summary["warnings"],
        **_ranges(out),
    }
    return result, code


def _excite_device_timed(
    rig: Rig,
    driver: Driver,
    wave: Waveform,
    excitation: WaveformSpec,
    duration_s: float,
    out: Path,
    rate_hz: float | None,
    progress: Progress | None,
    meta: dict[str, Any],
    figures: dict[str, float],
    install_signals: bool,
) -> tuple[dict[str, Any], int]:
    import contextlib

    from rtloop.app.probe import ramp, safety_ranges, unreachable
    from rtloop.runtime.loop import StopRequest
    from rtloop.runtime.stop_signals import stop_on_signals

    s = rig.config.safety
    safe_v = float(safety_ranges(rig, driver)["safe_v"])
    _check_writable(out)
    stop = StopRequest()
    faults: list[dict[str, Any]] = []
    play: TimedPlayback | None = None
    identity = None
    t_started = time.monotonic()
    ramp_period = max(rig.config.loop.period_s, 1e-3)

    last_report = [0.0]

    def watch(t_s: float, x_um: float, fraction: float) -> str | None:
        now = time.monotonic()
        if progress is not None and now - last_report[0] >= 0.1:
            last_report[0] = now
            progress(min(fraction * duration_s, duration_s), duration_s)
        if stop.requested:
            return stop.why
        if not (math.isfinite(x_um) and s.x_min_um <= x_um <= s.x_max_um):
            detail = f"x_um = {x_um:g} outside [{s.x_min_um:g}, {s.x_max_um:g}]"
            faults.append({"t_s": t_s, "kind": "envelope", "detail": detail})
            return "envelope"
        return None

    signals = stop_on_signals(stop) if install_signals else contextlib.nullcontext()
    with signals:
        try:
            driver.open()
        except DriverError as exc:
            out.unlink(missing_ok=True)
            raise unreachable(driver, exc) from None
        try:
            identity = driver.identity()
            start = driver.limits.clamp(0.0)
            if start != safe_v:
                ramp(driver, start, safe_v, _ramp_rate(rig, start, safe_v), ramp_period)
            play = timed_playback(rig, driver, wave, duration_s, rate_hz, watch=watch)
            if not play.record.complete and play.record.u_v.size:
                last = float(play.record.u_v[-1])
                ramp(driver, last, safe_v, _ramp_rate(rig, last, safe_v), ramp_period)
        except DriverError as exc:
            cause = exc.cause if isinstance(exc, PlaybackFault) else exc
            if isinstance(exc, PlaybackFault):
                play = exc.playback  # the samples read from the device before it failed are kept
            detail = f"{type(cause).__name__}: {cause}"
            faults.append({"t_s": time.monotonic() - t_started, "kind": "driver_error", "detail": detail})
        except BadInputError:  # refused on the device's grid: nothing played
            out.unlink(missing_ok=True)
            raise
        finally:
            driver.safe_state(safe_v)
            driver.close()
    if faults:
        outcome, code = "fault", EXIT_FAULT
    elif stop.requested:
        outcome, code = "interrupted", EXIT_INTERRUPTED
    else:
        outcome, code = "ok", EXIT_OK
    grid = play.grid if play is not None else None
    summary: dict[str, Any] = {
        "ok": outcome == "ok",
        "outcome": outcome,
        "timing": "device",
        "rig": str(rig.path) if rig.path is not None else None,
        "device": identity,
        "transport": driver.transport,
        "out": str(out),
        "excitation": excitation.kind,
        "spec": excitation.model_dump(),
        "duration_s": duration_s,
        "period_s": grid.record_period_s if grid else None,
        "rate_hz": 1.0 / grid.record_period_s if grid else None,
        "planned": figures,
        "device_timing": dict(grid.info) if grid else None,
        "faults": faults,
        "stop": {"by": stop.why if stop.requested else (play.record.stopped_by if play else "")},
        "final_u_v": safe_v,
    }
    _write_timed_recording(out, rig, play, wave, meta, summary)
    summary.update(_ranges(out))
    if progress is not None and code == EXIT_OK:
        progress(duration_s, duration_s)
    return summary, code


def _ramp_rate(rig: Rig, start_v: float, target_v: float) -> float:
    """The supervisor's ramp rate from ``start_v`` to ``target_v`` (|Δ| / ramp_s, at most the slew)."""
    s = rig.config.safety
    rate = s.slew_v_per_s
    if s.ramp_s > 0 and start_v != target_v:
        rate = min(rate, abs(target_v - start_v) / s.ramp_s)
    return rate


def excite_text(r: dict[str, Any]) -> str:
    """The result for people."""
    lines = [
        f"{r['out']}: {r['outcome']} — {r['excitation']} for {r['duration_s']:g} s, {r['timing']}-timed"
        + (f" at {r['rate_hz']:g} Hz" if r.get("rate_hz") else "")
        + f", {r.get('samples', 0)} samples",
        f"  device: {r['device']} ({r['transport']})",
    ]
    if r.get("u_range_v"):
        lines.append(f"  u {r['u_range_v'][0]:.3f} … {r['u_range_v'][1]:.3f} V")
    if r.get("x_range_um"):
        lines.append(f"  x {r['x_range_um'][0]:.3f} … {r['x_range_um'][1]:.3f} µm")
    if r.get("device_timing"):
        info = r["device_timing"]
        lines.append("  device timing: " + ", ".join(f"{k} {v}" for k, v in info.items() if k != "device"))
    if r.get("latency_us"):
        lines.append(
            f"  latency p99 {r['latency_us'].get('p99', math.nan):.1f} µs, overruns {r.get('overruns')}"
        )
    for f in r["faults"]:
        lines.append(f"  fault {f['kind']} at t = {f['t_s']:.4f} s: {f['detail']}")
    return "\n".join(lines)
