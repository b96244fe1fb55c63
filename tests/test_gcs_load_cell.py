"""A load cell on the GCS controller's analog input: ``TAV?`` in the virtual controller, f_n in the driver's
tick (host-timed) and in its data-recorder playback (device-timed), and the errors on the way."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pydantic import ValidationError

from drivers.base import STATUS_OK, DeviceReplyError, DriverContext
from drivers.gcs import GcsDriver, GcsSettings
from sim_backends.virtual.gcs import GcsController, GcsServer, LoadCellInput
from sim_backends.virtual.gcs.server import _Stream
from tests.plant_double import FirstOrderPlant

K_LOAD = 0.5  # N/µm: the plant double's load F = K_LOAD·x
CELL = LoadCellInput(channel="2", f_n_per_v=200.0, f_offset_n=10.0)


class _Garbler(GcsController):
    """Garbles its next answer to TAV? when asked to."""

    garble = False

    def handle(self, line: bytes) -> bytes:
        reply = super().handle(line)
        if line.startswith(b"TAV?") and self.garble:
            self.garble = False
            return b"2=1.2.3\n"
        return reply


@pytest.fixture
def server() -> Iterator[GcsServer]:
    srv = GcsServer(_Garbler(FirstOrderPlant(k_load_n_per_um=K_LOAD), load_cell=CELL))
    srv.listen_tcp("127.0.0.1", 0)
    srv.start()
    yield srv
    srv.stop()


def _driver(srv: GcsServer, **settings: object) -> GcsDriver:
    assert srv.address is not None
    url = f"socket://{srv.address[0]}:{srv.address[1]}"
    s = GcsSettings.model_validate(
        {"url": url, "timeout_s": 0.5, "poll_s": 0.01, "ai_f_channel": 2, "f_n_per_v": 200.0}
        | {"f_offset_n": 10.0, **settings}
    )
    return GcsDriver(s, DriverContext(now=time.monotonic))


def test_tav_reads_the_load_cell_where_it_is_wired() -> None:
    t = [0.0]
    plant = FirstOrderPlant(k_load_n_per_um=K_LOAD)
    stream = _Stream(GcsController(plant, now=lambda: t[0], load_cell=CELL))
    stream.feed(b"SVA 1 100\n")
    t[0] += 0.05  # 50 time constants: x = 15 µm, F = 7.5 N
    stream.feed(b"POS?\n")  # runs the due cycles
    v = float(stream.feed(b"TAV? 2\n").split(b"=")[1])
    assert v == pytest.approx((K_LOAD * 15.0 - 10.0) / 200.0, abs=1e-6)  # V = (F − offset) / scale
    assert stream.feed(b"TAV?\n") == stream.feed(b"TAV? 2\n")  # no id: every input (one)
    assert stream.feed(b"TAV? 5\n") == b"" and stream.feed(b"ERR?\n") == b"15\n"  # no such input
    bare = _Stream(GcsController(FirstOrderPlant(k_load_n_per_um=K_LOAD), now=lambda: t[0]))
    assert bare.feed(b"TAV? 2\n") == b"2=0.000000\n"  # nothing wired: the open input reads 0 V


def test_the_tick_reads_f_n_through_tav(server: GcsServer) -> None:
    with _driver(server) as d:
        d.write(100.0)
        time.sleep(0.05)
        m = d.read()
        assert m.status == STATUS_OK and m.f_n == pytest.approx(K_LOAD * m.x_um, abs=1e-3)
        assert m.x_um == pytest.approx(15.0, abs=1e-2)


def test_a_garbled_tav_reply_is_a_typed_error_and_the_stream_stays_aligned(server: GcsServer) -> None:
    controller = server.controller
    assert isinstance(controller, _Garbler)
    with _driver(server) as d:
        d.write(60.0)
        time.sleep(0.05)
        controller.garble = True
        with pytest.raises(DeviceReplyError, match="number after '2='"):
            d.read()
        m = d.read()  # this tick's answers, not stale ones
        assert m.x_um == pytest.approx(9.0, abs=1e-2) and m.f_n == pytest.approx(K_LOAD * 9.0, abs=1e-2)


def test_device_timed_playback_records_the_load_cell(server: GcsServer) -> None:
    with _driver(server) as d:
        grid = d.plan_timed(0.2, rate_hz=1000.0)
        assert grid.info["load_cell"] == "analog input 2, record table 3"
        t = grid.point_times()
        rec = d.play_timed(40.0 + 30.0 * np.sin(2 * np.pi * 10 * t), grid)
    assert rec.complete and rec.f_n.shape == rec.x_um.shape == (200,)
    # sampled in the same servo cycle as x: F = K_LOAD·x to the 1 µV (0.2 mN) of the recorded voltage
    np.testing.assert_allclose(rec.f_n, K_LOAD * rec.x_um, atol=1e-3)
    assert np.ptp(rec.f_n) > 5.0


def test_without_a_third_table_the_load_is_not_recorded_and_says_so() -> None:
    from sim_backends.virtual.gcs import ServoSettings

    srv = GcsServer(
        GcsController(
            FirstOrderPlant(k_load_n_per_um=K_LOAD),
            servo=ServoSettings(record_tables=2, record_max_points=65536),
            load_cell=CELL,
        )
    )
    srv.listen_tcp("127.0.0.1", 0)
    srv.start()
    try:
        with _driver(srv) as d:
            grid = d.plan_timed(0.1, rate_hz=1000.0)
            assert grid.info["load_cell"].startswith("not recorded")
            rec = d.play_timed(np.full(grid.n_points, 30.0), grid)
            m = d.read()  # the tick still reads it
    finally:
        srv.stop()
    assert rec.complete and np.isnan(rec.f_n).all() and math.isfinite(m.f_n)


def test_a_zero_load_cell_scale_is_refused_naming_the_field() -> None:
    with pytest.raises(ValidationError, match="f_n_per_v"):
        GcsSettings.model_validate({"ai_f_channel": 2, "f_n_per_v": 0.0})
