"""The virtual GCS controller's wave generator and data recorder (GCS 2.0: WAV, WSL, WGC, WTR, WGO, DRC,
DRT, RTR, DRL?, DRR?, HDR?, SPA?), on its own servo clock; PI's pipython reading its recorder over TCP;
the GCS driver's device-timed playback through them."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.base import DriverContext
from drivers.gcs import GcsDriver, GcsSettings
from drivers.protocols.gcs import gcs_array, parse_gcs_array, parse_param
from sim_backends.virtual.gcs import GcsController, GcsServer, ServoSettings
from sim_backends.virtual.gcs.server import _Stream
from tests.plant_double import FirstOrderPlant

H = 1e-4  # the virtual controller's servo cycle


class Device:
    """A controller on a hand-moved clock, and its stream parser."""

    def __init__(self, **servo: object) -> None:
        self.t = 0.0
        self.plant = FirstOrderPlant()
        self.c = GcsController(self.plant, now=lambda: self.t, servo=ServoSettings(**servo))  # type: ignore[arg-type]
        self.stream = _Stream(self.c)

    def ask(self, text: str | bytes) -> bytes:
        data = text if isinstance(text, bytes) else text.encode()
        return self.stream.feed(data if data.endswith(b"\n") or len(data) == 1 else data + b"\n")

    def err(self) -> int:
        return int(self.ask("ERR?"))

    def run(self, seconds: float) -> None:
        """Let ``seconds`` pass on the device's clock (and run its due cycles, as the ticker does)."""
        self.t += seconds
        self.c.tick_if_busy()


@pytest.fixture
def dev() -> Device:
    return Device()


def test_parameters_and_sizes_answer_as_spa_defines(dev: Device) -> None:
    assert parse_param(dev.ask("SPA? 1 0x0E000200").rstrip(b"\n"), b"1", 0x0E000200) == pytest.approx(H)
    assert parse_param(dev.ask("SPA? 1 0x13000004").rstrip(b"\n"), b"1", 0x13000004) == 65536
    assert dev.ask("SPA? 1 0x16000200") == b"1 0x16000200=98304\n"  # three tables of 32768
    assert dev.ask("SPA? 1 0x16000300") == b"1 0x16000300=3\n"
    assert dev.ask("TNR?") == b"3\n" and dev.ask("RTR?") == b"1\n" and dev.ask("TWG?") == b"1\n"
    assert dev.ask("SPA? 1 0x16000201") == b"" and dev.err() == 54  # unknown parameter: no answer
    dev.ask("SPA 1 0x0E000200 0.001")
    assert dev.err() == 64  # read-only
    dev.ask("SPA 1 0x16000000 3")
    assert dev.ask("RTR?") == b"3\n" and dev.err() == 0
    hpa = dev.ask("HPA?").decode()
    assert all(len(ln.split()) >= 4 for ln in hpa.splitlines() if "=" in ln)  # pipython's paramconv reads [3]


def test_point_table_plays_on_the_servo_clock_and_is_recorded(dev: Device) -> None:
    points = [10.0, 20.0, 30.0, 40.0]
    dev.ask("WAV 1 X PNT 1 2 10 20")
    dev.ask("WAV 1 & PNT 3 2 30 40")
    assert dev.ask("WAV? 1 1") == b"1 1=4\n" and dev.err() == 0
    dev.ask("WSL 1 1")
    dev.ask("WGC 1 2")
    dev.ask("WTR 1 3 0")  # each point for 3 servo cycles
    dev.ask("DRC 1 1 14 2 1 2")
    dev.ask("RTR 1")
    assert dev.ask("DRC? 1 2") == b"1=1 14 \n2=1 2\n" and dev.ask("WTR?") == b"1=3 0\n"
    dev.ask("WGO 1 1")
    assert dev.err() == 0 and dev.ask(b"\x09") == b"1\n" and dev.ask("WGO? 1") == b"1=1\n"
    dev.ask("SVA 1 5")
    assert dev.err() == 73  # not while the wave generator runs
    dev.run(40 * H)
    assert dev.ask(b"\x09") == b"0\n" and dev.ask("WGN? 1") == b"1=2\n"
    assert dev.ask("SVA? 1") == b"1=40.000000\n"  # the output stays at the last point
    n = int(dev.ask("DRL? 1").split(b"=")[1])
    assert n >= 24
    header, rows = parse_gcs_array(dev.ask(f"DRR? 1 {n} 1 2"))
    assert header["DIM"] == "2" and header["NDATA"] == str(n) and float(header["SAMPLE_TIME"]) == H
    assert header["NAME0"] == "Open-Loop Control of Axis 1" and header["NAME1"] == "Real Position of Axis 1"
    u = np.array(rows)[:, 0]
    expected = np.repeat(points * 2, 3)
    np.testing.assert_allclose(u[:24], expected)  # two cycles, 3 servo cycles a point
    assert np.all(u[24:] == 40.0)
    x = np.array(rows)[:, 1]
    # the sample of a cycle is taken before its output acts: x lags u by one servo cycle
    a = math.exp(-H / dev.plant.tau_s)
    np.testing.assert_allclose(x[1:24], a * x[:23] + (1 - a) * 0.15 * u[:23], atol=1e-5)


