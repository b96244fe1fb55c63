"""``rtloop virtual-device {daq,gcs,can}``: the ready line, the drivers (and pipython) against the served
device in another process, SIGINT, and bad arguments → one line, exit 2."""

from __future__ import annotations

import json
import random
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.base import DriverContext
from rtloop.config import load_rig
from sim_backends.virtual.spawn import DeviceStartError, spawn_device, stop_device
from tests.conftest import CONFIGS, run_cli


def _start(*args: str) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    """``rtloop virtual-device ARGS --json`` in the background; its ready line, parsed."""
    try:
        return spawn_device(*args, timeout_s=60.0)
    except DeviceStartError as exc:
        pytest.fail(str(exc))


def _stop(proc: subprocess.Popen[str]) -> tuple[int, str]:
    return stop_device(proc)


@pytest.fixture
def gcs_tcp() -> Iterator[tuple[subprocess.Popen[str], dict[str, object]]]:
    proc, info = _start("gcs", "--rig", str(CONFIGS / "rig-gcs.toml"), "--tcp", "127.0.0.1:0")
    yield proc, info
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


# ------------------------------------------------------------------------------- serving
def test_gcs_over_tcp_serves_pipython_and_the_rig(
    gcs_tcp: tuple[subprocess.Popen[str], dict[str, object]],
) -> None:
    proc, info = gcs_tcp
    assert info["device"] == "gcs" and info["transport"] == "tcp"
    port = int(info["port"])  # type: ignore[call-overload]
    assert port > 0 and info["url"] == f"socket://127.0.0.1:{port}"

    from pipython import GCSDevice, datarectools
    from pipython.pidevice.interfaces.pisocket import PISocket

    gateway = PISocket("127.0.0.1", port)
    with GCSDevice(gateway=gateway) as dev:
        assert "GCS 2.0" in dev.qIDN()
        dev.messages.timeout = 300  # ms: pipython probes SPA? 0x16000201 first, which E-709s do not have
        # a context: pipython registers the recorder's callback on every gateway until cleaned up
        with datarectools.Datarecorder(dev) as drec:
            drec.numvalues = 200  # asks maxnumvalues: the probe above
            dev.messages.timeout = 10000
            drec.options = (
                datarectools.RecordOptions.OPENLOOP_INPUT_14,
                datarectools.RecordOptions.ACTUAL_POSITION_2,
            )
            drec.sources = dev.axes[0]
            drec.trigsources = datarectools.TriggerSources.POSITION_CHANGING_COMMAND_1
            drec.arm()
            dev.SVA("1", 30.0)  # triggers the recorder: 200 servo cycles of the step response
            header, (u, x) = drec.getdata(timeout=10)
            assert header["NDATA"] == 200 and drec.servotime == pytest.approx(1e-4)
            assert u == [30.0] * 200 and x[-1] > x[0]
            time.sleep(0.05)
            assert dev.qVOL()[1] == pytest.approx(30.0, abs=0.5)
            assert dev.qPOS()["1"] > 0.0
    gateway.close = lambda: None  # closed by GCSDevice already

    from drivers.gcs import GcsDriver

    rig = load_rig(
        CONFIGS / "rig-gcs.toml", [f"driver.url=socket://127.0.0.1:{port}", "driver.timeout_s=0.5"]
    )
    with GcsDriver(rig.driver_settings, DriverContext(now=time.monotonic)) as d:
        for _ in range(200):
            d.read()
            d.write(40.0)
            time.sleep(0.001)
        m = d.read()
    assert m.x_um > 0.0 and d.u_measured_v == pytest.approx(40.0, abs=0.5)
    code, err = _stop(proc)
    assert code == 130 and "Traceback" not in err


def test_gcs_over_a_pty() -> None:
    proc, info = _start("gcs", "--rig", str(CONFIGS / "rig-gcs.toml"), "--pty")
    try:
        assert info["transport"] == "pty" and str(info["pty"]).startswith("/dev/")
        from drivers.gcs import GcsDriver

        rig = load_rig(CONFIGS / "rig-gcs.toml", [f"driver.url={info['pty']}", "driver.timeout_s=0.5"])
        with GcsDriver(rig.driver_settings, DriverContext(now=time.monotonic)) as d:
            for _ in range(50):
                d.read()
                d.write(20.0)
        assert d.u_measured_v == pytest.approx(20.0, abs=0.5)
    finally:
        code, err = _stop(proc)
    assert code == 130 and "Traceback" not in err


