"""The MRAC's delay compensation (``controller.delay_compensation = "smith"``, an addition to the paper):
on a plant that is its design model behind a pure delay, the controller does the same whatever the delay
and its integrators take the undelayed error; switched off, the law is the paper's to the bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_control import _model

from drivers.base import Measurement
from rtloop.config import RigConfig
from rtloop.control import kernels as CK
from rtloop.control.mrac import MracController, MracSettings
from rtloop.hysteresis import HysteresisModel

T = 1e-4
R_UM = 5.0


def _disturbance(n: int) -> float:
    """An output disturbance (µm): the inverse's error as the plant adds it, a constant and a 300 Hz tone."""
    return 0.5 + 0.2 * math.sin(2 * math.pi * 300.0 * n * T)


def _delayed_loop(
    delay_ticks: int,
    compensate: bool,
    n: int = 4000,
    k: float = 3000.0,
    s: float = 1500.0,
    filter_s: float = 0.0,
    taps: int = 1,
) -> dict[str, np.ndarray]:
    """The quasistatic MRAC against x_k = P[u_{k−D}] + d_k: P its own hysteresis model (so the inverse is
    exact), D ticks of pure delay; the compensation's delay set to D ticks (the model has none)."""
    model = _model()
    plant = HysteresisModel.from_dict(model.to_dict())
    st = MracSettings(
        preset="quasistatic",
        k=k,
        s=s,
        period_s=T,
        reference_kind="trajectory",
        delay_compensation="smith" if compensate else "none",
        delay_lag_s=delay_ticks * T - 0.5 * T,
        delay_filter_s=filter_s,
        delay_filter_taps=taps,
    )
    ctrl = MracController(model, st)
    m = Measurement()
    pending = [math.nan] * delay_ticks  # u of the last D ticks, oldest first
    z = R_UM  # at rest at the reference until the first command arrives
    out: dict[str, list[float]] = {"h": [], "e": [], "e_hat": [], "d": [], "e_lead": []}
    for i in range(n):
        if pending[0] == pending[0]:
            z = float(plant.step(pending[0], 0.0, T))
        d = _disturbance(i)
        m.t_s, m.x_um, m.f_n = i * T, z + d, math.nan
        u = ctrl.step(R_UM, m)
        pending = [*pending[1:], u]
        out["h"].append(ctrl.h_um)
        out["e"].append(ctrl.e_um)
        out["e_hat"].append(ctrl.e_integrated_um)
        out["d"].append(d)
        out["e_lead"].append(float(ctrl._cs[CK.X_SP_EF]) if compensate else math.nan)
    return {key: np.asarray(v) for key, v in out.items()}


@pytest.mark.parametrize(("filter_s", "taps"), [(0.0, 1), (1.5e-4, 1), (0.0, 2), (5e-5, 2)])
def test_with_compensation_the_integrators_see_the_undelayed_error_whatever_the_delay(
    filter_s: float, taps: int
) -> None:
    """ê = e − c(t) + c_a(t − τ_p) is the error of the undelayed design model, d − c: the same sequence
    for a delay of 1, 3 or 6 ticks, with or without the lead's low-pass; the error x − x_d is the
    disturbance less the correction applied D ticks before (c_a = x_d − H on a constant reference),
    which leads by the delay (c_a = c + τ_p ċ)."""
    runs = {d: _delayed_loop(d, True, filter_s=filter_s, taps=taps) for d in (1, 3, 6)}
    for d in (3, 6):
        np.testing.assert_allclose(runs[d]["e_hat"], runs[1]["e_hat"], atol=1e-9)
    for d, r in runs.items():
        c_a = np.r_[np.zeros(d), R_UM - r["h"][:-d]]  # no correction before the start
        np.testing.assert_allclose(r["e"], r["d"] - c_a, atol=1e-9)
    # and it rejects the disturbance: the constant goes; behind 3 ticks (the default rig's 0.25 ms) the
    # 300 Hz tone is attenuated, more than by the law without it at its own tuned gains (k = 3000, s = 90)
    for r in runs.values():
        assert abs(float(np.mean(r["e"][2000:]))) < 1e-3
    if filter_s > 0.0 or taps > 1:
        return
    tone = 0.2 / math.sqrt(2)
    plain = float(np.std(_delayed_loop(3, False, k=3000.0, s=90.0)["e"][2000:]))
    assert float(np.std(runs[3]["e"][2000:])) < min(0.6 * tone, 0.75 * plain)


