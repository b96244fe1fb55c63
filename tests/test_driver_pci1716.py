"""The DAQ-card driver: comedi's code ↔ volts conversion against libcomedi itself, the driver's scaling,
quantization and clamping on the card emulator, faults, and a fixed-rate loop on the virtual clock."""

from __future__ import annotations

import ctypes
import itertools
import math
import random

import pytest

from drivers.base import (
    STATUS_NO_LOAD,
    STATUS_SATURATED,
    DriverContext,
    TransportError,
)
from drivers.comedi import library_from_phys, library_to_phys, load_library
from drivers.pci1716 import Pci1716Driver, Pci1716Settings
from drivers.protocols.comedi import COMEDI_OOR_NAN, ComediRange, from_phys, to_phys
from rtloop.config import load_rig
from rtloop.errors import BadInputError
from sim_backends.virtual.daq import PCI1716_AI_RANGES, PCI1716_AO_RANGES
from sim_backends.virtual.plant_link import BuiltPlant
from tests.conftest import CONFIGS
from tests.plant_double import FirstOrderPlant

RANGES = [*PCI1716_AI_RANGES, *PCI1716_AO_RANGES, ComediRange(-0.005, 0.005), ComediRange(4.0, 20.0, 1)]


def _lib() -> ctypes.CDLL:
    try:
        return load_library()
    except TransportError:
        pytest.skip("libcomedi.so.0 is not installed")


