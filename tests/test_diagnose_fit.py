"""Fitting in the diagnosis: each effect's fit recovers its parameters from synthetic data, the split never
lets fitting data into a held-out score, a twin that already holds the effect shows no structural gap,
and the noise floor is the sensor's noise."""

from __future__ import annotations

import numpy as np
import pytest

from rtloop.diagnose.dataset import make_dataset
from rtloop.diagnose.fit import calibrate, fit_effect, fit_gain_offset, score
from rtloop.diagnose.noise import noise_floor
from rtloop.diagnose.run import Options, diagnose
from rtloop.diagnose.selftest import RATE_HZ, excitation, selftest_twin, selftest_twin_config
from rtloop.diagnose.split import split_trace
from rtloop.diagnose.twin import Twin, quiet, replay_zero_um
from rtloop.identify.fit import FitOptions, identify
from rtloop.telemetry.tables import Trace
from sim_backends.effects import EFFECTS, with_effect
from sim_backends.synthetic import synthesize

DURATION_S = 4.0

TRUTHS: dict[str, dict[str, float]] = {  # inside each sampler's range; τ at the rig's value
    "rate_dependence": {"half_width_um_per_kv_s": 0.15, "threshold_v": 5.0, "rate_tau_s": 3e-3},
    "load_coupling": {"gain_change_per_kn": -0.2, "compliance_um_per_kn": 5.0, "threshold_n": 8.0},
    # τ_max 30 s, not the rig's 100 s: the polish must move it from the configured value
    "creep": {"gamma_per_decade": 0.02, "tau_min_s": 0.02, "tau_max_s": 30.0},
    "amplifier_lowpass": {"bandwidth_hz": 800.0, "damping_ratio": 0.7},
    "amplifier_slew": {"current_max_a": 0.05},
    "sensor_delay": {"delay_s": 5e-4},
    "resonance": {"f_res_hz": 1500.0, "damping_ratio": 0.08},
    "thermal_drift": {"rate_um_per_s": 0.03, "tau_s": 60.0},
    "sensor_gain_offset": {"gain_error": 0.03, "offset_um": 0.8},
}


def _record(
    truth: str | tuple[str, ...] | None, seed: int = 0, duration_s: float = DURATION_S, load: bool = True
) -> list[Trace]:
    """A self-test recording of the effect ``truth`` (or of several at once) at its :data:`TRUTHS`."""
    cfg = selftest_twin_config()
    if not load:
        cfg = cfg.model_copy(
            update={"load_actuator": cfg.load_actuator.model_copy(update={"enabled": False})}
        )
    names = (truth,) if isinstance(truth, str) else truth or ()
    for n in names:
        cfg = with_effect(cfg, n, TRUTHS[n])
    cfg = cfg.model_copy(update={"seed": 7 + seed})
    rec = synthesize(cfg, excitation(np.random.default_rng(seed), duration_s), RATE_HZ, duration_s)
    f = rec["f_n"] if load else None
    label = "+".join(truth) if isinstance(truth, tuple) else truth
    return [Trace(rec["t_s"], rec["u_v"], rec["x_um"], f, f"synthetic:{label}")]


def _twin(load: bool = True) -> Twin:
    tw = selftest_twin()
    tw.zero_um = replay_zero_um(tw.config) if load else 0.0
    return tw


# The replay of a recorded load is exact but for one thing the plant does and no sampled recording shows:
# its hysteresis sees the load one internal step late, so at a drive step the load overshoots for 20 µs,
# which the load branch's play operator remembers (≈ 0.07 µm at a 60 µm step): the load-coupling fit
# trades some compliance for it.
TOLERANCE = {("load_coupling", "compliance_um_per_kn"): 0.15, ("thermal_drift", "tau_s"): 0.2}
LONGER = {"thermal_drift": 10.0}  # τ shows as the drift's bend, rate·t²/(2τ): 25 nm after 10 s


@pytest.mark.parametrize("name", list(TRUTHS))
def test_each_effect_fit_recovers_its_parameters(name: str) -> None:
    load = name == "load_coupling"  # the others on an unloaded stack: the replay is exact there
    traces = _record(name, load=load, duration_s=LONGER.get(name, DURATION_S))
    tw = _twin(load)
    data = make_dataset(traces, tw.config.internal_step_s, "spline")
    if name == "sensor_gain_offset":
        fit = fit_gain_offset(tw, data, score(tw, data).predictions)
    else:
        fit = fit_effect(name, tw, data)
    for f in EFFECTS[name].fit:
        got, want = fit.params[f.name], TRUTHS[name][f.name]
        rel = TOLERANCE.get((name, f.name), 0.08)
        assert got == pytest.approx(want, rel=rel), f"{name}.{f.name}: {got} vs {want}"
    # and it explains the data down to the sensor's noise (3 nm and 16-bit converters: 3.2 nm)
    assert score(fit.twin, data).heldout_rmse_um < (0.012 if load else 4.5e-3)


