"""``rtloop simulate``: CSV and native recordings in DESIGN's columns, every excitation, the load signal,
effects switched with ``--set``; bad arguments are one line and exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtloop.cli import main
from rtloop.telemetry.recording import read_recording
from rtloop.telemetry.tables import read_trace
from tests.conftest import CONFIGS, run_cli

RIG = str(CONFIGS / "sim.toml")


def test_simulate_csv_with_load(tmp_path: Path) -> None:
    out = tmp_path / "s.csv"
    r = run_cli(
        "simulate",
        RIG,
        "--excitation",
        "sine",
        "--freq-hz",
        "20",
        "--duration",
        "0.2",
        "--out",
        str(out),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert obj["samples"] == 2000 and obj["format"] == "csv" and obj["load"] is True
    assert obj["columns"] == ["t_s", "u_v", "x_um", "f_n"]
    tr = read_trace(out)
    assert len(tr) == 2000 and tr.f_n is not None and tr.has_load
    np.testing.assert_allclose(tr.t_s, np.arange(2000) / 1e4)
    np.testing.assert_allclose(tr.u_v, 50.0 - 50.0 * np.cos(2 * np.pi * 20 * tr.t_s), atol=1e-9)
    assert 30.0 < np.ptp(tr.x_um) < 120.0  # tens of µm, as the paper's 50 V sine gives


def test_simulate_recording_with_set_and_no_load(tmp_path: Path) -> None:
    out = tmp_path / "s.rtlrec"
    r = run_cli(
        "simulate",
        RIG,
        "--excitation",
        "multisine",
        "--freqs-hz",
        "3,17,41",
        "--duration",
        "0.3",
        "--rate-hz",
        "5000",
        "--load",
        "none",
        "--set",
        "plant.creep.enabled=false",
        "--out",
        str(out),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert "creep" not in obj["effects"] and obj["load"] is False
    rec = read_recording(out)
    assert list(rec.columns) == ["t_s", "u_v", "x_um", "f_n"] and rec.n_ticks == 1500
    assert rec.header["rig"]["plant"]["creep"]["enabled"] is False
    assert rec.header["period_s"] == pytest.approx(2e-4)
    assert np.all(np.isnan(rec.columns["f_n"]))
    tr = read_trace(out)
    assert tr.f_n is None and np.max(np.abs(tr.u_v - 50.0)) == pytest.approx(50.0, rel=0.02)


@pytest.mark.parametrize(
    ("kind", "extra"),
    [
        ("sine", []),
        ("multisine", []),
        ("chirp", ["--f1-hz", "200"]),
        ("triangle", []),
        ("steps", ["--times-s", "0.02,0.06", "--levels-v", "80,20"]),
        ("steps", ["--freq-hz", "10"]),
        ("tv_sine", ["--sweep-s", "0.1"]),
    ],
)
def test_every_excitation(
    tmp_path: Path, kind: str, extra: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{kind}.csv"
    args = ["simulate", RIG, "--excitation", kind, *extra, "--duration", "0.1", "--out", str(out), "--json"]
    assert main(args) == 0
    obj = json.loads(capsys.readouterr().out)
    tr = read_trace(out)
    assert len(tr) == obj["samples"] == 1000
    assert np.all(tr.u_v >= -1e-9) and np.all(tr.u_v <= 100.0 + 1e-9)  # offset 50 ± amplitude 50
    assert np.ptp(tr.u_v) > 20.0 and np.ptp(tr.x_um) > 5.0
    if kind == "steps" and extra[0] == "--times-s":
        assert set(np.unique(tr.u_v)) == {50.0, 80.0, 20.0}


def test_load_signal_option_drives_the_load_actuator(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "l.csv"
    base = ["simulate", RIG, "--excitation", "sine", "--amplitude-v", "0", "--duration", "0.4", "--json"]
    assert main([*base, "--load", "sine", "--load-freq-hz", "10", "--out", str(out)]) == 0
    capsys.readouterr()
    f = read_trace(out).f_n
    assert f is not None
    spec = np.abs(np.fft.rfft(f - f.mean()))
    freqs = np.fft.rfftfreq(f.size, 1e-4)
    assert freqs[np.argmax(spec)] == pytest.approx(10.0, abs=2.6)


@pytest.mark.parametrize(
    ("args", "where"),
    [
        (["--excitation", "sine", "--freq-hz", "-5", "--duration", "1"], "--freq-hz"),
        (["--excitation", "sine", "--freq-hz", "6000", "--duration", "1"], "--rate-hz"),
        (["--excitation", "sine", "--duration", "0"], "--duration"),
        (["--excitation", "sine", "--duration", "1", "--rate-hz", "-1"], "--rate-hz"),
        (["--excitation", "multisine", "--freqs-hz", "3,x", "--duration", "1"], "--freqs-hz"),
        (
            ["--excitation", "steps", "--times-s", "0.5,0.1", "--levels-v", "1,2", "--duration", "1"],
            "--times-s",
        ),
        (
            ["--excitation", "sine", "--duration", "1", "--load", "sine", "--load-freq-hz", "0"],
            "--load-freq-hz",
        ),
        (["--excitation", "square", "--duration", "1"], "--excitation"),
        (
            ["--excitation", "sine", "--duration", "1", "--set", "plant.creep.tau_min_s=0"],
            "plant.creep.tau_min_s",
        ),
    ],
)
def test_bad_arguments_are_one_line_exit_2(tmp_path: Path, args: list[str], where: str) -> None:
    r = run_cli("simulate", RIG, *args, "--out", str(tmp_path / "x.csv"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and where in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_unwritable_output_is_exit_2(tmp_path: Path) -> None:
    r = run_cli(
        "simulate", RIG, "--excitation", "sine", "--duration", "0.01", "--out", str(tmp_path / "no" / "x.csv")
    )
    assert r.returncode == 2 and "cannot write" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_bench_plant_quick_reports_every_figure() -> None:
    r = run_cli("bench", "plant", "--quick", "--json")
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    for k in ("no_effects", "all_effects", "ideal_default"):
        assert obj[f"stream_{k}"]["median_us"] > 0 and obj[f"stream_{k}"]["p99_us"] > 0
    assert obj["batch_all_effects_50khz"]["batch_samples_per_s"] > 0
    assert obj["driver_all_effects"]["median_us"] > 0 and obj["dispatch_floor"]["median_us"] > 0
