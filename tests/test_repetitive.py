"""The repetitive correction of the MRAC (``controller.repetitive = "reference"``, an addition to the
paper): on a plant that is its own hysteresis model behind a delay, with an output disturbance periodic in
the reference's period (the harmonics an inverse leaves), it learns the disturbance away where the law
alone cannot; it learns nothing while the reference does not repeat (the law is then the one without it,
to the bit); its output stays within its bound; and the rig file refuses it where it cannot work."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_control import _model

from drivers.base import Measurement
from rtloop.config import RigConfig, embedded_rig, load_rig
from rtloop.control import kernels as CK
from rtloop.control.mrac import MracController, MracSettings
from rtloop.errors import BadInputError
from rtloop.hysteresis import HysteresisModel

T = 1e-4
F0 = 100.0  # the reference: 100 Hz, a period of 100 ticks
DELAY = 3  # ticks between the output and the plant


def _disturbance(t: float, f0: float = F0) -> float:
    """The inverse's error as the plant adds it (µm): the 2nd, 5th, 7th and 11th harmonic of the
    reference, where the law alone behind the delay attenuates least or amplifies."""
    w = 2 * math.pi * f0 * t
    return (
        0.15 * math.sin(2 * w) + 0.2 * math.sin(5 * w + 0.3) + 0.2 * math.sin(7 * w) + 0.1 * math.cos(11 * w)
    )


def _loop(
    repetitive: bool,
    ref: str = "sine",
    n: int = 6000,
    max_um: float = 5.0,
    gain: float = 0.5,
    f0: float = F0,
) -> dict[str, np.ndarray]:
    """The quasistatic MRAC (delay compensation on, its delay the plant's) against x_k = P[u_{k−D}] + d_k,
    P its own model; x_d a 20 µm sine about 45 µm (or, ``ref = "ramp"``, a slow ramp that never repeats)."""
    model = _model()
    plant = HysteresisModel.from_dict(model.to_dict())
    st = MracSettings(
        preset="quasistatic",
        k=3000.0,
        s=1500.0,
        period_s=T,
        reference_kind="trajectory",
        delay_compensation="smith",
        delay_lag_s=DELAY * T - 0.5 * T,
        repetitive_period_s=1.0 / f0 if repetitive else 0.0,
        repetitive_gain=gain,
        repetitive_max_um=max_um,
    )
    ctrl = MracController(model, st)
    m = Measurement()
    pending = [math.nan] * DELAY
    z = 45.0
    out: dict[str, list[float]] = {"e": [], "u": [], "q": []}
    for i in range(n):
        t = i * T
        if ref == "sine":
            r = 45.0 + 20.0 * math.sin(2 * math.pi * f0 * t)
        elif ref == "triangle":
            r = 45.0 + 20.0 * (2.0 * abs(2.0 * ((f0 * t + 0.25) % 1.0) - 1.0) - 1.0)
        else:
            r = 45.0 + 200.0 * t
        if pending[0] == pending[0]:
            z = float(plant.step(pending[0], 0.0, T))
        m.t_s, m.x_um, m.f_n = t, z + _disturbance(t, f0), math.nan
        u = ctrl.step(r, m)
        pending = [*pending[1:], u]
        out["e"].append(ctrl.e_um)
        out["u"].append(u)
        out["q"].append(float(ctrl._cs[CK.X_RC]))
    return {key: np.asarray(v) for key, v in out.items()}


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))


def test_it_learns_the_periodic_error_the_law_leaves() -> None:
    """Over the last 10 periods of 60 the error is under 15 % of the law's alone, which leaves more than the
    disturbance (≥ 0.1 µm RMS; its 5th to 11th harmonics are beyond the loop's bandwidth); what is left is
    mostly the 11th harmonic, which the zero-phase filter Q passes at 0.89; and the learning converges
    (the last periods no worse than the ones before)."""
    plain = _loop(False)["e"]
    rc = _loop(True)["e"]
    tail = slice(5000, 6000)
    assert _rms(plain[tail]) > 0.1
    assert _rms(rc[tail]) < 0.15 * _rms(plain[tail])
    assert _rms(rc[5000:6000]) <= _rms(rc[4000:5000]) + 1e-6
    assert np.all(np.isfinite(rc))


def test_it_learns_only_once_the_reference_has_repeated_for_a_whole_period() -> None:
    """The reference first repeats at the start of its 2nd period (t − N T is then on the record); q stays 0
    for that whole period, and then learns: the error of the start is never learnt."""
    q = _loop(True, n=400)["q"]
    n = round(1.0 / (F0 * T))
    assert np.all(q[: 2 * n - 1] == 0.0)
    assert np.any(q[2 * n + 5 : 3 * n] != 0.0)


@pytest.mark.parametrize(("ref", "f0"), [("sine", 230.0), ("triangle", 70.0)])
def test_a_period_of_a_fractional_number_of_ticks_is_learnt_too(ref: str, f0: float) -> None:
    """43.48 and 142.86 ticks: r(t − N T) is interpolated, off by more than the tolerance at a 230 Hz
    sine's peaks (0.06 µm) and at a triangle's corners; it still counts as repeating, and learns."""
    n = 40 * round(1.0 / (f0 * T))
    plain = _loop(False, ref=ref, n=n, f0=f0)["e"]
    rc = _loop(True, ref=ref, n=n, f0=f0)
    tail = slice(n - n // 4, n)
    assert np.any(rc["q"] != 0.0)
    assert _rms(rc["e"][tail]) < 0.5 * _rms(plain[tail])


def test_while_the_reference_does_not_repeat_it_learns_nothing_and_the_law_is_unchanged_to_the_bit() -> None:
    on = _loop(True, ref="ramp", n=1500)
    off = _loop(False, ref="ramp", n=1500)
    assert np.all(on["q"] == 0.0)
    np.testing.assert_array_equal(on["u"], off["u"])


def test_its_output_stays_within_its_bound() -> None:
    r = _loop(True, n=3000, max_um=0.05)
    assert float(np.max(np.abs(r["q"]))) <= 0.05
    assert float(np.max(np.abs(r["q"]))) == pytest.approx(0.05)  # the disturbance needs more: it clamps


def test_the_period_follows_a_periodic_reference_and_nothing_else() -> None:
    rig = load_rig(embedded_rig(), ["reference.freq_hz=40.0"])
    assert rig.config.reference.repeat_s() == pytest.approx(0.025)
    tv = load_rig(embedded_rig(), [], {"reference": {"kind": "tv_sine", "f0_hz": 5.0, "f1_hz": 100.0}})
    assert tv.config.reference.repeat_s() == 0.0


def test_the_rig_file_refuses_it_where_it_cannot_work(tmp_path: object) -> None:
    with pytest.raises(ValueError, match="repetitive"):
        RigConfig.model_validate({"controller": {"preset": "paper", "repetitive": "reference"}})
    with pytest.raises(ValueError, match="repetitive_gain"):
        RigConfig.model_validate({"controller": {"repetitive": "reference", "repetitive_gain": 1.5}})
    # a period shorter than the loop's delay and the filter's tap: one clear error naming the section
    from rtloop.app.wiring import build_controller

    rig = load_rig(embedded_rig(), ["controller.repetitive='reference'", "reference.freq_hz=3000.0"])
    with pytest.raises(BadInputError, match=r"controller.*repetitive correction: a period"):
        build_controller(rig)