class Clock:
    """A virtual clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _driver(
    clock: Clock | None = None, plant: FirstOrderPlant | None = None, **settings: object
) -> tuple[Pci1716Driver, Clock, FirstOrderPlant]:
    clock = clock or Clock()
    plant = plant or FirstOrderPlant()
    s = Pci1716Settings.model_validate({"backend": "emulated", "ai_f_channel": 1, **settings})
    return Pci1716Driver(s, DriverContext(now=clock, plant=BuiltPlant(plant))), clock, plant


# ------------------------------------------------------------------------------- conversion vs libcomedi
@pytest.mark.parametrize("maxdata", [0xFFF, 0xFFFF])
@pytest.mark.parametrize("oor_nan", [False, True])
def test_to_phys_is_libcomedis_bit_for_bit(maxdata: int, oor_nan: bool) -> None:
    lib = _lib()
    for rng in RANGES:
        for code in [*range(0, maxdata + 1, 97), 1, maxdata - 1, maxdata]:
            ours = to_phys(code, rng, maxdata, oor_nan=oor_nan)
            theirs = library_to_phys(lib, code, rng, maxdata, oor_nan)
            assert (math.isnan(ours) and math.isnan(theirs)) or ours == theirs, (rng, code)


@pytest.mark.parametrize("maxdata", [0xFFF, 0xFFFF])
def test_from_phys_is_libcomedis(maxdata: int) -> None:
    lib = _lib()
    rnd = random.Random(1716)
    for rng in RANGES:
        span = rng.max - rng.min
        values = [rnd.uniform(rng.min - 0.2 * span, rng.max + 0.2 * span) for _ in range(3000)]
        # the exact code boundaries (half-LSB points) and the ends, where rounding decides
        values += [rng.min + (k + 0.5) * span / maxdata for k in range(0, maxdata, 331)]
        values += [rng.min, rng.max, math.inf, -math.inf, 1e300, -1e300]
        for v in values:
            assert from_phys(v, rng, maxdata) == library_from_phys(lib, v, rng, maxdata), (rng, v)


def test_library_default_out_of_range_behaviour_is_nan() -> None:
    lib = _lib()
    previous = lib.comedi_set_global_oor_behavior(COMEDI_OOR_NAN)
    lib.comedi_set_global_oor_behavior(previous)
    assert previous == COMEDI_OOR_NAN  # why to_phys(..., oor_nan=True) matters for C users


def test_code_to_volts_to_code_round_trips_every_16bit_code() -> None:
    for rng in (PCI1716_AI_RANGES[0], PCI1716_AO_RANGES[1]):
        assert all(from_phys(to_phys(c, rng, 0xFFFF), rng, 0xFFFF) == c for c in range(0x10000))


def test_from_phys_clips_and_handles_nan() -> None:
    rng = ComediRange(-10.0, 10.0)
    assert from_phys(-11.0, rng, 0xFFFF) == 0
    assert from_phys(11.0, rng, 0xFFFF) == 0xFFFF
    assert from_phys(math.nan, rng, 0xFFFF) == 0
    assert math.isnan(to_phys(0, rng, 0xFFFF, oor_nan=True))
    assert to_phys(0, rng, 0xFFFF) == -10.0 and to_phys(0xFFFF, rng, 0xFFFF) == 10.0


# ------------------------------------------------------------------------------- opening a real card
def test_missing_comedi_device_is_one_clear_transport_error() -> None:
    s = Pci1716Settings(backend="comedi", device="/dev/comedi_missing_97")
    d = Pci1716Driver(s, DriverContext(now=lambda: 0.0))
    with pytest.raises(TransportError) as ei:
        d.open()
    msg = str(ei.value)
    assert "\n" not in msg
    assert "/dev/comedi_missing_97" in msg or "libcomedi" in msg
    assert not d.is_open
    d.close()  # idempotent after a failed open


# ------------------------------------------------------------------------------- emulated card
def test_scaling_through_amplifier_and_sensors() -> None:
    d, clock, plant = _driver(amp_gain_v_per_v=12.0, x_um_per_v=9.0, x_offset_um=1.0, f_n_per_v=50.0)
    with d:
        d.write(60.0)
        clock.t = 1.0  # 1000 time constants: settled
        m = d.read()
    # the plant saw the quantized stack voltage: card volts × gain
    assert plant.u_stack_v == pytest.approx(60.0, abs=10.0 / 0xFFFF * 12.0)
    assert d.u_written_v == pytest.approx(plant.u_stack_v, abs=1e-12)
    x_lsb = 20.0 / 0xFFFF * 9.0
    assert m.x_um == pytest.approx(plant.x_um, abs=x_lsb)
    assert m.f_n == pytest.approx(plant.f_n, abs=20.0 / 0xFFFF * 50.0)
    assert m.status == 0 and m.t_s == 1.0


def test_output_quantization_step_is_one_code() -> None:
    d, _, _ = _driver(ao_range_v=(0.0, 10.0), amp_gain_v_per_v=10.0)
    lsb_v = 10.0 / 0xFFFF * 10.0  # 1.5 mV of stack voltage per code
    with d:
        written = []
        for k in range(2000):
            u = 20.0 + k * lsb_v / 7.0
            d.write(u)
            assert abs(d.u_written_v - u) <= lsb_v / 2 + 1e-12
            written.append(d.u_written_v)
    steps = {round((b - a) / lsb_v, 6) for a, b in itertools.pairwise(written)}
    assert steps <= {0.0, 1.0}


def test_driver_clamps_to_card_and_amplifier_range() -> None:
    # card 0..10 V × 10 = 0..100 V, amplifier −20..95 V: the limits are 0..95 V, 95 V is not a code edge
    d, _, _ = _driver(ao_range_v=(0.0, 10.0), amp_u_min_v=-20.0, amp_u_max_v=95.0)
    with d:
        assert (d.limits.u_min_v, d.limits.u_max_v) == (0.0, 95.0)
        for u in (1e9, 95.0004, -1e9, math.inf, -math.inf, math.nan, 94.9999):
            d.write(u)
            assert 0.0 <= d.u_written_v <= 95.0
            assert 0.0 <= d.backend.clock.u_cmd_v <= 95.0  # type: ignore[union-attr]
        d.write(1e9)
        assert d.u_written_v == pytest.approx(95.0, abs=10.0 / 0xFFFF * 10.0)


def test_saturated_sensor_is_flagged() -> None:
    plant = FirstOrderPlant(gain_um_per_v=1.0)  # 100 V → 100 µm, past the ±10 V × 3 µm/V sensor span
    d, clock, _ = _driver(plant=plant)
    with d:
        d.write(100.0)
        clock.t = 0.1
        m = d.read()
    assert m.status & STATUS_SATURATED
    assert m.x_um == pytest.approx(30.0)


def test_rig_without_load_cell_reports_nan_and_flag() -> None:
    d, _, _ = _driver(ai_f_channel=None)
    with d:
        m = d.read()
    assert math.isnan(m.f_n) and m.status & STATUS_NO_LOAD


def test_channel_the_card_lacks_names_the_field() -> None:
    d, _, _ = _driver(ai_x_channel=16)
    with pytest.raises(TransportError, match=r"driver\.ai_x_channel = 16.*channels 0\.\.15"):
        d.open()


def test_range_the_card_lacks_lists_what_it_offers() -> None:
    d, _, _ = _driver(ao_range_v=(-20.0, 20.0))
    with pytest.raises(TransportError, match=r"contains \[-20, 20\] V.*offers \[0, 5\], \[0, 10\]"):
        d.open()


def test_narrowest_containing_range_is_selected() -> None:
    d, _, _ = _driver(ai_x_range_v=(-2.0, 2.0), ai_f_range_v=(0.0, 3.0))
    with d:
        card = d.describe()
    assert card["ai_x"]["range_v"] == [-2.5, 2.5]  # type: ignore[index]
    assert card["ai_f"]["range_v"] == [0.0, 5.0]  # type: ignore[index]


@pytest.mark.parametrize("call", ["data_read", "data_write"])
def test_card_failing_mid_run_is_a_transport_error_and_safe_state_holds(call: str) -> None:
    d, clock, _ = _driver(emulator={"fault_at_s": 0.5, "fault_call": call})
    with d:
        for k in range(1000):
            clock.t = k * 1e-3
            try:
                d.read()
                d.write(80.0)
            except TransportError as exc:
                assert clock.t >= 0.5
                assert f"comedi_{call}" in str(exc) and "Input/output error" in str(exc)
                assert "\n" not in str(exc)
                break
        else:
            pytest.fail("the card fault never surfaced")
        d.safe_state(0.0)  # never raises
        if call == "data_read":  # the output still works: the stage is driven to 0 V
            assert d.u_written_v == pytest.approx(0.0, abs=1e-3)
            assert d.backend.clock.u_cmd_v == pytest.approx(0.0, abs=1e-3)  # type: ignore[union-attr]
        else:  # the output is gone: the stage keeps the last voltage that got through
            assert d.backend.clock.u_cmd_v == pytest.approx(80.0, abs=1e-3)  # type: ignore[union-attr]


def test_fixed_rate_loop_on_the_virtual_clock_follows_the_plant() -> None:
    """Two seconds of rig time at 5 kHz: a square wave through card, amplifier, plant and sensor."""
    d, clock, plant = _driver(ao_range_v=(-10.0, 10.0))
    period_s = 2e-4
    tau_s, gain = plant.tau_s, plant.gain_um_per_v
    x_model = 0.0
    worst = 0.0
    with d:
        u_prev = 0.0
        for k in range(10000):
            clock.t = k * period_s
            m = d.read()
            # the plant held the previous command over the last period
            a = math.exp(-period_s / tau_s)
            x_model = a * x_model + (1 - a) * gain * u_prev if k else 0.0
            worst = max(worst, abs(m.x_um - x_model))
            u = 80.0 if (k // 1000) % 2 == 0 else 10.0
            d.write(u)
            u_prev = d.u_written_v
    # within one sensor code (±10 V × 3 µm/V over 65535 codes: 0.9 nm) of the exact response
    assert worst <= 20.0 / 0xFFFF * 3.0
    assert plant.t_s == pytest.approx(9999 * period_s)


# ------------------------------------------------------------------------------- rig file
def test_rig_file_runs_emulated_and_validates() -> None:
    rig = load_rig(CONFIGS / "rig-pci1716.toml", ["driver.backend=emulated"])
    s = rig.driver_settings
    assert isinstance(s, Pci1716Settings) and s.backend == "emulated"
    d = Pci1716Driver(
        s, DriverContext(now=lambda: 0.0, plant=BuiltPlant(FirstOrderPlant()), base_dir=rig.base_dir)
    )
    with d:
        assert d.limits.u_max_v == 100.0 and d.limits.u_min_v == -20.0
        d.read()


def test_emulated_rig_reads_the_simulated_bench_to_one_code() -> None:
    """The rig file's own [plant] (the real Plant) behind the card: what the driver reads is the bench's
    sensor and load-cell outputs, digitised by the card — to half a code, on the virtual clock."""
    from sim_backends.virtual.plant_link import make_plant

    rig = load_rig(CONFIGS / "rig-pci1716.toml", ["driver.backend=emulated"])
    s = rig.driver_settings
    assert isinstance(s, Pci1716Settings)
    clock = Clock()
    plant = make_plant(rig.config.plant, rig.base_dir)
    d = Pci1716Driver(s, DriverContext(now=clock, plant=BuiltPlant(plant), base_dir=rig.base_dir))
    x_half_lsb = 0.5 * 20.0 / 0xFFFF * s.x_um_per_v
    f_half_lsb = 0.5 * 20.0 / 0xFFFF * s.f_n_per_v
    period_s = rig.config.loop.period_s
    with d:
        for k in range(2500):  # 0.5 s of rig time
            clock.t = k * period_s
            m = d.read()
            assert abs(m.x_um - plant.x_um) <= x_half_lsb + 1e-12
            assert abs(m.f_n - plant.f_n) <= f_half_lsb + 1e-12
            d.write(40.0 + 30.0 * math.sin(2 * math.pi * 5.0 * clock.t))
        assert plant.u_stack_v == pytest.approx(d.u_written_v, abs=1.0)  # the amplifier's lag aside
    assert 10.0 < m.x_um < 80.0 and m.f_n > 0.0  # a 10..70 V sine on a 90 µm stack under preload


def test_backends_come_from_a_registry_and_an_unknown_one_lists_them() -> None:
    from drivers.pci1716 import BACKENDS
    from sim_backends.virtual.daq import emulated_backend

    assert BACKENDS.names()[:2] == ["comedi", "emulated"]
    assert BACKENDS.load("emulated") is emulated_backend  # registered by sim_backends' entry point
    with pytest.raises(BadInputError) as ei:
        load_rig(CONFIGS / "rig-pci1716.toml", ["driver.backend=dummy"])
    msg = str(ei.value)
    assert "\n" not in msg and "driver.backend" in msg and "comedi, emulated" in msg and "'dummy'" in msg


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("driver.ai_aref=diff", "driver"),  # ai_f_channel = 1 is odd
        ("driver.amp_gain_v_per_v=0", "driver.amp_gain_v_per_v"),
        ("driver.ao_range_v=[5.0, 0.0]", "driver"),
        ("driver.backend=dummy", "driver.backend"),
        ("driver.emulator.fault_call=open", "driver.emulator.fault_call"),
    ],
)
def test_bad_driver_settings_name_the_field(override: str, field: str) -> None:
    with pytest.raises(BadInputError) as ei:
        load_rig(CONFIGS / "rig-pci1716.toml", [override])
    assert field in str(ei.value) and "rig-pci1716.toml" in str(ei.value)