def test_can_node_in_another_process_over_udp_multicast() -> None:
    port = 44000 + random.randrange(1000)
    overrides = ["--set", "driver.interface=udp_multicast", "--set", f"driver.bus_options.port={port}"]
    proc, info = _start("can", "--rig", str(CONFIGS / "rig-can.toml"), *overrides)
    try:
        assert info["interface"] == "udp_multicast" and info["channel"] == "239.74.163.2"
        from drivers.can_controller import CanDriver

        rig = load_rig(
            CONFIGS / "rig-can.toml",
            ["driver.interface=udp_multicast", f"driver.bus_options.port={port}", "driver.timeout_s=0.5"],
        )
        ctx = DriverContext(now=time.monotonic, base_dir=rig.base_dir)
        with CanDriver(rig.driver_settings, ctx) as d:
            for _ in range(300):
                d.read()
                d.write(50.0)
                time.sleep(0.001)
            m = d.read()
        assert m.x_um > 0.0
    finally:
        code, err = _stop(proc)
    assert code == 130 and "Traceback" not in err


def test_daq_self_check_runs_for_its_duration(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # spawned as the installed package, from wherever the caller is
    # the overrun fault off: a stall of this shared VM (4 ms, 20 periods) would fault the real-time loop,
    # which is the supervisor's business (its own tests), not this command's
    rig = str(CONFIGS / "rig-pci1716.toml")
    proc, info = _start("daq", "--rig", rig, "--duration", "0.5", "--set", "loop.max_consecutive_overruns=0")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    card = info["card"]
    assert isinstance(card, dict) and card["board"] == "pci1716" and card["ao"]["maxdata"] == 0xFFFF
    assert "daq self-check:" in err and "ticks" in err


def test_sigterm_stops_a_device_cleanly() -> None:
    import signal

    proc, _ = _start("daq", "--rig", str(CONFIGS / "rig-pci1716.toml"))
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "daq self-check:" in err and "Traceback" not in err


# ------------------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["gcs", "--rig", "configs/rig-gcs.toml", "--tcp", "localhost"], "--tcp"),
        (["gcs", "--rig", "configs/rig-gcs.toml", "--tcp", "127.0.0.1:99999"], "--tcp"),
        (["gcs", "--rig", "configs/rig-gcs.toml", "--tcp", "h:p"], "--tcp"),
        (["daq", "--rig", "configs/rig-pci1716.toml", "--pty"], "--pty"),
        (["can", "--rig", "configs/rig-can.toml", "--tcp", "127.0.0.1:5"], "--tcp"),
        (["can", "--rig", "configs/rig-gcs.toml"], "driver.kind"),
        (["daq", "--rig", "configs/rig-can.toml"], "driver.kind"),
        (["daq", "--rig", "configs/missing.toml"], "no such rig file"),
        (["gcs", "--rig", "configs/rig-gcs.toml", "--duration", "-1"], "--duration"),
        (["gcs", "--rig", "configs/rig-gcs.toml", "--tcp", "1:2", "--pty"], "not allowed"),
        (["warp", "--rig", "configs/rig-gcs.toml"], "invalid choice"),
        (["gcs"], "--rig"),
        (["can", "--rig", "configs/rig-can.toml", "--set", "driver.dbc=nope.dbc"], "driver.dbc"),
    ],
)
def test_bad_arguments_are_one_line_exit_2(args: list[str], needle: str) -> None:
    if "driver.dbc=nope.dbc" in args:
        # the bus opens before the DBC is read: use one every machine has
        args = [*args, "--set", "driver.interface=virtual"]
    r = run_cli("virtual-device", *args, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_help_says_what_daq_serves() -> None:
    r = run_cli("virtual-device", "--help")
    assert r.returncode == 0 and "self-check" in r.stdout and "in-process" in r.stdout


def test_rig_files_are_valid(tmp_path: Path) -> None:
    for name, override in (
        ("rig-pci1716.toml", "driver.backend=emulated"),
        ("rig-gcs.toml", "driver.url=socket://127.0.0.1:50001"),
        ("rig-can.toml", "driver.interface=udp_multicast"),
    ):
        r = run_cli("config", "check", str(CONFIGS / name), "--set", override, "--json")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["ok"] is True
