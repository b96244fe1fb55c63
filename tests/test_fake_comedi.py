"""The fake libcomedi (``tests/fake_comedi``) is faithful where the tests rely on it: the C API
``drivers.comedi`` binds, comedi's code ↔ volts conversion to the bit, the PCI-1716 the card emulator
describes, the AO 0 → AI 0 loopback, fault injection, and calls by C address from numba-compiled code; and
the DAQ driver's real ``comedi`` back-end runs end to end on it."""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import math
import os
import random
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numba
import numpy as np
import pytest

import drivers.comedi
from drivers.base import STATUS_NO_LOAD, STATUS_OK, STATUS_SATURATED, DriverContext, TransportError
from drivers.comedi import Libcomedi, library_from_phys, library_to_phys, load_library
from drivers.pci1716 import Pci1716Driver, Pci1716Settings
from drivers.protocols.comedi import (
    AREF_DIFF,
    AREF_GROUND,
    COMEDI_OOR_NAN,
    COMEDI_SUBD_AI,
    COMEDI_SUBD_AO,
    COMEDI_SUBD_DI,
    COMEDI_SUBD_DO,
    UNIT_MA,
    UNIT_VOLT,
    ComediRange,
    from_phys,
    to_phys,
)
from sim_backends.virtual.daq import PCI1716_AI_RANGES, PCI1716_AO_RANGES, EmulatedPci1716
from tests.conftest import ROOT
from tests.fake_comedi_lib import subprocess_env
from tests.plant_double import FirstOrderPlant

MAXDATA = 0xFFFF
ENV = ("FAKE_COMEDI_AI1_V", "FAKE_COMEDI_FAIL_READ_AFTER", "FAKE_COMEDI_FAIL_WRITE_AFTER")
RANGES = [*PCI1716_AI_RANGES, *PCI1716_AO_RANGES, ComediRange(-0.005, 0.005), ComediRange(4.0, 20.0, 1)]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """No fault or input voltage from the caller's environment: each test sets what it wants."""
    for name in ENV:
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def lib(fake_comedi: Path) -> ctypes.CDLL:
    """The fake, loaded as the driver loads libcomedi, with its test-only calls declared."""
    lib = load_library(str(fake_comedi))
    lib.fake_comedi_reads.argtypes = lib.fake_comedi_writes.argtypes = []
    lib.fake_comedi_reads.restype = lib.fake_comedi_writes.restype = ctypes.c_ulong
    lib.fake_comedi_last_code.argtypes = [ctypes.c_uint]
    lib.fake_comedi_last_code.restype = ctypes.c_uint
    return lib


@pytest.fixture
def card(lib: ctypes.CDLL) -> Iterator[Libcomedi]:
    """The fake card opened through the driver's ctypes back-end."""
    be = Libcomedi(lib)
    assert be.open("/dev/comedi0")
    yield be
    be.close()


def _driver(monkeypatch: pytest.MonkeyPatch, fake_comedi: Path, **settings: object) -> Pci1716Driver:
    """A DAQ driver on the real ``comedi`` back-end, which loads the fake as libcomedi; the load cell on AI 1
    (the fake's fixed input) unless ``settings`` say otherwise."""
    monkeypatch.setattr(drivers.comedi, "LIBRARY_NAME", str(fake_comedi))
    s = Pci1716Settings.model_validate(
        {"backend": "comedi", "device": "/dev/comedi0", "ai_f_channel": 1, **settings}
    )
    return Pci1716Driver(s, DriverContext(now=lambda: 0.0))


# ------------------------------------------------------------------------------- the library
def test_load_library_binds_every_declared_function(fake_comedi: Path) -> None:
    lib = load_library(str(fake_comedi))  # raises TransportError naming any function it lacks
    assert lib._name == str(fake_comedi)  # the fake itself, not a libcomedi found on the system
    for name in ("fake_comedi_reads", "fake_comedi_writes", "fake_comedi_last_code"):
        assert getattr(lib, name)