def test_split_never_lets_fitting_data_into_a_held_out_score() -> None:
    traces = _record("creep", duration_s=3.0)
    tr = traces[0]
    sp = split_trace(tr)
    assert not np.any(sp.fit & sp.held) and sp.held.mean() == pytest.approx(0.25, abs=0.02)
    tw = _twin()
    data = make_dataset(traces, tw.config.internal_step_s, "spline")
    assert all(np.all(data.splits[0].fit[r]) for r in (data.fit_rows[0], data.search_rows[0]))
    # whatever the held-out readings are, the fits do not move
    spoiled = tr.x_um.copy()
    spoiled[sp.held] += 50.0 * np.sin(np.arange(int(sp.held.sum())))
    data2 = make_dataset(
        [Trace(tr.t_s, tr.u_v, spoiled, tr.f_n, tr.source)], tw.config.internal_step_s, "spline"
    )
    cal1, sol1 = calibrate(tw, data)
    cal2, sol2 = calibrate(tw, data2)
    np.testing.assert_array_equal(sol1.theta, sol2.theta)
    f1, f2 = fit_effect("creep", cal1, data), fit_effect("creep", cal2, data2)
    assert f1.params == f2.params
    # ... and the held-out score does see them
    assert score(cal2, data2).heldout_rmse_um > 10.0 * score(cal1, data).heldout_rmse_um
    # identification with the split's masks ignores the held-out readings too
    opts = FitOptions(kind="pi", deadzones=0, n_operators=8)
    m1 = identify(traces, None, opts, masks=[sp.fit]).model
    m2 = identify([Trace(tr.t_s, tr.u_v, spoiled, tr.f_n)], None, opts, masks=[sp.fit]).model
    np.testing.assert_array_equal(m1.h1.b, m2.h1.b)


def test_a_twin_that_already_holds_the_effect_has_no_structural_gap() -> None:
    traces = _record("creep", duration_s=3.0)
    cfg = with_effect(selftest_twin_config(), "creep", TRUTHS["creep"])
    tw = Twin(quiet(cfg), selftest_twin().base_dir, "rig", "bench with its creep")
    res = diagnose(traces, Options(twin=tw, progress=False)).result
    assert res["in_twin"] == ["creep"]
    assert not res["gap"]["structural_gap_significant"]
    assert res["verdict"]["effects"] == []
    assert res["gap"]["calibrated_rmse_um"] < 1.2 * res["gap"]["noise_floor_um"]


def test_noise_floor_is_the_sensor_noise() -> None:
    traces = _record(None, duration_s=3.0)
    tw = _twin()
    data = make_dataset(traces, tw.config.internal_step_s, "spline")
    s = score(tw, data)
    nf = noise_floor(traces, s.residuals, data.splits)
    # σ 3 nm, 16-bit steps (1.06 nm rms), the replayed load cell's noise through 1/k_s (0.9 nm)
    assert nf.floor_um == pytest.approx(np.sqrt(3e-3**2 + 1.06e-3**2 + 0.9e-3**2), rel=0.1)
    assert s.heldout_rmse_um == pytest.approx(nf.floor_um, rel=0.1)


def test_the_polish_jacobian_is_exact_on_a_linear_residual_and_meets_the_secant_condition() -> None:
    """The polish's Jacobian: forward differences at its start (exact for a linear residual), then
    Broyden's update, which must reproduce the last step's change of the residual (J·Δx = Δr)."""
    from rtloop.diagnose.search import broyden_jacobian

    rng = np.random.default_rng(7)
    a = rng.standard_normal((40, 3))
    b = rng.standard_normal(40)
    jac = broyden_jacobian(lambda v: a @ v + b)
    x0 = np.array([0.2, 0.5, 0.9999])  # the last one steps inward at the upper bound
    np.testing.assert_allclose(jac(x0), a, rtol=0, atol=1e-8)

    def curved(v: np.ndarray) -> np.ndarray:
        return a @ v + 0.5 * (a[:, 0] * v[0] ** 2) + b

    jac = broyden_jacobian(curved)
    j0 = jac(x0)
    x1 = x0 + np.array([0.05, -0.02, -0.1])
    j1 = jac(x1)
    np.testing.assert_allclose(j1 @ (x1 - x0), curved(x1) - curved(x0), rtol=1e-10, atol=1e-12)
    assert not np.allclose(j1, j0)  # it moved towards the curvature it saw
    np.testing.assert_allclose(jac(x1), j1)  # no step: no change


def test_a_search_that_passed_its_gate_says_so_after_a_polish_that_left_the_search_rows_minimum() -> None:
    """The search rows (early samples) and the polish's fitting rows may disagree on where a parameter
    lies (amplifier slew + sensor delay: the held slew is off, so the steps want a shorter delay). Whether
    the candidate is worth the joint polish is judged where the search ended; judged at the polished point
    (as before), the search rows' error there is over the gate, and the joint fit was skipped."""
    from rtloop.diagnose.search import search_unit
    from sim_backends.effects import FitParam

    def fun(v: np.ndarray, search: bool) -> np.ndarray:
        return np.array([10.0 * (v[0] - (0.3 if search else 0.62)), 0.1])  # at least 0.01 µm²

    x, passed = search_unit(fun, [FitParam("p", 0.0, 1.0)], gate=1.0)
    assert passed
    assert float(fun(x, True) @ fun(x, True)) > 1.0  # over the gate on the search rows where it ended
    assert x[0] == pytest.approx(0.62, abs=1e-3)  # the polish went to the fitting rows' minimum
    x, passed = search_unit(fun, [FitParam("p", 0.0, 1.0)], gate=1e-3)
    assert not passed  # a gate under the search rows' least error: not passed, and no polish
    assert x[0] == pytest.approx(0.3, abs=2e-2)
    x, passed = search_unit(fun, [FitParam("p", 0.0, 1.0)], gate=1.0, polish_it=False)
    assert passed  # passed, its polish left to the caller's joint one: the search rows' minimum
    assert x[0] == pytest.approx(0.3, abs=2e-2)
