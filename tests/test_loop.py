"""The fixed-rate loop and the daemon in-process: the fake stage on the virtual clock."""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.base import DriverContext
from rtloop.config import load_rig
from rtloop.errors import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK
from rtloop.runtime.clock import VirtualClock
from rtloop.runtime.daemon import Daemon
from rtloop.runtime.safety import FLAG_CLAMPED, FLAG_FAULT, FLAG_STOPPING
from rtloop.telemetry.recorder import FLAG_LATE, FLAG_OVERRUN
from rtloop.telemetry.recording import read_recording
from tests.fakes import FakeSettings, FakeStage, Proportional, Scripted

BASE = [
    "loop.clock='virtual'",
    "loop.period_s=0.001",
    "loop.duration_s=1.0",
    "reference.kind='sine'",
    "reference.amplitude_um=4.0",
    "reference.offset_um=5.0",
    "reference.freq_hz=2.0",
    "safety.u_min_v=-20.0",
    "safety.u_max_v=120.0",
    "safety.ramp_s=0.01",
]


def run(
    overrides: list[str] | None = None,
    controller: Any = None,
    record: Path | None = None,
    fake: dict[str, Any] | None = None,
    slow: tuple[float, float] | None = None,
    stop_at_tick: int | None = None,
) -> tuple[dict[str, Any], int, FakeStage]:
    rig = load_rig(None, BASE + (overrides or []))
    clock = VirtualClock()
    driver = FakeStage(FakeSettings(**(fake or {})), DriverContext(now=clock.now_s), clock)
    if slow is not None:
        driver.slow_from_s, driver.slow_s = slow
    ctrl = controller or Proportional()
    daemon = Daemon(rig, driver, ctrl, clock, record_path=record, stream=None, install_signals=False)
    if stop_at_tick is not None:
        real_read = driver.read

        def read() -> Any:
            if daemon.jitter.ticks == stop_at_tick:
                daemon.stop.request("signal SIGTERM", 15)
            return real_read()

        driver.read = read  # type: ignore[method-assign]
    summary, code = daemon.run()
    return summary, code, driver


def test_clean_run_tracks_and_ramps_down(tmp_path: Path) -> None:
    rec = tmp_path / "r.rtrec"
    s, code, drv = run(record=rec)
    assert code == EXIT_OK and s["outcome"] == "ok" and s["faults"] == []
    # 1000 running ticks, then the ramp from the last voltage to safe_v over ramp_s = 10 ms
    assert 1000 < s["ticks"] <= 1000 + 12
    assert s["overruns"] == 0 and s["skipped_ticks"] == 0
    assert s["tracking"]["n_samples"] == 1000
    assert s["tracking"]["rmse_um"] < 0.5
    assert s["final_u_v"] == 0.0 and drv.writes[-1] == 0.0 and drv.closed == 1
    assert [t["to"] for t in s["transitions"]] == ["armed", "running", "stopping", "stopped"]
    r = read_recording(rec)
    assert r.n_ticks == s["ticks"] == s["recorded_ticks"]
    np.testing.assert_allclose(r.columns["t_s"], np.arange(r.n_ticks) * 1e-3, atol=1e-12)
    assert drv.writes[0] == 0.0  # the safe state before arming
    np.testing.assert_array_equal(r.columns["u_v"], drv.writes[1 : 1 + r.n_ticks])
    np.testing.assert_allclose(r.columns["ref_um"], 5.0 + 4.0 * np.sin(2 * np.pi * 2.0 * r.columns["t_s"]))
    assert np.all(r.columns["compute_us"] > 0)  # completed one tick late, by the next append
    assert np.all(r.columns["flags"][-5:] & FLAG_STOPPING)
    assert r.summary is not None and r.summary["ticks"] == s["ticks"]
    assert r.header["rig"]["loop"]["clock"] == "virtual" and r.header["meta"]["controller"] == "mrac"


def test_clamp_is_flagged_in_the_recording(tmp_path: Path) -> None:
    rec = tmp_path / "r.rtrec"
    _s, code, _ = run(["safety.u_max_v=60.0"], record=rec)  # the sine needs up to 90 V
    assert code == EXIT_OK
    flags = read_recording(rec).columns["flags"]
    assert np.any(flags & FLAG_CLAMPED)
    assert max(read_recording(rec).columns["u_v"]) == 60.0


@pytest.mark.parametrize(
    ("fake", "kind"),
    [
        ({"nan_at_s": 0.3}, "sensor_nonfinite"),
        ({"stuck_at_s": 0.3}, "stuck_sensor"),
        ({"stale_at_s": 0.3}, "stale_sensor"),
        ({"timeout_at_s": 0.3}, "driver_timeout"),
        ({"x_offset_um": 30.0}, "envelope"),
    ],
)
def test_faults_ramp_to_safe_and_keep_the_record(tmp_path: Path, fake: dict[str, Any], kind: str) -> None:
    rec = tmp_path / "r.rtrec"
    s, code, drv = run(["safety.x_max_um=25.0", "safety.stuck_ticks=50"], record=rec, fake=fake)
    assert code == EXIT_FAULT and s["outcome"] == "fault"
    assert s["faults"][0]["kind"] == kind
    if kind != "envelope":
        assert s["faults"][0]["t_s"] >= 0.3
    assert drv.writes[-1] == 0.0 and drv.safe_states[-1] == 0.0
    r = read_recording(rec)
    assert r.n_ticks == s["ticks"] and r.summary is not None
    assert r.summary["faults"][0]["kind"] == kind
    faulted = (r.columns["flags"] & FLAG_FAULT) != 0
    assert faulted.any() and r.columns["u_v"][-1] == 0.0
    # during the ramp the output only moves towards safe_v
    u_ramp = r.columns["u_v"][faulted]
    assert np.all(np.diff(np.abs(u_ramp)) <= 1e-12)