@pytest.mark.parametrize("maxdata", [0xFFF, MAXDATA])
@pytest.mark.parametrize("oor_nan", [False, True])
def test_to_phys_is_the_drivers_bit_for_bit(lib: ctypes.CDLL, maxdata: int, oor_nan: bool) -> None:
    for rng in RANGES:
        for code in [*range(0, maxdata + 1, 97), 1, maxdata - 1, maxdata]:
            ours = to_phys(code, rng, maxdata, oor_nan=oor_nan)
            theirs = library_to_phys(lib, code, rng, maxdata, oor_nan)
            assert (math.isnan(ours) and math.isnan(theirs)) or ours == theirs, (rng, code)
    assert math.isnan(library_to_phys(lib, 5, RANGES[0], 0, oor_nan))  # maxdata 0: nan, as ours
    assert math.isnan(to_phys(5, RANGES[0], 0, oor_nan=oor_nan))


@pytest.mark.parametrize("maxdata", [0xFFF, MAXDATA])
def test_from_phys_is_the_drivers_bit_for_bit(lib: ctypes.CDLL, maxdata: int) -> None:
    rnd = random.Random(1716)
    for rng in RANGES:
        span = rng.max - rng.min
        values = [rnd.uniform(rng.min - 0.2 * span, rng.max + 0.2 * span) for _ in range(3000)]
        # the half-LSB points, where rounding decides, the ends, and what is not a number
        values += [rng.min + (k + 0.5) * span / maxdata for k in range(0, maxdata, 331)]
        values += [rng.min, rng.max, math.inf, -math.inf, 1e300, -1e300, math.nan]
        for v in values:
            assert from_phys(v, rng, maxdata) == library_from_phys(lib, v, rng, maxdata), (rng, v)
    assert library_from_phys(lib, 1.0, RANGES[0], 0) == from_phys(1.0, RANGES[0], 0) == 0


def test_default_out_of_range_behaviour_is_nan_and_set_returns_the_previous(lib: ctypes.CDLL) -> None:
    previous = lib.comedi_set_global_oor_behavior(0)
    assert previous == COMEDI_OOR_NAN  # libcomedi's default
    assert lib.comedi_set_global_oor_behavior(previous) == 0


def test_conversions_are_the_installed_libcomedis(lib: ctypes.CDLL) -> None:
    """Where the real library is installed too: the fake converts as it does, to the bit (nan input aside:
    comedilib leaves converting nan to a code undefined)."""
    found = ctypes.util.find_library("comedi")
    if found is None:
        pytest.skip("no real libcomedi installed to compare with")
    real = load_library(found)
    assert real._name != lib._name
    rnd = random.Random(1710)
    for rng in RANGES:
        for oor_nan in (False, True):
            for code in [*range(0, MAXDATA + 1, 89), 1, MAXDATA - 1, MAXDATA]:
                a = library_to_phys(lib, code, rng, MAXDATA, oor_nan)
                b = library_to_phys(real, code, rng, MAXDATA, oor_nan)
                assert (math.isnan(a) and math.isnan(b)) or a == b, (rng, code, oor_nan)
        span = rng.max - rng.min
        values = [rnd.uniform(rng.min - 0.2 * span, rng.max + 0.2 * span) for _ in range(2000)]
        values += [rng.min + (k + 0.5) * span / MAXDATA for k in range(0, MAXDATA, 211)]
        values += [rng.min, rng.max, math.inf, -math.inf]
        for v in values:
            assert library_from_phys(lib, v, rng, MAXDATA) == library_from_phys(real, v, rng, MAXDATA), (
                rng,
                v,
            )
    previous = real.comedi_set_global_oor_behavior(COMEDI_OOR_NAN)
    real.comedi_set_global_oor_behavior(previous)
    assert previous == lib.comedi_set_global_oor_behavior(COMEDI_OOR_NAN) == COMEDI_OOR_NAN