def test_linear_interpolation_between_points(dev: Device) -> None:
    dev.ask("WAV 2 X PNT 1 3 0 10 40")
    dev.ask("WSL 1 2")
    dev.ask("WTR 0 4 1")
    dev.ask("DRC 1 1 14")
    dev.ask("WGO 1 1")
    dev.run(20 * H)
    _, rows = parse_gcs_array(dev.ask("DRR? 1 12 1"))
    np.testing.assert_allclose([r[0] for r in rows], [0, 2.5, 5, 7.5, 10, 17.5, 25, 32.5, 40, 40, 40, 40])


def test_sin_p_and_lin_shapes(dev: Device) -> None:
    dev.ask("WAV 1 X SIN_P 100 20 10 100 0 50")
    dev.ask("WAV 2 X LIN 50 -40 50 40 5 10")
    assert dev.err() == 0
    assert dev.ask("WAV?") == b"1 1=100 \n2 1=50\n"
    for table, (lo, hi) in ((1, (10.0, 30.0)), (2, (10.0, 50.0))):
        dev.ask(f"WSL 1 {table}")
        dev.ask("DRC 1 1 14")
        dev.ask("WGO 1 1")
        dev.run(120 * H)
        n = int(dev.ask("DRL? 1").split(b"=")[1])
        _, rows = parse_gcs_array(dev.ask(f"DRR? 1 {n} 1"))
        u = np.array([r[0] for r in rows])
        assert u.min() == pytest.approx(lo, abs=0.05) and u.max() == pytest.approx(hi, abs=0.05)
        if table == 1:
            assert u[0] == pytest.approx(10.0) and u[50] == pytest.approx(30.0)
            np.testing.assert_allclose(u[1:50], u[99:50:-1], atol=1e-9)  # symmetric about the centre
        else:
            assert np.all(u[:6] == 50.0) and np.all(np.diff(u[:50]) <= 1e-12) and u[49] == pytest.approx(10.0)


@pytest.mark.parametrize(
    ("commands", "code"),
    [
        (["WGO 1 1"], 75),  # no wave table selected
        (["WSL 1 1", "WGO 1 1"], 401),  # an empty wave table
        (["WAV 3 X PNT 1 1 5"], 401),
        (["WAV 1 X RAMP 10 1 1"], 402),
        (["WAV 1 X PNT 1 3 5 6"], 404),  # three points announced, two given
        (["WAV 1 & PNT 5 1 5"], 405),  # & must continue where the table ends
        (["WAV 1 X SIN_P 10 1 1 20 0 5"], 405),  # wave longer than its segment
        (["WAV 1 X PNT 1 1 5", "WSL 1 1", "WGO 1 2"], 406),
        (["WSL 2 1"], 400),
        (["DRC 4 1 2"], 57),
        (["DRC 1 2 2"], 58),
        (["DRC 1 1 99"], 17),
        (["DRT 1 9 0"], 17),
        (["DRR? 1 10 1"], 77),  # nothing recorded yet
        (["RTR 0"], 17),
    ],
)
def test_wave_and_recorder_errors(dev: Device, commands: list[str], code: int) -> None:
    for cmd in commands:
        dev.ask(cmd)
    assert dev.err() == code


def test_trigger_by_position_changing_command(dev: Device) -> None:
    dev.ask("DRC 1 1 14 2 1 7")
    dev.ask("DRT 0 1 0")
    assert dev.ask("DRT? 1 2") == b"1=1 0 \n2=1 0\n"
    dev.ask("SVA 1 60")
    dev.run(10 * H)
    n = int(dev.ask("DRL? 2").split(b"=")[1])
    _, rows = parse_gcs_array(dev.ask(f"DRR? 1 {n}"))
    assert len(rows) == n and rows[0] == [60.0, 0.0] and rows[-1][1] == pytest.approx(60.0)
    assert dev.err() == 0