def test_transport_error_ends_at_once_in_the_safe_state() -> None:
    s, code, drv = run(fake={"error_at_s": 0.2})
    assert code == EXIT_FAULT and s["faults"][0]["kind"] == "driver_error"
    assert "port closed" in s["faults"][0]["detail"]
    assert s["ticks"] == 200 and drv.safe_states[-1] == 0.0 and drv.closed == 1


def test_controller_exception_is_a_fault() -> None:
    ctrl = Scripted([10.0] * 100 + [ZeroDivisionError("inverse weights not positive")])
    s, code, drv = run(controller=ctrl)
    assert code == EXIT_FAULT
    assert s["faults"][0]["kind"] == "controller_error"
    assert "inverse weights not positive" in s["faults"][0]["detail"]
    assert drv.writes[-1] == 0.0


def test_controller_nan_is_a_fault() -> None:
    s, code, _ = run(controller=Scripted([10.0] * 50 + [math.inf]))
    assert code == EXIT_FAULT and s["faults"][0]["kind"] == "controller_nonfinite"


@pytest.mark.parametrize("policy", ["skip", "catch_up"])
def test_overrun_storm_faults_after_n_in_a_row(tmp_path: Path, policy: str) -> None:
    rec = tmp_path / "r.rtrec"
    # from t = 0.5 s every read takes 2.5 periods of virtual time
    s, code, _ = run(
        [f"loop.overrun_policy='{policy}'", "loop.max_consecutive_overruns=20"],
        record=rec,
        slow=(0.5, 0.0025),
    )
    assert code == EXIT_FAULT and s["faults"][0]["kind"] == "overrun"
    assert "20 overruns in a row" in s["faults"][0]["detail"]
    assert s["overruns"] >= 20
    flags = read_recording(rec).columns["flags"]
    assert int(np.sum((flags & FLAG_OVERRUN) != 0)) == s["overruns"]
    if policy == "skip":
        assert s["skipped_ticks"] >= 40 and np.any(flags & FLAG_LATE)
    else:
        assert s["skipped_ticks"] == 0


def test_overruns_without_the_fault_when_the_policy_says_never() -> None:
    s, code, _ = run(["loop.max_consecutive_overruns=0"], slow=(0.5, 0.0015))
    assert code == EXIT_OK and s["overruns"] > 100 and s["faults"] == []


def test_stop_request_ramps_down_and_exits_130(tmp_path: Path) -> None:
    rec = tmp_path / "r.rtrec"
    s, code, drv = run(["loop.duration_s=100.0"], record=rec, stop_at_tick=300)
    assert code == EXIT_INTERRUPTED and s["outcome"] == "interrupted"
    assert s["stop"]["by"] == "signal SIGTERM"
    assert 300 < s["ticks"] < 320 and drv.writes[-1] == 0.0
    assert read_recording(rec).n_ticks == s["ticks"]


def test_no_signal_handlers_off_the_main_thread() -> None:
    out: dict[str, Any] = {}

    def target() -> None:
        rig = load_rig(None, BASE)
        clock = VirtualClock()
        d = Daemon(
            rig,
            FakeStage(context=DriverContext(now=clock.now_s), clock=clock),
            Proportional(),
            clock,
            stream=None,
        )
        out["s"], out["code"] = d.run()

    th = threading.Thread(target=target)
    th.start()
    th.join()
    assert out["code"] == EXIT_OK


def test_a_garbled_reply_is_a_lost_sample_not_the_end_of_the_run() -> None:
    """One DeviceReplyError (the driver resynchronises after it) holds the output for that tick; only
    ``max_driver_timeouts`` lost samples in a row fault the run."""
    from drivers.base import DeviceReplyError

    rig = load_rig(None, BASE)
    clock = VirtualClock()
    driver = FakeStage(FakeSettings(), DriverContext(now=clock.now_s), clock)
    real_read = driver.read
    calls = {"n": 0}

    def read() -> Any:
        calls["n"] += 1
        if calls["n"] in (300, 600, 601):  # one alone, then two in a row: under the limit of 3
            raise DeviceReplyError("garbled reply: 'A=1.2\\x00'")
        return real_read()

    driver.read = read  # type: ignore[method-assign]
    summary, code = Daemon(rig, driver, Proportional(), clock, stream=None, install_signals=False).run()
    assert code == EXIT_OK and summary["faults"] == []
    # three in a row is the limit: the run faults as for timeouts
    calls["n"] = 0
    clock = VirtualClock()
    driver = FakeStage(FakeSettings(), DriverContext(now=clock.now_s), clock)
    real_read = driver.read

    def read3() -> Any:
        calls["n"] += 1
        if 300 <= calls["n"] < 303:
            raise DeviceReplyError("garbled")
        return real_read()

    driver.read = read3  # type: ignore[method-assign]
    summary, code = Daemon(rig, driver, Proportional(), clock, stream=None, install_signals=False).run()
    assert code == EXIT_FAULT and summary["faults"][0]["kind"] == "driver_timeout"
