"""The identification excitation's design and the tracking criterion of ``rtloop tune`` (behaviour, no
timing)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rtloop.app.design import SCORED_HZ, design_excitation, multisine_freqs
from rtloop.app.tune_tracking import TrackingTest, TrackResult, neighbours, rings, tracking_figures
from tests.conftest import CONFIGS, run_cli


def test_the_excitation_stays_inside_the_rig_limits_and_is_not_a_scoring_signal() -> None:
    d = design_excitation(-20.0, 120.0, 0.0, 2e5, 1e-4, -5.0, 95.0, gain_um_per_v=1.05, has_load=True,
                          operating_v=(43.0, 19.0))  # fmt: skip
    t = np.arange(0.0, d.duration_s, 1e-4)
    u = d.sample(t)
    assert u[0] == pytest.approx(0.0) and d.sample(np.array([d.duration_s]))[0] == 0.0  # from/to safe_v
    assert abs(u[-1]) < 0.1
    assert u.min() >= -1e-9 and u.max() <= 0.9 * 95.0 / (1.6 * 1.05) + 1e-9  # inside 90 % of the envelope
    assert np.max(np.abs(np.diff(u))) / 1e-4 <= 0.6 * 2e5  # under the slew limit
    names = [s.name for s in d.segments]
    for part in ("amplitude ladder", "minor loops below", "steps", "swept sine", "multisine",
                 "operating sweep", "operating multisine"):  # fmt: skip
        assert part in names
    assert d.load is not None and d.load["kind"] == "multisine"
    for f in multisine_freqs(0.5, 150.0, 10) + d.load["freqs_hz"]:
        assert all(abs(f - s * m) >= 0.039 * s * m for s in SCORED_HZ for m in (0.5, 1, 2, 3))


def test_the_band_follows_the_loop_rate() -> None:
    slow = design_excitation(-20.0, 120.0, 0.0, 2e5, 1e-3)
    fast = design_excitation(-20.0, 120.0, 0.0, 2e5, 1e-4)
    assert slow.band_hz[1] == pytest.approx(20.0) and fast.band_hz[1] == pytest.approx(150.0)


def test_tracking_figures_split_the_sweep_into_bands() -> None:
    test = TrackingTest(45.0, 20.0, 5.0, 100.0, sweep_s=1.0, settle_s=0.1)
    t = np.arange(0.0, test.duration_s, 1e-4)
    ref = test.reference(t)
    err = 0.01 * (test.frequency(t) / 100.0)  # an error that grows with the sweep's frequency
    merit, worst, above, bands = tracking_figures(t, ref + err, ref, test)
    assert len(bands) == 6 and bands == sorted(bands)
    assert worst == pytest.approx(max(bands)) and merit == pytest.approx(float(np.mean(bands)))
    assert math.isfinite(above)


def test_a_neighbour_that_faults_or_blows_up_rings() -> None:
    nominal = TrackResult({"k": 1.0, "s": 1.0}, True, 0.1, 0.2, 0.05)
    assert rings(TrackResult({"k": 1.2, "s": 1.0}, False), nominal)
    assert rings(TrackResult({"k": 1.2, "s": 1.0}, True, 0.25, 0.3, 0.05), nominal)
    assert rings(TrackResult({"k": 1.2, "s": 1.0}, True, 0.12, 0.3, 0.2), nominal)
    assert not rings(TrackResult({"k": 1.2, "s": 1.0}, True, 0.12, 0.2, 0.06), nominal)
    ns = neighbours({"k": 100.0, "s": 10.0}, ("k", "s"))
    assert {(n["k"], n["s"]) for n in ns} == {(120.0, 10.0), (80.0, 10.0), (100.0, 12.0), (100.0, 8.0),
                                              (120.0, 12.0)}  # fmt: skip
    # with the delay compensation its delay also moves ±30 µs, the gains kept
    p = {"k": 100.0, "s": 10.0, "delay_lag_s": -9e-5}
    ns = neighbours(p, ("k", "s"), [{"delay_lag_s": 3e-5}, {"delay_lag_s": -3e-5}])
    assert len(ns) == 7
    assert {n["delay_lag_s"] for n in ns if (n["k"], n["s"]) == (100.0, 10.0)} == {-6e-5, -1.2e-4}


@pytest.mark.timeout(600)
def test_tune_tracking_chooses_gains_and_checks_their_margin() -> None:
    r = run_cli("tune", str(CONFIGS / "sim.toml"), "--criterion", "tracking", "--k-grid", "1500:3000:1500",
                "--s-grid", "90:90:1", "--lag-grid", "0", "--set", "controller.delay_compensation='none'",
                "--json", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert obj["criterion"] == "tracking" and obj["k"] in (1500.0, 3000.0) and obj["s"] == 90.0
    assert len(obj["margin"]) == 5 and all(m["ok"] for m in obj["margin"])
    assert {m["k"] for m in obj["margin"]} == {obj["k"], 1.2 * obj["k"], 0.8 * obj["k"]}
    assert len(obj["bands_um"]) == 6 and obj["merit_um"] < 1.0
    assert "delay_lag_s" not in obj


@pytest.mark.timeout(600)
def test_with_the_delay_compensation_the_search_also_chooses_its_delay() -> None:
    """Each (k, s) is tried at each low-pass of DELAY_FILTER_GRID_S and delay of DELAY_LAG_COARSE_S, the
    best then at every delay of DELAY_LAG_GRID_S with every filter of DELAY_FILTERS (the two-tick average
    among them), and the margin also moves that delay ±30 µs."""
    from rtloop.app.tune_tracking import (
        DELAY_FILTER_GRID_S,
        DELAY_FILTERS,
        DELAY_LAG_COARSE_S,
        DELAY_LAG_GRID_S,
        tracking_evaluations,
    )

    r = run_cli("tune", str(CONFIGS / "sim.toml"), "--criterion", "tracking", "--k-grid", "4000:4000:1",
                "--s-grid", "480:480:1", "--lag-grid", "0", "--set", "controller.delay_compensation='smith'",
                "--json", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert obj["delay_lag_s"] in DELAY_LAG_GRID_S
    assert (obj["delay_filter_s"], obj["delay_filter_taps"]) in DELAY_FILTERS
    tried = {(r["delay_lag_s"], r["delay_filter_s"], r["delay_filter_taps"]) for r in obj["margin"]}
    assert (obj["delay_lag_s"], obj["delay_filter_s"], obj["delay_filter_taps"]) in tried
    # the grid at each filter, the best at every delay and filter (less the grid's own), the lag, the margin
    n_grid = len(DELAY_LAG_COARSE_S) * len(DELAY_FILTER_GRID_S)
    assert obj["evaluated"] >= n_grid + len(DELAY_LAG_GRID_S) * len(DELAY_FILTERS) - n_grid + 1 + 7
    assert tracking_evaluations(1, 1, 1, smith=True) >= obj["evaluated"] - 1
    assert len(obj["margin"]) == 7 and all(m["ok"] for m in obj["margin"])
    shifted = {round(m["delay_lag_s"] - obj["delay_lag_s"], 9) for m in obj["margin"]}
    assert shifted == {0.0, 3e-5, -3e-5}


def test_a_lag_grid_without_the_tracking_criterion_is_one_line() -> None:
    r = run_cli("tune", str(CONFIGS / "sim.toml"), "--lag-grid", "0", "--json")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--lag-grid" in r.stderr
