"""Identification (11), (12), SDBP/L-BFGS; model files; `rtloop identify` / `rtloop evaluate`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtloop.errors import BadInputError
from rtloop.hysteresis import DeadZoneOutput, HysteresisModel, RateDependentPI
from rtloop.identify.fit import FitOptions, identify, score
from rtloop.identify.modelfile import load_model, save_model
from rtloop.identify.network import train_coupling
from rtloop.identify.thresholds import thresholds
from rtloop.telemetry.recording import RecordingWriter
from rtloop.telemetry.tables import Trace, read_trace, write_csv
from tests.conftest import REAL_CSV, run_cli


def _trace(t: np.ndarray, u: np.ndarray, x: np.ndarray, f: np.ndarray | None = None) -> Trace:
    return Trace(t, u, x, f, source="synthetic")


def _multi_freq(duration: float = 4.0, fs: float = 5000.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0, duration, 1 / fs)
    u = 50 + 45 * np.sin(2 * np.pi * 2 * t) * np.sin(2 * np.pi * 0.25 * t) + 5 * np.sin(2 * np.pi * 40 * t)
    return t, u


# ------------------------------------------------------------------------------------------ (11)
def test_thresholds_eq_11_unipolar_and_bipolar() -> None:
    u = np.linspace(0.0, 100.0, 50)  # starts at u_min: exactly (11)
    np.testing.assert_allclose(thresholds(u, 4), [0.0, 25.0, 50.0, 75.0])
    v = 150 * np.sin(np.linspace(0, 6.5 * np.pi, 501))  # swings ±150 V about its start at 0 V
    np.testing.assert_allclose(thresholds(v, 5), np.arange(5) / 5 * 150.0, rtol=1e-6)


# ------------------------------------------------------------------------------------------ (12)
def test_recovers_known_pi_weights_exactly_without_noise() -> None:
    t, u = _multi_freq()
    n = 8
    r = thresholds(u, n)
    w = np.array([0.25, 0.04, 0.03, 0.05, 0.02, 0.01, 0.015, 0.005])
    truth = HysteresisModel("pi", RateDependentPI.classical(r, w, center=float(u[0])), offset_um=-1.2)
    x = truth.simulate(t, u)
    res = identify([_trace(t, u, x)], None, FitOptions(kind="pi", n_operators=n, deadzones=0))
    np.testing.assert_allclose(res.model.h1.b, w, rtol=1e-5, atol=1e-7)
    assert res.model.offset_um == pytest.approx(-1.2, abs=1e-5)


def test_recovers_rate_dependent_weights_with_noise() -> None:
    t, u = _multi_freq(6.0)
    n = 6
    r = thresholds(u, n)
    b = np.array([0.25, 0.05, 0.04, 0.03, 0.02, 0.01])
    k = np.array([2e-5, 1e-5, 0.0, -5e-6, 0.0, 0.0])
    rate = (-2e4, 2e4)
    truth = HysteresisModel("rdpi", RateDependentPI(r, b, k, float(u[0]), 5e-4, rate))
    x = truth.simulate(t, u) + np.random.default_rng(0).normal(0, 0.01, t.size)
    res = identify([_trace(t, u, x)], None, FitOptions(kind="rdpi", n_operators=n, deadzones=0))
    np.testing.assert_allclose(res.model.h1.b, b, atol=3e-3)  # within 3 nm/V
    np.testing.assert_allclose(res.model.h1.k, k, atol=3e-6)
    assert res.metrics["rmse_um"] < 0.0105  # the noise floor, not more


def test_recovers_asymmetric_output_operator() -> None:
    t, u = _multi_freq()
    r = thresholds(u, 10)
    w = np.r_[0.25, np.full(9, 0.02)]
    S = DeadZoneOutput(np.array([-4.0, 6.0, 14.0]), np.array([0.8, 1.0, 1.15, 1.35]))
    truth = HysteresisModel("pi", RateDependentPI.classical(r, w, float(u[0])), S)
    x = truth.simulate(t, u)
    sym = identify([_trace(t, u, x)], None, FitOptions(kind="pi", n_operators=10, deadzones=0))
    asym = identify([_trace(t, u, x)], None, FitOptions(kind="pi", n_operators=10, deadzones=6))
    assert asym.metrics["rmse_um"] < 0.2 * sym.metrics["rmse_um"]


def test_load_branch_h2_from_load_data() -> None:
    t = np.arange(0, 4, 2e-4)
    u = 50 + 40 * np.sin(2 * np.pi * 3 * t)
    f = 30 * np.sin(2 * np.pi * 1.7 * t) * (1 + 0.5 * np.sin(2 * np.pi * 0.3 * t))
    r1, r2 = thresholds(u, 6), thresholds(f, 4)
    h1 = RateDependentPI.classical(r1, [0.25, 0.05, 0.04, 0.03, 0.02, 0.01], float(u[0]))
    c = np.array([-0.02, -0.005, -0.004, -0.002])
    h2 = RateDependentPI(r2, c, np.zeros(4), float(f[0]), 5e-4, (-1e3, 1e3))
    truth = HysteresisModel("crpi", h1, h2=h2)
    x = truth.simulate(t, u, f)
    res = identify(
        [_trace(t, u, x, f)],
        None,
        FitOptions(kind="crpi", n_operators=6, n_load_operators=4, deadzones=0, hidden=0),
    )
    assert res.model.h2 is not None
    np.testing.assert_allclose(res.model.h2.b, c, atol=2e-4)


@pytest.mark.parametrize("method", ["lbfgs", "sdbp"])
def test_network_training_is_seeded_and_learns(method: str) -> None:
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 100, 3000)
    f = rng.uniform(-40, 40, 3000)
    target = 0.2 * np.tanh((u - 50) / 30) * np.tanh(f / 20)  # a cross-coupling term
    a = train_coupling(u, f, target, hidden=6, method=method, seed=3, max_iter=150)  # type: ignore[arg-type]
    b = train_coupling(u, f, target, hidden=6, method=method, seed=3, max_iter=150)  # type: ignore[arg-type]
    np.testing.assert_array_equal(a.theta(), b.theta())
    err = np.sqrt(np.mean((a(u, f) - target) ** 2))
    assert err < 0.35 * np.std(target)


def test_crpi_with_network_beats_without_on_coupled_data() -> None:
    t = np.arange(0, 3, 2e-4)
    u = 50 + 40 * np.sin(2 * np.pi * 4 * t)
    f = 30 * np.sin(2 * np.pi * 1.3 * t)
    r1 = thresholds(u, 6)
    h1 = RateDependentPI.classical(r1, [0.25, 0.05, 0.04, 0.03, 0.02, 0.01], float(u[0]))
    x = HysteresisModel("pi", h1).simulate(t, u) + 0.3 * np.tanh((u - 50) / 25) * np.tanh(f / 15)
    tr = _trace(t, u, x, f)
    plain = identify([tr], None, FitOptions(kind="crpi", n_operators=6, deadzones=0, hidden=0))
    net = identify(
        [tr], None, FitOptions(kind="crpi", n_operators=6, deadzones=0, hidden=8, network_iterations=150)
    )
    assert net.metrics["rmse_um"] < 0.5 * plain.metrics["rmse_um"]


def test_identification_keeps_the_model_invertible() -> None:
    """Noisy data with a nearly flat branch: bounded least squares keeps every W_i > 0."""
    t, u = _multi_freq()
    x = 0.02 * (u - 50) + np.random.default_rng(1).normal(0, 0.3, t.size)
    res = identify([_trace(t, u, x)], None, FitOptions(kind="rdpi", n_operators=12))
    res.model.check_invertible()
    for rate in res.model.h1.rate_range:
        assert np.all(np.cumsum(res.model.h1.weights(rate)) > 0)


def test_a_minimum_slope_fraction_bounds_every_branch_slope_and_so_the_inverse_gain() -> None:
    """``min_slope_fraction``: every cumulative weight W_i (a branch's slope after passing threshold i) is
    at least that fraction of the record's mean slope, where the default only keeps it positive; on data
    that moves the upper operators little and noisily, the default lets some W_i sink toward zero (a
    plateau the inverse crosses with a jump in u), the bound does not, and the fit barely changes."""
    t, u = _multi_freq()
    rng = np.random.default_rng(3)
    x = 0.9 * (u - 50) + 0.002 * (u - 50) ** 2 + rng.normal(0, 0.5, t.size)
    mean_slope = float(np.ptp(x) / np.ptp(u))
    opts = {"kind": "pi", "n_operators": 24, "deadzones": 0}
    loose = identify([_trace(t, u, x)], None, FitOptions(**opts))
    bound = identify([_trace(t, u, x)], None, FitOptions(**opts, min_slope_fraction=0.75))
    w_loose, w_bound = np.cumsum(loose.model.h1.b), np.cumsum(bound.model.h1.b)
    assert np.min(w_bound) >= 0.75 * mean_slope * (1 - 1e-9)
    assert np.min(w_loose) < 0.75 * mean_slope  # the bound is active on this record
    assert bound.metrics["rmse_um"] < 1.05 * loose.metrics["rmse_um"]
    bound.model.check_invertible()


# ------------------------------------------------------------------------------------------ real data
def test_real_data_fitted_then_scored_on_a_later_window() -> None:
    """Target of issue 2: fit on steady loops 4–7 s, score on 7–10 s it never saw: NRMSE ≤ 0.18 %
    (the published SINDy model: 0.233 % fitted and scored on one window; noise floor about 0.12 %)."""
    tr = read_trace(REAL_CSV)
    res = identify([tr], (4.0, 7.0))
    held = score(res.model, [tr], (7.0, 10.0))
    assert held["nrmse_pct"] <= 0.18
    assert held["n_samples"] == 15000


# ------------------------------------------------------------------------------------------ model files
def test_model_file_round_trip_exact(tmp_path: Path) -> None:
    t = np.arange(0, 3, 2e-4)
    u = 50 + 40 * np.sin(2 * np.pi * 4 * t)
    f = 30 * np.sin(2 * np.pi * 1.3 * t)
    x = 0.3 * u - 0.01 * f + 0.05 * np.sin(u / 10)
    res = identify([_trace(t, u, x, f)], None, FitOptions(kind="crpi", n_operators=6, hidden=4))
    p = tmp_path / "m.json"
    save_model(p, res.model, {"metrics": dict(res.metrics)})
    back = load_model(p)
    assert back.to_dict() == res.model.to_dict()
    np.testing.assert_array_equal(back.simulate(t, u, f), res.model.simulate(t, u, f))
    save_model(tmp_path / "m2.json", back)
    assert json.loads((tmp_path / "m2.json").read_text())["params"] == json.loads(p.read_text())["params"]


@pytest.mark.parametrize(
    ("content", "field"),
    [
        ("not json {", "line 1"),
        ('{"format": "something-else"}', "format"),
        ('{"format": "rtloop-model", "format_version": 99, "kind": "pi", "params": {}}', "format_version"),
        ('{"format": "rtloop-model", "format_version": 1, "kind": "xx", "params": {}}', "kind"),
        (
            '{"format": "rtloop-model", "format_version": 1, "kind": "pi", "params": {"kind": "pi"}}',
            "params.h1",
        ),
    ],
)
def test_bad_model_files(tmp_path: Path, content: str, field: str) -> None:
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(BadInputError) as ei:
        load_model(p)
    assert str(p) in str(ei.value) and field in str(ei.value)


# ------------------------------------------------------------------------------------------ CLI
def test_cli_identify_then_evaluate_json(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    r = run_cli(
        "identify",
        str(REAL_CSV),
        "--model",
        "pi",
        "--operators",
        "12",
        "--window",
        "4:7",
        "--out",
        str(out),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert obj["model"] == "pi" and obj["n_operators"] == 12
    doc = json.loads(out.read_text())
    assert doc["fit"]["data"][0]["sha256"] == read_trace(REAL_CSV).digest()
    assert doc["fit"]["window_s"] == [4.0, 7.0]
    r = run_cli("evaluate", str(out), str(REAL_CSV), "--window", "7:10", "--json")
    assert r.returncode == 0, r.stderr
    ev = json.loads(r.stdout)
    for key in ("rmse_um", "mean_abs_um", "max_abs_um", "nrmse_pct", "n_samples"):
        assert key in ev
    assert ev["n_samples"] == 15000 and 0 < ev["nrmse_pct"] < 0.3


def test_identify_from_native_recording_on_a_window(tmp_path: Path) -> None:
    t, u = _multi_freq(3.0)
    r = thresholds(u, 6)
    truth = HysteresisModel(
        "pi", RateDependentPI.classical(r, [0.25, 0.05, 0.04, 0.03, 0.02, 0.01], float(u[0]))
    )
    x = truth.simulate(t, u)
    rec = tmp_path / "run.rtrec"
    with RecordingWriter(rec, {"t_s": "<f8", "u_v": "<f8", "x_um": "<f8", "f_n": "<f8"}) as w:
        for s in range(0, t.size, 1000):
            w.write_block(
                {
                    "t_s": t[s : s + 1000],
                    "u_v": u[s : s + 1000],
                    "x_um": x[s : s + 1000],
                    "f_n": np.full(min(1000, t.size - s), np.nan),
                }
            )
    out = tmp_path / "m.json"
    res = run_cli(
        "identify",
        str(rec),
        "--model",
        "pi",
        "--operators",
        "6",
        "--deadzones",
        "0",
        "--window",
        "1:3",
        "--out",
        str(out),
        "--json",
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["metrics"]["rmse_um"] < 1e-6


def _bad_csv(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("t_s,u_v\n0,1\n", "missing column 'x_um'"),
        ("t_s,u_v,x_um\n0,0,0\n0.1,1,1\n0.1,2,2\n", "line 4"),
        ("t_s,u_v,x_um\n0,0,0\n0.1,nan,1\n0.2,2,2\n", "line 3"),
        ("t_s,u_v,x_um\n0,0,0\n0.1,abc,1\n", "line 3"),
        ("", "empty file"),
    ],
)
def test_cli_bad_data_exit_2_one_line(tmp_path: Path, text: str, needle: str) -> None:
    p = _bad_csv(tmp_path, "bad.csv", text)
    r = run_cli("identify", str(p), "--out", str(tmp_path / "m.json"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(p) in lines[0] and needle in lines[0]


def test_cli_empty_window_and_missing_load_and_bad_model(tmp_path: Path) -> None:
    r = run_cli("identify", str(REAL_CSV), "--window", "20:30", "--out", str(tmp_path / "m.json"))
    assert r.returncode == 2 and "window" in r.stderr and str(REAL_CSV) in r.stderr
    r = run_cli("identify", str(REAL_CSV), "--model", "crpi", "--out", str(tmp_path / "m.json"))
    assert r.returncode == 2 and "f_n" in r.stderr
    bad = _bad_csv(tmp_path, "m.json", "{ truncated")
    r = run_cli("evaluate", str(bad), str(REAL_CSV))
    assert r.returncode == 2 and str(bad) in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("evaluate", str(tmp_path / "none.json"), str(REAL_CSV))
    assert r.returncode == 2 and "no such model file" in r.stderr
    r = run_cli("identify", str(REAL_CSV), "--window", "7", "--out", str(tmp_path / "m.json"))
    assert r.returncode == 2 and "T0:T1" in r.stderr


def test_default_model_choice_is_reported(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    t, u = _multi_freq(3.0)
    r = thresholds(u, 6)
    truth = HysteresisModel(
        "rdpi",
        RateDependentPI(
            r, [0.25, 0.05, 0.04, 0.03, 0.02, 0.01], [4e-5, 2e-5, 0, 0, 0, 0], float(u[0]), 5e-4, (-3e4, 3e4)
        ),
    )
    csv = tmp_path / "d.csv"
    write_csv(csv, {"t_s": t, "u_v": u, "x_um": truth.simulate(t, u)})
    res = run_cli("identify", str(csv), "--operators", "6", "--out", str(out), "--json")
    assert res.returncode == 0, res.stderr
    obj = json.loads(res.stdout)
    assert obj["model"] == "rdpi" and obj["selection"]["chosen"] == "rdpi"


def test_input_delay_is_found_and_applied() -> None:
    """A rig that answers 0.6 ms late: --delay-s auto finds the delay to the sample and the model scores
    far better with it than without."""
    t, u = _multi_freq(3.0)
    r = thresholds(u, 8)
    w = np.r_[0.25, np.full(7, 0.02)]
    truth = HysteresisModel("pi", RateDependentPI.classical(r, w, float(u[0])), input_delay_s=6e-4)
    x = truth.simulate(t, u)
    tr = _trace(t, u, x)
    plain = identify([tr], None, FitOptions(kind="pi", n_operators=8, deadzones=0))
    found = identify([tr], None, FitOptions(kind="pi", n_operators=8, deadzones=0, input_delay_s=None))
    assert found.model.input_delay_s == pytest.approx(6e-4, abs=1e-9)
    assert found.metrics["rmse_um"] < 1e-6 < 0.01 < plain.metrics["rmse_um"]
    back = HysteresisModel.from_dict(found.model.to_dict())
    assert back.input_delay_s == found.model.input_delay_s


# ------------------------------------------------------------------------------------ initial state
def test_initial_state_auto_recovers_the_memory_and_unbiased_weights() -> None:
    """A recording that starts mid-history (the stack was driven to 95 V, then −10 V, then left at 0 V): the
    virgin fit is biased, the fit with ``initial_state = "auto"`` finds the memory and the weights."""
    t = np.arange(0, 3.0, 2e-4)
    u = np.where(t < 0.5, 0.0, 40.0 - 40.0 * np.cos(2 * np.pi * 1.5 * (t - 0.5)))  # 0 … 80 V from rest
    n = 8
    r = thresholds(u, n)
    w = np.array([0.3, 0.06, 0.05, 0.04, 0.03, 0.02, 0.01, 0.01])
    truth = HysteresisModel("pi", RateDependentPI.classical(r, w, center=0.0))
    x = truth.simulate(t, u, None, (95.0, -10.0))
    assert abs(x[0] - truth.simulate(t, u)[0]) > 1.0  # the memory shows at rest
    tr = _trace(t, u, x)
    opts = FitOptions(kind="pi", n_operators=n, deadzones=0)
    virgin = identify([tr], None, opts)
    auto = identify([tr], None, FitOptions(**{**opts.__dict__, "initial_state": "auto"}))
    assert virgin.initial_turns_v == [None]
    (first, last) = auto.initial_turns_v[0] or (0.0, 0.0)
    # the last reversal at −10 V shows until the first rise wipes it; the 95 V peak lies beyond the 80 V
    # the recording reaches, where a play operator's memory and its weight trade off (r ≥ 40 V)
    assert last == pytest.approx(-10.0, abs=0.5) and first >= 60.0
    np.testing.assert_allclose(auto.model.h1.b[:4], w[:4], rtol=1e-3)
    assert np.max(np.abs(virgin.model.h1.b[:4] - w[:4])) > 1e-3  # 3 % off on the second
    assert auto.metrics["rmse_um"] < 1e-3 < 0.1 * virgin.metrics["rmse_um"]
    assert score(auto.model, [tr], None, None, auto.initial_turns_v)["rmse_um"] < 1e-3


def test_cli_identify_initial_state_is_kept_for_its_recording(tmp_path: Path) -> None:
    """``--initial-state auto`` writes each recording's memory into the model file; ``evaluate`` starts that
    recording (same hash) from it and any other recording virgin."""
    data = tmp_path / "real.csv"
    tr = read_trace(REAL_CSV)
    write_csv(data, {"t_s": tr.t_s, "u_v": tr.u_v, "x_um": tr.x_um})
    out = tmp_path / "m.json"
    r = run_cli("identify", str(data), "--model", "pi", "--deadzones", "0", "--window", "0:7",
                "--initial-state", "auto", "--out", str(out), "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    mem = json.loads(r.stdout)["initial_state"][0]
    # the stack rests at −1.68 µm while its steady loops cross 0 V at about ±2.9 µm around −0.07 µm: it was
    # last driven down, then came back up to rest (tests/data/README.md)
    assert mem["first_turn_v"] < -100.0 and mem["remanence_um"] == pytest.approx(-1.6, abs=0.3)
    doc = json.loads(out.read_text())
    assert mem["path"] == str(data)
    assert doc["fit"]["data"][0]["initial_state"] == {k: v for k, v in mem.items() if k != "path"}
    r = run_cli("evaluate", str(out), str(data), "--window", "7:10", "--json")
    ev = json.loads(r.stdout)
    assert ev["initial_state_from_model_file"] == [str(data)] and ev["rmse_um"] < 0.1
    shifted = tmp_path / "other.csv"
    write_csv(shifted, {"t_s": tr.t_s, "u_v": tr.u_v, "x_um": tr.x_um + 0.001})
    ev2 = json.loads(run_cli("evaluate", str(out), str(shifted), "--window", "7:10", "--json").stdout)
    assert "initial_state_from_model_file" not in ev2