def test_the_two_tick_average_of_the_lead_is_the_mean_of_the_last_two_predicted_errors() -> None:
    """``delay_filter_taps = 2`` (no low-pass): the error in the correction's lead is (ê_n + ê_{n−1})/2,
    which has a zero at the Nyquist frequency; with 1 it is ê_n itself."""
    two = _delayed_loop(3, True, n=600, taps=2)
    np.testing.assert_allclose(two["e_lead"][1:], 0.5 * (two["e_hat"][1:] + two["e_hat"][:-1]), atol=1e-12)
    one = _delayed_loop(3, True, n=600, taps=1)
    np.testing.assert_allclose(one["e_lead"], one["e_hat"], atol=1e-12)
    with pytest.raises(ValueError):
        RigConfig.model_validate({"controller": {"delay_compensation": "smith", "delay_filter_taps": 3}})


def test_without_compensation_the_same_gains_ring_behind_the_delay() -> None:
    """The same k, s without the compensation behind 6 ticks of delay: the loop is unstable (its error
    grows past the disturbance, or the output goes non-finite), so the compensation is what holds it."""
    r = _delayed_loop(6, False, n=3000)
    tail = r["e"][-500:]
    assert not np.all(np.isfinite(tail)) or float(np.max(np.abs(tail))) > 10 * 0.7


# golden values of the law before the delay compensation existed (rtloop main 888cae7): a toy model, a
# 95 Hz trajectory, a retune at tick 3000, the plant 1.05 µm/V two ticks late; u (V) at four ticks
GOLDEN = {
    ("quasistatic", "trajectory"): [
        "-0x1.17f5dffc991eap+6", "0x1.575162531ae96p+7", "0x1.cb1cb1745c7a0p+5", "-0x1.82f07230990fcp+4",
    ],
    ("quasistatic", "transfer_function"): [
        "-0x1.b72817e32c721p+6", "0x1.dc21e21c1722fp+5", "0x1.4900db4814382p+7", "0x1.0bc9945ba5105p+6",
    ],
    ("paper", "transfer_function"): [
        "0x1.56bb060ee24f1p+3", "0x1.08a87e759544dp+3", "0x1.0b0a52e53d303p+3", "0x1.073c58ea96c92p+3",
    ],
    ("stage", "trajectory"): [
        "0x1.4dca816610739p+8", "0x1.4bcf1b334ae11p+8", "0x1.4b9f7bb7360b5p+8", "0x1.4be815fa2e2bbp+8",
    ],
}  # fmt: skip


@pytest.mark.parametrize(("preset", "ref_kind"), list(GOLDEN))
def test_switched_off_the_law_is_unchanged_to_the_bit(preset: str, ref_kind: str) -> None:
    qs = preset == "quasistatic"
    st = MracSettings(
        preset=preset,  # type: ignore[arg-type]
        k=3000.0 if qs else 21.0,
        s=90.0 if qs else 2.8,
        period_s=T,
        reference_kind=ref_kind,  # type: ignore[arg-type]
        u_min_v=-20,
        u_max_v=120,
        lag_s=1e-5,
    )
    c = MracController(_model(), st)
    m = Measurement()
    x = 0.0
    hist = [0.0] * 4
    us = []
    for n in range(6000):
        t = n * T + (3e-6 if n % 7 == 0 else 0.0)
        r = 45 + 20 * math.sin(2 * math.pi * 95 * t) if n > 10 else 45.0
        m.t_s, m.x_um, m.f_n = t, x + 0.01 * math.sin(n * 1.3), 100 + 30 * math.sin(2 * math.pi * 40 * t)
        u = c.step(r, m)
        us.append(u)
        if n == 3000:
            c.retune(3300.0, 99.0, 2e-5, True, 0, 0, 0, True)
        hist.append(u if u == u else 0.0)
        x = 1.05 * min(max(hist[-3], -20.0), 120.0)
    assert [float(us[i]).hex() for i in (50, 2999, 3001, 5999)] == GOLDEN[(preset, ref_kind)]


def test_rig_file_refuses_the_compensation_on_a_law_that_does_not_integrate() -> None:
    with pytest.raises(ValueError, match="quasistatic"):
        RigConfig.model_validate({"controller": {"preset": "paper", "delay_compensation": "smith"}})
    cfg = RigConfig.model_validate({"controller": {"delay_compensation": "smith", "delay_lag_s": -9e-5}})
    assert cfg.controller.delay_compensation == "smith"
    with pytest.raises(ValueError):
        RigConfig.model_validate({"controller": {"delay_compensation": "lead"}})
