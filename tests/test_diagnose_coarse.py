"""The candidates' search on the coarse twin (``SEARCH_COARSE`` times the internal step, corrected by what
the coarse base misses of the fine one): it keeps the fine data's rows and floor, runs half the kernel's
steps, finds the minimum the fine twin finds, and shares the recent solutions with the fine twin."""

from __future__ import annotations

import numpy as np
import pytest

from rtloop.diagnose import fit as F
from rtloop.diagnose.dataset import SEARCH_COARSE, make_dataset
from rtloop.diagnose.fit import configured, fit_effect, fit_params, linear_effects_of, searched_coarse, solve
from rtloop.diagnose.memo import forget
from sim_backends.effects import EFFECTS, with_effect
from tests.test_diagnose_fit import DURATION_S, LONGER, TRUTHS, _record, _twin

HOLD = "spline"


def test_the_coarse_data_keeps_the_rows_and_floor_and_halves_the_steps() -> None:
    tw = _twin(load=False)
    data = make_dataset(_record("sensor_delay", load=False, duration_s=1.0), tw.config.internal_step_s, HOLD)
    data.floor_mse = 3.5e-5
    coarse = data.coarse(tw.config.internal_step_s)
    assert coarse is data.coarse(tw.config.internal_step_s)  # built once
    assert coarse.search_rows is data.search_rows and coarse.fit_rows is data.fit_rows
    assert coarse.floor_mse == data.floor_mse
    fine_steps = sum(int(r.counts.sum()) for r in data.replays)
    coarse_steps = sum(int(r.counts.sum()) for r in coarse.replays)
    assert coarse_steps * SEARCH_COARSE == pytest.approx(fine_steps, rel=1e-3)
    for rc, rf in zip(coarse.replays, data.replays, strict=True):
        # the same recorded instants: every sample is picked from both grids at its own time
        np.testing.assert_allclose(rc.t_s[rc.pick], rf.t_s[rf.pick], rtol=0, atol=1e-12)
    # another twin's step gets replays of its own, not the first step's
    other = data.coarse(2.0 * tw.config.internal_step_s)
    assert sum(int(r.counts.sum()) for r in other.replays) * 2 * SEARCH_COARSE == pytest.approx(
        fine_steps, rel=1e-3
    )


@pytest.mark.parametrize("name", ["sensor_delay", "creep", "thermal_drift"])
def test_the_corrected_coarse_search_finds_the_fine_twins_minimum(name: str) -> None:
    """Along one searched parameter, through the truth: the shifted coarse search-row error is least
    where the fine one is, and about the fine error at the base."""
    forget()
    tw = _twin(load=False)
    traces = _record(name, load=False, duration_s=LONGER.get(name, DURATION_S))
    data = make_dataset(traces, tw.config.internal_step_s, "spline")
    slots = [(name, f) for f in fit_params(EFFECTS[name], tw.config, data)]
    linear = linear_effects_of([name])
    fine_base = solve(data, tw.config, tw.model, (), search=True, shape=True)
    coarse_base = solve(data, tw.config, tw.model, (), search=True, shape=True, coarse=True)
    shift = coarse_base.residual - fine_base.residual
    # the shifted coarse base leaves of the fine base's error what lies outside the coarse columns
    at_base = solve(data, tw.config, tw.model, (), search=True, shape=True, coarse=True, shift=shift).sse
    assert at_base <= fine_base.sse * (1 + 1e-9)
    assert at_base == pytest.approx(fine_base.sse, rel=0.02)
    truth = TRUTHS[name]
    first = next(f for _, f in slots if not f.linear)
    values = np.geomspace(0.6, 1.6, 21) * truth[first.name]
    fine, coarse = [], []
    for val in values:
        cfg = configured(tw.config, slots, np.zeros(len(slots)))
        section = getattr(cfg, name).model_copy(update={**truth, first.name: float(val)})
        cfg = cfg.model_copy(update={name: section})
        fine.append(solve(data, cfg, tw.model, linear, search=True, shape=True).sse)
        coarse.append(
            solve(data, cfg, tw.model, linear, search=True, shape=True, coarse=True, shift=shift).sse
        )
    i_fine, i_coarse = int(np.argmin(fine)), int(np.argmin(coarse))
    assert abs(i_fine - i_coarse) <= 1, (values[i_fine], values[i_coarse])
    assert 0 < i_fine < values.size - 1  # a minimum inside the span, not at its edge


def test_coarse_and_fine_solutions_are_kept_side_by_side(monkeypatch: pytest.MonkeyPatch) -> None:
    forget()
    tw = _twin(load=False)
    data = make_dataset(_record("sensor_delay", load=False, duration_s=1.0), tw.config.internal_step_s, HOLD)
    calls: list[int] = []
    real = F._solve
    monkeypatch.setattr(F, "_solve", lambda d, td, s, sh=None: calls.append(1) or real(d, td, s, sh))
    a = solve(data, tw.config, tw.model, (), search=True)
    b = solve(data, tw.config, tw.model, (), search=True, coarse=True)
    again = solve(data, tw.config, tw.model, (), search=True)
    assert len(calls) == 2  # the fine solution survived the coarse one
    np.testing.assert_array_equal(again.residual, a.residual)
    assert not np.array_equal(a.residual, b.residual)  # the coarse twin is another twin


def test_which_candidates_search_on_the_coarse_twin() -> None:
    cfg = _twin(load=False).config
    assert searched_coarse("sensor_delay", cfg) and searched_coarse("creep", cfg)
    assert not searched_coarse("resonance", cfg)  # a narrow basin in frequency (see FINE_SEARCH)
    assert not searched_coarse("load_coupling", cfg)
    beside_mode = with_effect(cfg, "resonance", TRUTHS["resonance"])
    assert searched_coarse("sensor_delay", beside_mode)  # the shift takes up what the coarse mode misses
    beside_load = with_effect(cfg, "load_coupling", TRUTHS["load_coupling"])
    assert not searched_coarse("sensor_delay", beside_load)  # the late load is in every row


def test_a_delay_beside_a_resonance_is_searched_coarse_and_found(monkeypatch: pytest.MonkeyPatch) -> None:
    """A twin that holds the stack's resonance, a recording with a sensor delay too: the delay's search
    runs on the coarse twin, and the fit recovers the delay as the fine search does."""
    forget()
    tw = _twin(load=False)
    tw = tw.with_config(with_effect(tw.config, "resonance", TRUTHS["resonance"]), tw.zero_um, tw.model)
    traces = _record(("resonance", "sensor_delay"), load=False)
    data = make_dataset(traces, tw.config.internal_step_s, HOLD)
    coarse_calls: list[bool] = []
    real = F.solve

    def counting(*a: object, **k: object) -> F.Solution:
        coarse_calls.append(bool(k.get("coarse", False)))
        return real(*a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(F, "solve", counting)
    fit = fit_effect("sensor_delay", tw, data)
    assert any(coarse_calls) and not all(coarse_calls)  # searched coarse, polished and scored fine
    assert fit.params["delay_s"] == pytest.approx(TRUTHS["sensor_delay"]["delay_s"], rel=0.08)