# ------------------------------------------------------------------------------- the card
def test_card_answers_every_query_as_the_emulator_does(card: Libcomedi) -> None:
    emu = EmulatedPci1716(FirstOrderPlant(), lambda: 0.0)
    assert emu.open("/dev/comedi0")
    assert card.get_board_name() == emu.get_board_name() == "pci1716"
    assert card.get_driver_name() == emu.get_driver_name() == "adv_pci1710"
    for t in (COMEDI_SUBD_AI, COMEDI_SUBD_AO, COMEDI_SUBD_DI, COMEDI_SUBD_DO, 99):
        for start in range(5):
            assert card.find_subdevice_by_type(t, start) == emu.find_subdevice_by_type(t, start), (t, start)
    assert [card.find_subdevice_by_type(t, 0) for t in (1, 2, 3, 4)] == [0, 1, 2, 3]
    spans = [(-10.0, 10.0), (-2.0, 2.0), (0.0, 3.0), (0.0, 10.0), (-0.5, 0.5), (0.1, 1.0), (-20.0, 0.0)]
    spans += [
        (0.0, 0.0),
        (-5.0, 5.0),
        (1.0, 1.25),
        (0.0, 5.0),
        (-0.625, 0.625),
        (math.nan, 1.0),
        (0.0, math.nan),
    ]
    for subd in range(5):
        assert card.get_n_channels(subd) == emu.get_n_channels(subd), subd
        for chan in (0, 1, 2, 15, 16):
            assert card.get_maxdata(subd, chan) == emu.get_maxdata(subd, chan), (subd, chan)
            n = card.get_n_ranges(subd, chan)
            assert n == emu.get_n_ranges(subd, chan), (subd, chan)
            for i in range(max(n, 0) + 1):  # one past the end: NULL / None
                assert card.get_range(subd, chan, i) == emu.get_range(subd, chan, i), (subd, chan, i)
            for unit in (UNIT_VOLT, UNIT_MA):
                for lo, hi in spans:
                    got = card.find_range(subd, chan, unit, lo, hi)
                    assert got == emu.find_range(subd, chan, unit, lo, hi), (subd, chan, unit, lo, hi)
    assert [card.get_range(0, 0, i) for i in range(9)] == list(PCI1716_AI_RANGES)
    assert [card.get_range(1, 0, i) for i in range(4)] == list(PCI1716_AO_RANGES)
    assert card.get_n_channels(0) == 16 and card.get_n_channels(1) == 2 and card.get_maxdata(0, 0) == MAXDATA
    assert card.find_range(0, 0, UNIT_VOLT, -2.0, 2.0) == 2  # ±2.5 V, the narrowest that holds ±2 V
    assert card.get_maxdata(0, 16) == 0 and card.errno() == errno.EINVAL


def test_open_takes_only_comedi_device_files(lib: ctypes.CDLL) -> None:
    be = Libcomedi(lib)
    assert not be.open("/tmp/comedi0")
    assert be.errno() == errno.ENOENT and be.strerror(be.errno()) == "No such file or directory"
    assert be.open("/dev/comedi3") and be.get_board_name() == "pci1716"
    assert be.close() == 0
    assert lib.comedi_close(None) == -1 and be.errno() == errno.EBADF


