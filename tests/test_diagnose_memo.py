"""What the diagnosis keeps between evaluations changes no number: a design pass that reads the amplifier
and hysteresis part from a bank filled for another post chain gives the signals bit for bit, a bank is
kept only for a configuration asked for twice and only for its own replay, and a repeated solve returns
the same solution in arrays of its own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rtloop import signals
from rtloop.diagnose import kernels as DK
from rtloop.diagnose.dataset import make_dataset
from rtloop.diagnose.design import TwinDesign, reference_model
from rtloop.diagnose.fit import solve
from rtloop.diagnose.memo import BANKS, SOLVED, forget
from rtloop.diagnose.replay import replay
from rtloop.diagnose.twin import quiet
from rtloop.identify.fit import FitOptions, identify
from rtloop.telemetry.tables import Trace
from sim_backends.config import CrpiParams, PlantConfig
from sim_backends.effects import with_effect, without_effects
from sim_backends.synthetic import synthesize
from tests.conftest import CONFIGS

DRIVE = signals.MultiSine([15.0, 15.0, 15.0], [3.0, 17.0, 61.0], 50.0)


def _bench() -> PlantConfig:
    from rtloop.config import load_rig

    return quiet(without_effects(load_rig(CONFIGS / "sim.toml").config.plant))


def _trace(cfg: PlantConfig, duration_s: float = 0.3) -> Trace:
    rec = synthesize(cfg, DRIVE, 5000.0, duration_s)
    f = rec["f_n"] if np.all(np.isfinite(rec["f_n"])) else None
    return Trace(rec["t_s"], rec["u_v"], rec["x_um"], f, "synthetic")


def _crpi() -> PlantConfig:
    base = PlantConfig()
    model = identify([_trace(base, 0.4)], None, FitOptions(kind="pi", n_operators=8)).model
    return base.model_copy(update={"hysteresis": CrpiParams(parameters=model.to_dict())})


# post-chain effects at two settings each: the same amplifier and hysteresis, another post chain
POST = {
    "creep": ({"gamma_per_decade": 0.02, "tau_min_s": 0.02, "tau_max_s": 30.0}, {"tau_min_s": 0.2}),
    "sensor_delay": ({"delay_s": 3.1e-4}, {"delay_s": 7.7e-4}),
    "resonance": ({"f_res_hz": 1500.0, "damping_ratio": 0.08}, {"f_res_hz": 2100.0, "damping_ratio": 0.2}),
    "thermal_drift": ({"rate_um_per_s": 0.03, "tau_s": 60.0}, {"rate_um_per_s": 0.1, "tau_s": 20.0}),
}


@pytest.mark.parametrize("family", ["bouc_wen", "crpi"])
@pytest.mark.parametrize("effect", sorted(POST))
def test_a_banked_pass_gives_the_signals_bit_for_bit(family: str, effect: str) -> None:
    base = _bench() if family == "bouc_wen" else _crpi()
    first, change = POST[effect]
    a = with_effect(base, effect, first)
    b = with_effect(base, effect, {**first, **change})
    rep = replay(_trace(a), a.internal_step_s)
    rows = np.arange(0, rep.pick.size, 7)
    model = reference_model(base, Path("."))
    ta, tb = (TwinDesign(c, model, (), shape=family == "bouc_wen") for c in (a, b))
    assert ta.bank_key == tb.bank_key
    forget()
    fresh = tb.signals(rep, rows)  # nothing kept yet: the kernel's own pass
    forget()
    first = ta.signals(rep, rows)
    assert BANKS.values_kept == 0  # asked for once: not worth a bank
    filled = ta.signals(rep, rows)
    assert BANKS.values_kept == (int(rep.counts.sum()) + 1) * ta.layout.n_sig
    assert np.array_equal(filled, first)
    uses = BANKS.uses
    assert np.array_equal(tb.signals(rep, rows), fresh)
    assert BANKS.uses == uses + 1
    # another replay of the same drive is not this one: its bank is its own
    other = replay(_trace(a), a.internal_step_s)
    assert BANKS.lookup(other, ta.bank_key, ta.layout.n_sig)[0] == DK.BANK_OFF
    forget()
    assert BANKS.values_kept == 0


# pre-hysteresis effects the loop's own signals do not depend on: u and h₁ are banked, their columns are not
PRE = {
    "rate_dependence": (
        {"half_width_um_per_kv_s": 0.15, "threshold_v": 5.0, "rate_tau_s": 3e-3},
        {"threshold_v": 9.0},
        {"half_width_um_per_kv_s": 0.4, "rate_tau_s": 1e-3},
    ),
    "load_coupling": (
        {"gain_change_per_kn": -0.2, "compliance_um_per_kn": 5.0, "threshold_n": 8.0},
        {"threshold_n": 3.0},
        {"gain_change_per_kn": 0.1},
    ),
}


@pytest.mark.parametrize("effect", sorted(PRE))
def test_a_loop_bank_serves_a_fit_that_moves_the_rate_or_load_terms(effect: str) -> None:
    base = _bench()
    one, two, three = PRE[effect]
    a, b, c = (with_effect(base, effect, {**one, **p}) for p in ({}, two, three))
    rep = replay(_trace(a), a.internal_step_s)
    rows = np.arange(0, rep.pick.size, 5)
    ta, tb, tc = (TwinDesign(x, None, (), shape=True, load_path=True) for x in (a, b, c))
    assert ta.hyst_key == tb.hyst_key == tc.hyst_key
    assert len({ta.bank_key, tb.bank_key, tc.bank_key}) == 3
    forget()
    fresh = tc.signals(rep, rows)
    forget()
    ta.signals(rep, rows)
    tb.signals(rep, rows)  # the loop asked for twice in a row: its bank is filled
    assert BANKS.values_kept == (int(rep.counts.sum()) + 1) * DK.HYST_WIDTH
    assert np.array_equal(tc.signals(rep, rows), fresh)
    assert BANKS.uses == 1
    crpi = _crpi()
    assert TwinDesign(crpi, reference_model(crpi, Path(".")), ()).hyst_key is None
    forget()


def test_a_pre_hysteresis_change_is_another_bank() -> None:
    base = _bench()
    a = with_effect(base, "amplifier_lowpass", {"bandwidth_hz": 800.0, "damping_ratio": 0.7})
    b = with_effect(base, "amplifier_lowpass", {"bandwidth_hz": 900.0, "damping_ratio": 0.7})
    assert TwinDesign(a, None).bank_key != TwinDesign(b, None).bank_key
    assert TwinDesign(a, None).hyst_key != TwinDesign(b, None).hyst_key


def test_a_repeated_solve_is_the_same_solution_in_its_own_arrays() -> None:
    cfg = with_effect(_bench(), "creep", POST["creep"][0])
    data = make_dataset([_trace(cfg)], cfg.internal_step_s, "spline")
    forget()
    one = solve(data, cfg, None, (), shape=True)
    one.theta[:] = 0.0  # a caller that scribbles on its copy
    one.residual[:] = 0.0
    two = solve(data, cfg, None, (), shape=True)
    forget()
    fresh = solve(data, cfg, None, (), shape=True)
    assert np.array_equal(two.theta, fresh.theta) and np.array_equal(two.residual, fresh.residual)
    assert two.sse == fresh.sse and np.any(two.theta != 0.0)
    assert SOLVED.get(data, ("not", "a", "key")) is None
    forget()
