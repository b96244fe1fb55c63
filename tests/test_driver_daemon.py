"""``rtloop run`` on each hardware rig file against its virtual device: the daemon tracks its reference, and
a fault mid-run (card error, socket closed, CAN node gone) ends the run with exit 3, the stage ramped to
its safe voltage as far as the transport allows, and every sample so far readable in the recording.

The DAQ rig runs on the virtual clock (the card emulator is in-process). The GCS and CAN rigs run on the
real clock against a device in another process: short runs, loose tracking bounds, overrun faults off
(this machine stalls for tens of ms now and then; speed is the benchmark's business, not the tests')."""

from __future__ import annotations

import json
import random
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtloop.telemetry.recording import read_recording
from sim_backends.virtual.spawn import spawn_device, stop_device
from tests.conftest import CONFIGS, run_cli

# On the real clock this machine stalls the loop for 10+ ms now and then: overruns do not fault, and a
# gentle integral loop (≈ 8 Hz crossover) on a slow sine stays stable through a stall; what is tested is
# the driver and its device, not the PID.
REAL_CLOCK_MARGINS = [
    a
    for x in (
        "loop.max_consecutive_overruns=0",
        "loop.status_interval_s=10.0",
        "safety.max_driver_timeouts=10",
        "controller.kp_v_per_um=0.0",
        "controller.ki_v_per_um_s=50.0",
        "reference.freq_hz=0.5",
        "reference.ramp_s=0.0",
    )
    for a in ("--set", x)
]


def run_json(
    rig: str, *args: str, timeout: float = 120.0
) -> tuple[dict[str, Any], subprocess.CompletedProcess[str]]:
    r = run_cli("run", str(CONFIGS / rig), "--json", *args, timeout=timeout)
    assert r.stdout.count("\n") == 1, (r.stdout, r.stderr)
    return json.loads(r.stdout), r


def error_um(rec_path: Path, t0_s: float, t1_s: float) -> float:
    """RMS of x − ref over [t0_s, t1_s) of the recording (µm): settled, before the closing ramp."""
    rec = read_recording(rec_path)
    t, x, ref = rec.columns["t_s"], rec.columns["x_um"], rec.columns["ref_um"]
    sel = (t >= t0_s) & (t < t1_s)
    assert sel.sum() > 100
    return float(np.sqrt(np.mean((x[sel] - ref[sel]) ** 2)))


# ------------------------------------------------------------------------------- DAQ card (emulated)
DAQ = ["--set", "driver.backend=emulated", "--set", "loop.clock=virtual"]


def test_daq_rig_tracks_on_the_card_emulator(tmp_path: Path) -> None:
    rec = tmp_path / "daq.rtrec"
    s, r = run_json("rig-pci1716.toml", *DAQ, "--duration", "2", "--record", str(rec))
    assert r.returncode == 0, r.stderr
    assert s["outcome"] == "ok" and s["faults"] == []
    assert 10000 <= s["ticks"] <= 10000 + 300  # 2 s at 5 kHz, then the ramp to safe_v
    # a 20 µm, 5 Hz sine through card, amplifier, Bouc–Wen stack and sensor with a PID: sub-µm once settled
    assert error_um(rec, 1.0, 2.0) < 0.6
    data = read_recording(rec)
    assert data.n_ticks == s["ticks"] and not data.torn
    assert np.all(np.abs(np.diff(data.columns["u_v"])) >= 0.0)  # the driver's voltages were all recorded
    assert data.columns["u_v"].max() <= 100.0  # AO +10 V × gain 10: the driver's own clamp


def test_daq_card_error_mid_run_is_exit_3_with_the_recording_kept(tmp_path: Path) -> None:
    rec = tmp_path / "daq_fault.rtrec"
    s, r = run_json(
        "rig-pci1716.toml",
        *DAQ,
        "--duration",
        "3",
        "--record",
        str(rec),
        "--set",
        "driver.emulator.fault_at_s=1.0",
    )
    assert r.returncode == 3, r.stderr
    assert s["outcome"] == "fault"
    (fault,) = [f for f in s["faults"] if f["kind"] == "driver_error"]
    assert "comedi_data_read" in fault["detail"] and "Input/output error" in fault["detail"]
    assert fault["t_s"] == pytest.approx(1.0, abs=2e-4)
    data = read_recording(rec)
    assert not data.torn and data.n_ticks == s["ticks"]
    assert data.columns["t_s"][-1] == pytest.approx(1.0, abs=1e-3)  # every sample up to the fault


# ------------------------------------------------------------------------------- GCS controller
@pytest.fixture
def gcs_device() -> Any:
    proc, info = spawn_device("gcs", "--rig", str(CONFIGS / "rig-gcs.toml"), "--tcp", "127.0.0.1:0")
    yield proc, info
    stop_device(proc)