def test_recorder_fills_its_table_and_stops() -> None:
    d = Device(record_max_points=30)  # three tables of 10
    d.ask("DRC 1 1 2 2 1 14")
    d.ask("WAV 1 X PNT 1 1 50")
    d.ask("WSL 1 1")
    d.ask("WGC 1 0")  # endless
    d.ask("RTR 2")
    d.ask("WGO 1 1")
    d.run(100 * H)
    assert d.ask("DRL?") == b"1=10 \n2=10 \n3=0\n" and d.ask(b"\x09") == b"1\n"
    header, _ = parse_gcs_array(d.ask("DRR?"))
    assert header["NDATA"] == "10" and float(header["SAMPLE_TIME"]) == pytest.approx(2 * H)
    d.ask("WGO 1 0")
    assert d.ask(b"\x09") == b"0\n" and d.ask("SVA? 1") == b"1=50.000000\n"


def test_hdr_lists_options_as_pipython_reads_them(dev: Device) -> None:
    text = dev.ask("HDR?").decode()
    sections: dict[str, list[str]] = {}
    current = ""
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("#"):
            current = line
            sections[current] = []
        elif current:
            sections[current].append(line)
    assert [int(ln.split("=")[0]) for ln in sections["#RecordOptions"]] == [0, 1, 2, 3, 7, 14, 81]
    assert [int(ln.split("=")[0]) for ln in sections["#TriggerOptions"]] == [0, 1, 2]
    assert any("32768 datapoints per table" in ln for ln in sections["#Additional information"])


def test_gcs_array_round_trip() -> None:
    reply = gcs_array([("DIM", "2"), ("NDATA", "2")], [[1.0, -2.5], [3.25, 4.0]], 2)
    lines = reply.split(b"\n")
    assert all(ln.endswith(b" ") for ln in lines[:-2]) and not lines[-2].endswith(b" ")
    header, rows = parse_gcs_array(reply.rstrip(b"\n"))
    assert header == {"DIM": "2", "NDATA": "2"} and rows == [[1.0, -2.5], [3.25, 4.0]]


# ------------------------------------------------------------------------------- over TCP
@pytest.fixture
def server() -> Iterator[GcsServer]:
    srv = GcsServer(GcsController(FirstOrderPlant()))
    srv.listen_tcp("127.0.0.1", 0)
    srv.start()
    yield srv
    srv.stop()


def test_waveform_advances_on_the_device_clock_without_requests(server: GcsServer) -> None:
    import socket

    assert server.address is not None
    c = server.controller
    with socket.create_connection(server.address, timeout=5) as s:
        s.sendall(b"WAV 1 X PNT 1 2 10 20\nWSL 1 1\nWGC 1 1\nWTR 1 500 0\nDRC 1 1 14\nRTR 10\nWGO 1 1\n")
        time.sleep(0.6)  # 0.1 s of waveform; no request meanwhile: the device's ticker ran it
        with c._lock:
            count, running = c.recorder.count, c.generator.running
            u = c.recorder.data[0, :count].copy()
    assert c.requests == 7 and not running and count >= 100  # recording goes on to the end of its table
    np.testing.assert_array_equal(u[:100], np.repeat([10.0, 20.0], 50))
    assert np.all(u[100:] == 20.0)