def test_loopback_ao0_to_ai0_and_fixed_ai1(monkeypatch: pytest.MonkeyPatch, lib: ctypes.CDLL) -> None:
    monkeypatch.setenv("FAKE_COMEDI_AI1_V", "-1.2")
    be = Libcomedi(lib)
    assert be.open("/dev/comedi0")
    try:
        ai_pm10, ai_pm125, ai_0_5 = (PCI1716_AI_RANGES[i] for i in (0, 3, 6))
        # before any write, AO 0 is at 0 V
        assert be.data_read(0, 0, 0, AREF_GROUND) == from_phys(0.0, ai_pm10, MAXDATA) == 32768
        assert be.data_read(0, 1, 3, AREF_GROUND) == from_phys(-1.2, ai_pm125, MAXDATA)
        assert be.data_read(0, 5, 0, AREF_GROUND) == from_phys(0.0, ai_pm10, MAXDATA)
        for ao_index, code in [(1, 0), (1, 12345), (3, 65535), (2, 40000), (3, 0), (0, 33333)]:
            assert be.data_write(1, 0, ao_index, AREF_GROUND, code) == 1
            assert lib.fake_comedi_last_code(0) == code and be.data_read(1, 0, 0, AREF_GROUND) == code
            volts = to_phys(code, PCI1716_AO_RANGES[ao_index], MAXDATA)  # a number, also at the ends
            for ai_index, rng in enumerate(PCI1716_AI_RANGES):
                # rounded to the nearest code and saturated at the ends, read on any AI range
                assert be.data_read(0, 0, ai_index, AREF_GROUND) == from_phys(volts, rng, MAXDATA)
        assert be.data_read(0, 0, 6, AREF_GROUND) == from_phys(33333 / MAXDATA * 5.0, ai_0_5, MAXDATA)
        assert be.data_write(1, 1, 1, AREF_GROUND, 7) == 1  # AO 1 is not wired to anything
        assert lib.fake_comedi_last_code(1) == 7 and lib.fake_comedi_last_code(0) == 33333
        ao0_v = to_phys(33333, PCI1716_AO_RANGES[0], MAXDATA)
        assert be.data_read(0, 0, 0, AREF_GROUND) == from_phys(ao0_v, ai_pm10, MAXDATA)
        # what comedi refuses: -1 and EINVAL
        for call in (
            lambda: be.data_write(1, 0, 1, AREF_GROUND, MAXDATA + 1),
            lambda: be.data_write(0, 0, 0, AREF_GROUND, 0),
            lambda: be.data_read(0, 1, 0, AREF_DIFF),
            lambda: be.data_read(0, 16, 0, AREF_GROUND),
            lambda: be.data_read(0, 0, 9, AREF_GROUND),
            lambda: be.data_read(2, 0, 0, AREF_GROUND),
        ):
            assert call() == -1 and be.errno() == errno.EINVAL
        assert lib.fake_comedi_reads() == 3 + 6 * (1 + 9) + 2 + 4  # every call counts, refused ones too
        assert lib.fake_comedi_writes() == 6 + 1 + 2
    finally:
        be.close()
    # a new open is a new card: counters, DAC and inputs as the environment says now
    monkeypatch.delenv("FAKE_COMEDI_AI1_V")
    assert be.open("/dev/comedi0")
    try:
        assert lib.fake_comedi_reads() == lib.fake_comedi_writes() == lib.fake_comedi_last_code(0) == 0
        assert be.data_read(0, 1, 0, AREF_GROUND) == from_phys(0.5, PCI1716_AI_RANGES[0], MAXDATA)
    finally:
        be.close()


