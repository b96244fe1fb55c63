"""What the chosen effects leave: the band holding the remainder, whether the drive predicts it, the
outside-vocabulary disturbances of the self-test, and how the self-test plans its cases."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from rtloop.diagnose.outside import COHERENT, KINDS, disturb
from rtloop.diagnose.selftest import PAIRS, plan
from rtloop.diagnose.split import split_trace
from rtloop.diagnose.unexplained import narrowest_band, predictability, spectrum
from rtloop.telemetry.tables import Trace

FS = 5000.0


def _trace(seconds: float = 8.0) -> Trace:
    t = np.arange(round(seconds * FS)) / FS
    u = 50.0 + 40.0 * np.sin(2 * np.pi * 3.0 * t) + 5.0 * np.sin(2 * np.pi * 37.0 * t)
    return Trace(t, u, np.zeros_like(t), None, "synthetic")


def test_band_of_a_tone_in_white_noise_is_narrow_and_holds_it() -> None:
    tr = _trace()
    sp = split_trace(tr)
    rng = np.random.default_rng(1)
    floor = 0.003
    r = 0.02 * np.sin(2 * np.pi * 50.0 * tr.t_s + 0.3) + floor * rng.standard_normal(len(tr))
    spec = spectrum([r], [tr], [sp], floor)
    band = narrowest_band(spec)
    assert band is not None
    lo, hi = band
    assert lo <= 50.0 <= hi and hi - lo <= 8.0  # Hz: a few bins of 1/block around the tone
    # white noise alone leaves (almost) no excess: its band is not worth naming
    noise = spectrum([floor * rng.standard_normal(len(tr))], [tr], [sp], floor)
    assert float(noise.excess.sum()) < 0.2 * float(noise.energy.sum())


def test_predictability_tells_drive_driven_from_independent() -> None:
    tr = _trace()
    sp = split_trace(tr)
    rng = np.random.default_rng(2)
    x = 0.9 * tr.u_v  # the twin's prediction
    xi = (x - x.mean()) / (0.5 * np.ptp(x))
    cubic = 0.1 * xi**3 + 0.003 * rng.standard_normal(len(tr))  # a static nonlinearity of the reading
    mains = 0.02 * np.sin(2 * np.pi * 50.0 * tr.t_s) + 0.003 * rng.standard_normal(len(tr))
    assert predictability([cubic], [x], [tr], [sp], (0.0, 500.0), 0.003) > 0.8
    assert predictability([mains], [x], [tr], [sp], (45.0, 55.0), 0.003) < 0.2


@pytest.mark.parametrize("kind", KINDS)
def test_outside_disturbances_are_what_they_say(kind: str) -> None:
    tr = _trace(4.0)
    x_true = 0.9 * tr.u_v
    x = x_true + 0.003 * np.random.default_rng(0).standard_normal(len(tr))
    out, d, params = disturb(kind, tr.t_s, x, x_true, np.random.default_rng(3))
    np.testing.assert_allclose(out - x, d, atol=1e-12)
    assert 0.005 < float(np.sqrt(np.mean(d**2))) < 0.3  # µm: above the noise, below the stroke's percent
    if kind == "mains":
        peak = np.fft.rfftfreq(d.size, 1 / FS)[np.argmax(np.abs(np.fft.rfft(d)))]
        assert peak == pytest.approx(params["freq_hz"], abs=0.5)
    if kind == "loose_mount":
        assert float(np.max(np.abs(d))) <= params["play_um"] + 1e-12
    if kind == "sensor_nonlinearity":
        assert float(np.max(np.abs(d))) == pytest.approx(params["peak_deviation_um"], rel=1e-6)
    # pickup and vibration do not depend on the stage's motion; a nonlinearity and a loose mount do
    _, d2, _ = disturb(kind, tr.t_s, x, 0.5 * x_true, np.random.default_rng(3))
    assert np.array_equal(d, d2) == (not COHERENT[kind])
    with pytest.raises(KeyError, match="mains"):
        disturb("gremlins", tr.t_s, x, x_true, np.random.default_rng(0))


def test_plan_selects_kinds_and_effects() -> None:
    assert plan(["sensor_delay"], None, 1) == [("sensor_delay", 0), ("none", 0)]  # one effect: a quick run
    full = plan(None, None, 2, first_seed=10)
    truths = {t for t, _ in full}
    assert {s for _, s in full} == {10, 11}
    assert "initial_state" in truths and "none" in truths
    assert {f"{a}+{b}" for a, b in PAIRS} <= truths
    assert {f"outside:{k}" for k in KINDS} <= truths
    assert [t for t, _ in plan(None, ["outside"], 1)] == [f"outside:{k}" for k in KINDS]
    assert plan(["creep", "sensor_delay"], ["pairs"], 1) == [("creep+sensor_delay", 0)]
    assert plan(["creep"], ["initial_state"], 1) == []


# ------------------------------------------------------------------------------------ whole verdicts
def _case(truth: str, seed: int, effects: list[str]) -> dict[str, Any]:
    from rtloop.diagnose.selftest import run_case

    return run_case((truth, seed, 4.0, effects))


def test_a_pair_is_named_in_order_with_what_each_closed() -> None:
    """Creep and a sensor delay at once, 4 s: both named (the second fitted jointly with the first), their
    shares add up to the shrink, each with an interval."""
    out = _case("creep+sensor_delay", 1, ["creep", "sensor_delay", "thermal_drift"])
    assert set(out["verdict"]) == {"creep", "sensor_delay"}
    steps = out["steps"]
    assert isinstance(steps, list) and len(steps) == 2
    assert sum(st["closed_pct"] for st in steps) == pytest.approx(out["shrink_pct"], abs=1e-6)
    assert out["shrink_pct"] > 95.0 and out["unexplained_pct"] < 5.0
    for st in steps:
        for name, (lo, hi) in st["intervals"].items():
            assert lo <= hi, name


def test_mains_pickup_is_not_named_but_located() -> None:
    """Mains pickup is outside the vocabulary: no effect is named, and the unexplained band holds it and is
    not coherent with the drive."""
    out = _case("outside:mains", 0, ["sensor_delay", "thermal_drift", "creep"])
    assert out["verdict"] == [] and out["unexplained_pct"] == pytest.approx(100.0)
    f = out["truth_params"]["disturbance"]["freq_hz"]
    lo, hi = out["unexplained_band_hz"]
    assert lo <= f <= hi and out["unexplained_coherent"] is False and out["right"]


def test_a_clean_recording_leaves_nothing_unexplained() -> None:
    """No effect withheld: nothing is named and, the gap being within the noise, nothing is unexplained (a
    campaign's table must not show a clean rig as 100 % unexplained)."""
    out = _case("none", 0, ["sensor_delay", "thermal_drift"])
    assert out["verdict"] == [] and out["unexplained_pct"] == 0.0


def test_the_visible_part_of_a_disturbance_is_what_calibration_leaves() -> None:
    """A gain error of the reading is taken up whole by the calibrated twin's weights, pickup not at all:
    the self-test scores a reported band against what is left (:func:`visible_disturbance`)."""
    from rtloop.diagnose.dataset import make_dataset
    from rtloop.diagnose.fit import calibrate, score
    from rtloop.diagnose.selftest import make_case, selftest_twin, visible_disturbance

    _, traces = make_case("none", 0, 4.0)
    tr = traces[0]
    twin = selftest_twin()
    held = split_trace(tr).held
    t = tr.t_s
    for d, kept in (
        (0.01 * (tr.x_um - tr.x_um.mean()), (0.0, 0.02)),
        (0.02 * np.sin(2 * np.pi * 50 * t), (0.9, 1.1)),
    ):
        disturbed = [Trace(t, tr.u_v, tr.x_um + d, tr.f_n, tr.source)]
        data = make_dataset(disturbed, twin.config.internal_step_s, "spline")
        cal, _ = calibrate(twin, data)
        seen = visible_disturbance(disturbed, d, twin, score(cal, data).residuals, "spline")[0]
        share = float(np.sum(seen[held] ** 2) / np.sum(d[held] ** 2))
        assert kept[0] <= share <= kept[1]


def test_a_remanence_is_read_through_the_cases_creep() -> None:
    """The true remanence of an initial state with creep is the memory's displacement at rest with creep's
    modes settled on it: larger by their sum n·a = n·γ·log₁₀(τ_max/τ_min)/(n − 1)."""
    from rtloop.diagnose.selftest import true_quantities

    ini = {"first_turn_v": 100.0, "last_turn_v": 20.0}
    creep = {"gamma_per_decade": 0.02, "tau_min_s": 0.02, "tau_max_s": 50.0, "n_modes": 5}
    alone = true_quantities("initial_state", ini)["remanence_um"]
    both = true_quantities("initial_state", ini, {"initial_state": ini, "creep": creep})["remanence_um"]
    assert alone != 0.0
    assert both / alone == pytest.approx(1.0 + 5 * 0.02 * np.log10(50.0 / 0.02) / 4, rel=1e-3)