def test_pipython_reads_the_data_recorder_over_tcp(server: GcsServer) -> None:
    pipython = pytest.importorskip("pipython")
    from pipython import datarectools, pitools
    from pipython.pidevice.interfaces.pisocket import PISocket

    assert server.address is not None
    gateway = PISocket(*server.address)
    with pipython.GCSDevice(gateway=gateway) as dev:
        dev.messages.timeout = 300  # ms: pipython probes SPA? 0x16000201 first, which E-709s do not have
        # a context: pipython registers the recorder's callback on every gateway until cleaned up
        with datarectools.Datarecorder(dev) as drec:
            assert drec.servotime == pytest.approx(H) and drec.maxnumvalues == 32768
            dev.messages.timeout = 10000
            drec.numvalues = 500
            drec.samplerate = 2
            drec.options = (
                datarectools.RecordOptions.OPENLOOP_INPUT_14,
                datarectools.RecordOptions.ACTUAL_POSITION_2,
            )
            drec.sources = dev.axes[0]
            drec.trigsources = datarectools.TriggerSources.DEFAULT_0
            drec.arm()
            dev.WAV_SIN_P(table=1, firstpoint=0, numpoints=200, append="X", center=100, amplitude=80,
                          offset=10, seglength=200)  # fmt: skip
            dev.WSL(1, 1)
            dev.WGC(1, 3)
            dev.WGO(1, 1)
            header, data = drec.getdata(timeout=10)
            pitools.waitonwavegen(dev, timeout=10)
            assert dev.qWGN(1)[1] == 3
    gateway.close = lambda: None  # closed by GCSDevice already
    assert header["NDATA"] == 500 and header["DIM"] == 2 and header["SAMPLE_TIME"] == pytest.approx(2 * H)
    u, x = np.array(data[0]), np.array(data[1])
    assert u.shape == x.shape == (500,)
    assert u.min() == pytest.approx(10.0, abs=0.05) and u.max() == pytest.approx(90.0, abs=0.05)
    np.testing.assert_allclose(u[:100], u[100:200])  # the sine repeats every 200 cycles = 100 samples
    assert np.corrcoef(u[:-10], x[10:])[0, 1] > 0.95  # the stage follows the drive


def test_driver_device_timed_playback(server: GcsServer) -> None:
    assert server.address is not None
    s = GcsSettings.model_validate(
        {"url": f"socket://{server.address[0]}:{server.address[1]}", "timeout_s": 0.5, "poll_s": 0.01}
    )
    with GcsDriver(s, DriverContext(now=time.monotonic)) as d:
        grid = d.plan_timed(8.0)  # 80000 servo cycles: 2 per point fit 65536 points, 3 per sample 32768
        assert grid.info["wave_table_rate"] == 2 and grid.interpolation == "linear"
        assert grid.record_period_s == pytest.approx(3 * H) and grid.n_records == 26667
        short = d.plan_timed(0.2, rate_hz=1000.0)
        assert short.info["wave_table_rate"] == 1 and short.record_period_s == pytest.approx(1e-3)
        t = short.point_times()
        u = 40.0 + 30.0 * np.sin(2 * np.pi * 10 * t)
        seen: list[float] = []
        rec = d.play_timed(u, short, watch=lambda ts, x, f: seen.append(f) or None)
        m = d.read()  # the tick's exchange works again afterwards
    assert rec.complete and rec.t_s.shape == (short.n_records,) == (200,)
    np.testing.assert_allclose(rec.u_v, np.round(u[::10], 4), atol=1e-9)
    np.testing.assert_allclose(rec.t_s, np.arange(200) * 1e-3)
    assert np.corrcoef(rec.u_v[:-2], rec.x_um[2:])[0, 1] > 0.99
    assert seen and math.isfinite(m.x_um)


def test_driver_watch_stops_the_generator(server: GcsServer) -> None:
    assert server.address is not None
    s = GcsSettings.model_validate(
        {"url": f"socket://{server.address[0]}:{server.address[1]}", "timeout_s": 0.5, "poll_s": 0.01}
    )
    with GcsDriver(s, DriverContext(now=time.monotonic)) as d:
        grid = d.plan_timed(5.0, rate_hz=1000.0)
        rec = d.play_timed(
            np.full(grid.n_points, 20.0), grid, watch=lambda ts, x, f: "enough" if ts > 0.2 else None
        )
        assert server.controller.generator.running is False
    assert not rec.complete and rec.stopped_by == "enough" and 0 < rec.t_s.shape[0] < grid.n_records


def test_safe_state_stops_a_table_the_driver_left_playing(server: GcsServer) -> None:
    assert server.address is not None
    s = GcsSettings.model_validate(
        {"url": f"socket://{server.address[0]}:{server.address[1]}", "timeout_s": 0.5, "poll_s": 0.01}
    )

    def boom(t_s: float, x: float, f: float) -> str | None:
        raise RuntimeError("the host failed mid-play")

    with GcsDriver(s, DriverContext(now=time.monotonic)) as d:
        grid = d.plan_timed(5.0, rate_hz=1000.0)
        with pytest.raises(RuntimeError):
            d.play_timed(np.full(grid.n_points, 30.0), grid, watch=boom)
        assert server.controller.generator.running
        d.safe_state(10.0)  # SVA alone would be refused (error 73) while the table plays
        d.read()
        d.write(10.0)
        d.read()  # no device error piggybacked: the SVA was accepted
    assert not server.controller.generator.running and server.controller.sva_v == 10.0