# ------------------------------------------------------------------------------- the driver on it
def test_driver_runs_end_to_end_on_the_real_backend(
    monkeypatch: pytest.MonkeyPatch, fake_comedi: Path
) -> None:
    gain, x_per_v, x_off, f_per_v, f_off = 12.0, 9.0, 1.0, 50.0, -2.0
    d = _driver(
        monkeypatch,
        fake_comedi,
        amp_gain_v_per_v=gain,
        x_um_per_v=x_per_v,
        x_offset_um=x_off,
        f_n_per_v=f_per_v,
        f_offset_n=f_off,
    )
    ai_lsb_v = 20.0 / MAXDATA
    with d:
        be = d.backend
        assert isinstance(be, Libcomedi)  # the ctypes back-end, on the fake
        lib = be.lib
        lib.fake_comedi_last_code.restype = ctypes.c_uint
        card = d.describe()
        assert card["board"] == "pci1716" and "pci1716" in d.identity()
        assert card["ao"] == {"subdevice": 1, "channel": 0, "range_v": [0.0, 10.0], "maxdata": MAXDATA}
        assert card["ai_x"] == {"subdevice": 0, "channel": 0, "range_v": [-10.0, 10.0], "maxdata": MAXDATA}
        assert card["ai_f"] == {"subdevice": 0, "channel": 1, "range_v": [-10.0, 10.0], "maxdata": MAXDATA}
        assert (d.limits.u_min_v, d.limits.u_max_v) == (0.0, 120.0)
        assert lib.fake_comedi_last_code(0) == 0  # open wrote the known output, 0 V
        ao_rng, ai_rng = PCI1716_AO_RANGES[1], PCI1716_AI_RANGES[0]
        for u in (0.5, 12.3, 55.5, 99.9, 119.0, 3.0):
            d.write(u)
            m = d.read()
            # physically: the sensor sees the card's output through the loopback, to one AI code
            assert m.x_um == pytest.approx(x_per_v * u / gain + x_off, abs=x_per_v * ai_lsb_v), u
            assert m.f_n == pytest.approx(f_per_v * 0.5 + f_off, abs=f_per_v * ai_lsb_v)
            assert m.status == STATUS_OK
            # and exactly: the code the driver wrote, back through AO → AI, scaled as the driver scales
            code = lib.fake_comedi_last_code(0)
            assert code == from_phys(u / gain, ao_rng, MAXDATA)
            assert d.u_written_v == to_phys(code, ao_rng, MAXDATA) * gain
            ai = from_phys(to_phys(code, ao_rng, MAXDATA), ai_rng, MAXDATA)
            assert m.x_um == x_per_v * to_phys(ai, ai_rng, MAXDATA) + x_off
        assert lib.fake_comedi_writes() == 1 + 6 and lib.fake_comedi_reads() == 2 * 6


def test_driver_chooses_narrowest_ranges_and_flags_saturation(
    monkeypatch: pytest.MonkeyPatch, fake_comedi: Path
) -> None:
    monkeypatch.setenv("FAKE_COMEDI_AI1_V", "2.0")
    d = _driver(
        monkeypatch, fake_comedi, ao_range_v=(-5.0, 5.0), ai_x_range_v=(-2.0, 2.0), ai_f_range_v=(0.0, 3.0)
    )
    with d:
        card = d.describe()
        assert card["ao"]["range_v"] == [-5.0, 5.0]  # type: ignore[index]
        assert card["ai_x"]["range_v"] == [-2.5, 2.5]  # type: ignore[index]
        assert card["ai_f"]["range_v"] == [0.0, 5.0]  # type: ignore[index]
        assert (d.limits.u_min_v, d.limits.u_max_v) == (-20.0, 50.0)
        d.write(10.0)  # 1 V at the card
        m = d.read()
        assert m.status == STATUS_OK and m.x_um == pytest.approx(3.0, abs=3.0 * 5.0 / MAXDATA)
        assert m.f_n == pytest.approx(200.0, abs=100.0 * 5.0 / MAXDATA)
        d.write(40.0)  # 4 V at the card: past the ±2.5 V input
        m = d.read()
        assert m.status & STATUS_SATURATED and m.x_um == 3.0 * 2.5
        d.write(-20.0)  # -2 V: inside again
        assert d.read().status == STATUS_OK


def test_read_fault_after_n_reads_is_a_transport_error(
    monkeypatch: pytest.MonkeyPatch, fake_comedi: Path
) -> None:
    monkeypatch.setenv("FAKE_COMEDI_FAIL_READ_AFTER", "3")
    d = _driver(monkeypatch, fake_comedi, ai_f_channel=None)  # one comedi_data_read per driver read
    with d:
        d.write(50.0)
        for _ in range(3):
            assert d.read().status == STATUS_NO_LOAD
        with pytest.raises(TransportError) as ei:
            d.read()
        msg = str(ei.value)
        assert "comedi_data_read" in msg and "errno 5" in msg and "Input/output error" in msg
        assert "\n" not in msg
        d.safe_state(0.0)  # the output still works
        lib = d.backend.lib  # type: ignore[union-attr]
        lib.fake_comedi_reads.restype = lib.fake_comedi_writes.restype = ctypes.c_ulong
        assert lib.fake_comedi_reads() == 4 and lib.fake_comedi_writes() == 3
        assert d.u_written_v == 0.0
        with pytest.raises(TransportError, match="errno 5"):  # and stays failed
            d.read()
    # the environment is read at each open: without it, the same loaded library reads again
    monkeypatch.delenv("FAKE_COMEDI_FAIL_READ_AFTER")
    with d:
        for _ in range(10):
            d.read()