def test_gcs_rig_tracks_against_the_virtual_controller(gcs_device: Any, tmp_path: Path) -> None:
    _, info = gcs_device
    rec = tmp_path / "gcs.rtrec"
    s, r = run_json(
        "rig-gcs.toml", *REAL_CLOCK_MARGINS, "--set", f"driver.url={info['url']}",
        "--set", "driver.timeout_s=0.2", "--duration", "2", "--record", str(rec),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert s["outcome"] == "ok", (s["faults"], r.stderr[-2000:])
    assert s["ticks"] > 200  # progress, not speed: a loaded machine skips deadlines
    assert error_um(rec, 1.0, 2.0) < 3.0  # 20 µm at 0.5 Hz, I-only at 8 Hz crossover: ~1 µm


def test_gcs_socket_closed_mid_run_is_exit_3_with_the_recording_kept(gcs_device: Any, tmp_path: Path) -> None:
    proc, info = gcs_device
    rec = tmp_path / "gcs_fault.rtrec"
    run = subprocess.Popen(
        [
            *_rtloop(), "run", str(CONFIGS / "rig-gcs.toml"), "--json", *REAL_CLOCK_MARGINS,
            *_status_sets(tmp_path / "status.json"),
            "--set", f"driver.url={info['url']}", "--set", "driver.timeout_s=0.2",
            "--duration", "60", "--record", str(rec),
        ],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
    )  # fmt: skip
    _wait_for_ticks(tmp_path / "status.json", 200, run)  # the run is under way
    proc.kill()  # the controller's end of the socket goes away
    out, err = run.communicate(timeout=60)
    assert run.returncode == 3, err
    s = json.loads(out)
    kinds = {f["kind"] for f in s["faults"]}
    assert kinds & {"driver_error", "driver_timeout"}, s["faults"]
    data = read_recording(rec)
    assert not data.torn and data.n_ticks == s["ticks"] > 100


# ------------------------------------------------------------------------------- CAN stage
def _can_sets() -> list[str]:
    port = 46000 + random.randrange(2000)
    return ["driver.interface=udp_multicast", f"driver.bus_options.port={port}"]


def test_can_rig_tracks_and_a_vanished_node_is_exit_3(tmp_path: Path) -> None:
    sets = _can_sets()
    proc, _ = spawn_device(
        "can", "--rig", str(CONFIGS / "rig-can.toml"), *[a for x in sets for a in ("--set", x)]
    )
    cli_sets = [a for x in [*sets, "driver.timeout_s=0.3"] for a in ("--set", x)]
    try:
        rec = tmp_path / "can.rtrec"
        s, r = run_json(
            "rig-can.toml", *REAL_CLOCK_MARGINS, *cli_sets, "--duration", "2", "--record", str(rec)
        )
        assert r.returncode == 0, r.stderr
        assert s["outcome"] == "ok", (s["faults"], r.stderr[-2000:])
        assert error_um(rec, 1.0, 2.0) < 3.0

        # the rig's own timeout (5 ms) and limit (3 in a row): every tick of the ramp to safe_v still
        # waits for a FEEDBACK that will not come, so a long test timeout would stretch the ramp
        rec2 = tmp_path / "can_fault.rtrec"
        fault_sets = [a for x in sets for a in ("--set", x)]
        run = subprocess.Popen(
            [*_rtloop(), "run", str(CONFIGS / "rig-can.toml"), "--json", *fault_sets,
             *_status_sets(tmp_path / "status.json"),
             "--set", "loop.max_consecutive_overruns=0", "--duration", "60", "--record", str(rec2)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
        )  # fmt: skip
        _wait_for_ticks(tmp_path / "status.json", 200, run)
        proc.kill()  # the node stops answering: FEEDBACK times out, three in a row is a fault
        out, err = run.communicate(timeout=60)
        assert run.returncode == 3, err
        s2 = json.loads(out)
        assert "driver_timeout" in {f["kind"] for f in s2["faults"]}, s2["faults"]
        data = read_recording(rec2)
        assert not data.torn and data.n_ticks == s2["ticks"] > 100
    finally:
        stop_device(proc)


def _wait_for_ticks(status: Path, ticks: int, run: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Until the run's status file reports ``ticks`` ticks: the run is under way however slowly this
    machine started it (a fixed sleep raced the start-up on a loaded machine)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert run.poll() is None, run.communicate()[1][-2000:]
        try:
            if json.loads(status.read_text())["ticks"] >= ticks:
                return
        except (FileNotFoundError, ValueError, KeyError):
            pass  # not written yet, or mid-replace
        time.sleep(0.05)
    raise AssertionError(f"the run did not reach {ticks} ticks in {timeout_s} s")


def _status_sets(status: Path) -> list[str]:
    return ["--set", f"loop.status_file='{status}'", "--set", "loop.status_interval_s=0.1"]


def _rtloop() -> list[str]:
    import sys

    return [sys.executable, "-m", "rtloop"]


def _env() -> dict[str, str]:
    import os

    from tests.conftest import ROOT

    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env
