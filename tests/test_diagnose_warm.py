"""A candidate's search in a later round starts where its fit of the round before ended (``Warm``): one local
search there instead of the grid's, the grid again only when a fit that came down to the polish's gate
before no longer does, and the chain hands each round's fits to the next."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rtloop.diagnose import fit as F
from rtloop.diagnose.dataset import make_dataset
from rtloop.diagnose.fit import Warm, fit_effect
from rtloop.diagnose.memo import forget
from rtloop.diagnose.search import search_unit
from sim_backends.effects import FitParam
from tests.test_diagnose_fit import TRUTHS, _record, _twin

HOLD = "spline"
DELAY = TRUTHS["sensor_delay"]["delay_s"]


def _two_basins(seen: list[float]):  # type: ignore[no-untyped-def]
    """A residual with its deepest minimum at 0.2 and a shallower one at 0.8 (µm), recording each point."""

    def fun(v: np.ndarray, search: bool) -> np.ndarray:
        seen.append(float(v[0]))
        x = float(v[0])
        return np.array([min(4.0 * (x - 0.2) ** 2, 0.05 + 4.0 * (x - 0.8) ** 2), 1e-3])

    return fun


def test_a_warm_search_stays_in_the_basin_it_starts_in_without_the_grid() -> None:
    axis = [FitParam("p", 0.0, 1.0)]
    seen: list[float] = []
    x, _ = search_unit(_two_basins(seen), axis)
    assert x[0] == pytest.approx(0.2, abs=2e-3)  # cold: the grid finds the deepest basin
    grid = np.linspace(0.0, 1.0, 5)
    assert all(any(abs(s - g) < 1e-12 for s in seen) for g in grid)
    seen.clear()
    x, _ = search_unit(_two_basins(seen), axis, start=np.array([0.75]))
    assert x[0] == pytest.approx(0.8, abs=2e-3)  # warm: the start's own basin
    assert not any(abs(s - g) < 1e-12 for s in seen for g in (0.0, 0.25, 0.5, 1.0))  # no grid point
    assert len(seen) < 20


@pytest.fixture(scope="module")
def delay_data():  # type: ignore[no-untyped-def]
    forget()
    tw = _twin(load=False)
    return tw, make_dataset(_record("sensor_delay", load=False), tw.config.internal_step_s, HOLD)


def _counted(monkeypatch: pytest.MonkeyPatch, name: str = "solve") -> list[int]:
    """The calls of ``rtloop.diagnose.fit``'s ``name``, one entry each."""
    calls: list[int] = []
    real = getattr(F, name)

    def counting(*a: object, **k: object) -> object:
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(F, name, counting)
    return calls


def test_a_warm_fit_finds_what_the_grid_finds_in_fewer_solves(delay_data, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    tw, data = delay_data
    calls = _counted(monkeypatch)
    cold = fit_effect("sensor_delay", tw, data)
    n_cold = len(calls)
    calls.clear()
    warm = fit_effect("sensor_delay", tw, data, warm=Warm({"delay_s": 1.3 * DELAY}, True))
    assert cold.promising and warm.promising
    assert cold.params["delay_s"] == pytest.approx(DELAY, rel=0.08)
    assert warm.params["delay_s"] == pytest.approx(cold.params["delay_s"], rel=0.02)
    assert len(calls) < n_cold
    assert warm.warm == Warm(warm.params, True)  # what the next round starts from


def test_a_promising_start_whose_basin_is_gone_searches_the_grid_again(delay_data) -> None:  # type: ignore[no-untyped-def]
    tw, data = delay_data
    far = Warm({"delay_s": 40.0 * DELAY}, True)  # a basin that held some other effect the round before
    fit = fit_effect("sensor_delay", tw, data, warm=far)
    assert fit.promising
    assert fit.params["delay_s"] == pytest.approx(DELAY, rel=0.08)


def test_an_unpromising_start_is_not_searched_afresh(delay_data, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """An effect that explained little the round before, started far off, stays a local search: the cost
    the warm start saves is the grid of the many candidates that explain nothing."""
    tw, data = delay_data
    calls = _counted(monkeypatch)
    fit = fit_effect("sensor_delay", tw, data, warm=Warm({"delay_s": 40.0 * DELAY}, False))
    assert not fit.promising
    assert len(calls) < 20


def test_a_refit_of_a_complete_fit_stops_after_one_pass(delay_data, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A first pass that lowers the error by less than ``REFIT_GAIN`` finds the effect complete: no second."""
    tw, data = delay_data
    cold = fit_effect("sensor_delay", tw, data)
    polished = _counted(monkeypatch, "polish")
    _, sse = F.refit_effects(cold.twin, ["sensor_delay"], data)
    assert len(polished) == 1
    assert sse <= cold.sse * (1.0 + 1e-9)


def test_a_refit_far_from_its_minimum_goes_on_while_a_pass_lowers_the_error(delay_data, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    tw, data = delay_data
    cold = fit_effect("sensor_delay", tw, data)
    cfg = cold.twin.config
    late = cfg.sensor_delay.model_copy(update={"delay_s": 1.3 * DELAY})
    off = cfg.model_copy(update={"sensor_delay": late})
    far = dataclasses.replace(cold.twin, config=off)
    polished = _counted(monkeypatch, "polish")
    refitted, sse = F.refit_effects(far, ["sensor_delay"], data)
    assert F.is_bouc_wen(cfg) and len(polished) >= 2  # the first pass lowered it by far more than 1 %
    assert refitted.config.sensor_delay.delay_s == pytest.approx(DELAY, rel=0.08)
    assert sse <= cold.sse * 1.01


def test_a_round_dispatches_the_tasks_that_took_longest_the_round_before_first() -> None:
    from rtloop.diagnose.tasks import COST_RANK, dispatch_order

    names = ["sensor_delay", "resonance", "creep", "thermal_drift"]
    assert dispatch_order(names, {}) == sorted(names, key=COST_RANK.index)  # round 1: the static rank
    timed = {n: Warm({}, True, s) for n, s in zip(names, (1.0, 25.0, 3.0, 2.0), strict=True)}
    assert dispatch_order(names, timed) == ["resonance", "creep", "thermal_drift", "sensor_delay"]
    del timed["sensor_delay"]  # not timed before: first, its cost unknown
    assert dispatch_order(names, timed)[0] == "sensor_delay"