def test_write_fault_after_m_writes_is_a_transport_error(
    monkeypatch: pytest.MonkeyPatch, fake_comedi: Path
) -> None:
    monkeypatch.setenv("FAKE_COMEDI_FAIL_WRITE_AFTER", "2")
    d = _driver(monkeypatch, fake_comedi)
    with d:  # open writes 0 V: write 1
        d.write(40.0)  # write 2
        with pytest.raises(TransportError) as ei:
            d.write(80.0)
        msg = str(ei.value)
        assert "comedi_data_write" in msg and "errno 5" in msg
        assert d.u_written_v == pytest.approx(40.0, abs=1e-3)  # the last voltage that got through
        m = d.read()  # the inputs still work: AO 0 holds 4 V
        assert m.x_um == pytest.approx(3.0 * 4.0, abs=3.0 * 20.0 / MAXDATA)


def test_failed_open_is_one_clear_transport_error(monkeypatch: pytest.MonkeyPatch, fake_comedi: Path) -> None:
    d = _driver(monkeypatch, fake_comedi, device="/tmp/not-a-comedi-device")
    with pytest.raises(TransportError, match="cannot open the comedi device: No such file or directory"):
        d.open()
    assert not d.is_open


# ------------------------------------------------------------------------------- compiled code
def test_numba_compiled_code_calls_read_and_write_by_address(card: Libcomedi) -> None:
    """A nopython loop calls comedi_data_write/comedi_data_read through their C addresses (no ctypes
    call, no GIL): the fake's entry points are plain C functions with comedilib's ABI."""
    lib = card.lib
    addr = [ctypes.cast(f, ctypes.c_void_p).value for f in (lib.comedi_data_read, lib.comedi_data_write)]
    ui, handle = ctypes.c_uint, ctypes.c_size_t  # comedi_t * passed as a pointer-sized integer
    read = ctypes.CFUNCTYPE(ctypes.c_int, handle, ui, ui, ui, ui, ctypes.c_void_p)(addr[0])
    write = ctypes.CFUNCTYPE(ctypes.c_int, handle, ui, ui, ui, ui, ui)(addr[1])

    @numba.njit(nogil=True)
    def loop(dev: int, out: np.ndarray, n: int) -> int:
        for k in range(n):
            if write(dev, 1, 0, 3, 0, k * 601) != 1:  # AO 0 on ±10 V
                return -1
            if read(dev, 0, 0, 0, 0, out[k:].ctypes) != 1:  # AI 0 on ±10 V
                return -2
        return 0

    out = np.zeros(100, dtype=np.uint32)
    assert loop(card._dev, out, 100) == 0
    assert list(out) == [k * 601 for k in range(100)]  # the same range in and out: the same code
    lib.fake_comedi_reads.restype = lib.fake_comedi_writes.restype = ctypes.c_ulong
    assert lib.fake_comedi_reads() == lib.fake_comedi_writes() == 100


def test_a_subprocess_finds_the_fake_by_its_soname(fake_comedi: Path) -> None:
    """``subprocess_env``: the fake's folder on LD_LIBRARY_PATH, so the driver's default ``libcomedi.so.0``
    is the fake in a child process (a daemon, the CLI)."""
    code = (
        "from drivers.base import DriverContext\n"
        "from drivers.pci1716 import Pci1716Driver, Pci1716Settings\n"
        "d = Pci1716Driver(Pci1716Settings(backend='comedi'), DriverContext(now=lambda: 0.0))\n"
        "with d:\n"
        "    d.write(30.0)\n"
        "    print(d.identity(), round(d.read().x_um, 3))\n"
    )
    env = subprocess_env(fake_comedi)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["pci1716", "on", "/dev/comedi0", "(comedi)", "9.0"]
