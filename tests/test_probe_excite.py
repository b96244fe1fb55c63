"""``rtloop probe`` and ``rtloop excite``: end to end on the simulated rig and through the virtual GCS
controller in another process (TCP), host- and device-timed; the recordings read by identify, evaluate
and diagnose; bad input refused before anything moves (exit 2); an unreachable device (exit 3, one line
naming the transport); a device that stops answering mid-excitation (exit 3, output ramped to safe_v,
the recording readable up to the fault). No timing is asserted."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtloop.runtime.safety import FLAG_FAULT, FLAG_STOPPING
from rtloop.telemetry.recording import read_recording
from rtloop.telemetry.tables import read_trace
from sim_backends.virtual.spawn import spawn_device, stop_device
from tests.conftest import CONFIGS, run_cli

SIM = str(CONFIGS / "sim.toml")
GCS = str(CONFIGS / "rig-gcs.toml")
VIRTUAL = ["--set", "loop.clock='virtual'"]
SINE = ["--excitation", "sine", "--freq-hz", "5", "--amplitude-v", "40", "--offset-v", "45"]


def one_json(r: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert r.stdout.count("\n") == 1, (r.stdout, r.stderr)
    obj: dict[str, Any] = json.loads(r.stdout)
    return obj


def one_line(r: subprocess.CompletedProcess[str]) -> str:
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def gcs() -> Iterator[str]:
    """The virtual GCS controller of rig-gcs.toml in another process; the --set that points the rig at it."""
    proc, info = spawn_device("gcs", "--rig", GCS, "--tcp", "127.0.0.1:0")
    yield f"driver.url={info['url']}"
    stop_device(proc)


# ------------------------------------------------------------------------------- probe
def test_probe_sim_rig(tmp_path: Path) -> None:
    r = run_cli("probe", SIM, "--samples", "50", "--json")
    assert r.returncode == 0, r.stderr
    o = one_json(r)
    assert {"device", "noise_um", "mean_um", "round_trip_us", "max_rate_hz", "limits"} <= set(o)
    assert "simulated plant" in o["device"] and o["kind"] == "sim" and o["samples"] == 50
    assert o["round_trip_us"]["p99"] >= o["round_trip_us"]["p50"] > 0 and o["max_rate_hz"] > 0
    assert o["limits"]["x_in_envelope"] and o["limits"]["envelope_um"] == [-30.0, 140.0]
    assert o["final_u_v"] == 0.0 and o["ok"] and o["mean_n"] is not None  # the sim stack has a load cell


def test_probe_names_the_virtual_gcs_controller(gcs: str) -> None:
    r = run_cli("probe", GCS, "--set", gcs, "--set", "driver.timeout_s=0.5", "--samples", "100", "--json")
    assert r.returncode == 0, r.stderr
    o = one_json(r)
    assert o["device"].startswith("rtloop, virtual GCS 2.0 piezo controller") and o["transport"] == gcs[11:]
    # the rig's load cell on the controller's analog input 2 (TAV?): the 100 N preload and the load stack
    assert o["samples"] + o["lost"] == 100 and 50.0 < o["mean_n"] < 250.0
    assert 0 < o["round_trip_us"]["p50"] <= o["round_trip_us"]["p99"] and o["max_rate_hz"] > 0
    assert abs(o["mean_um"]) < 5.0 and o["noise_um"] >= 0.0


def test_probe_text_and_a_reading_outside_the_envelope() -> None:
    r = run_cli("probe", SIM, "--samples", "20", "--set", "safety.x_min_um=10.0")
    assert r.returncode == 3, r.stderr
    assert "OUTSIDE" in r.stdout and "a run would fault at once" in r.stdout


def test_probe_unreachable_device_is_one_line_exit_3() -> None:
    r = run_cli("probe", GCS, "--set", "driver.url=socket://127.0.0.1:1", "--json")
    assert r.returncode == 3
    line = one_line(r)
    assert "cannot reach the gcs device over socket://127.0.0.1:1" in line
    assert json.loads(r.stdout)["error"]["kind"] == "fault"


@pytest.mark.parametrize(
    ("args", "where"),
    [
        (["--set", "loop.period_s=-1"], "loop.period_s"),
        (["--set", "driver.kind='nope'"], "driver.kind"),
        (["--samples", "1"], "--samples"),
    ],
)
def test_probe_bad_rig_is_exit_2(args: list[str], where: str) -> None:
    r = run_cli("probe", SIM, *args)
    assert r.returncode == 2 and where in one_line(r)


# ------------------------------------------------------------------------------- excite, simulated rig
@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("excite") / "sim.rtlrec"
    r = run_cli(
        "excite", SIM, *VIRTUAL, "--excitation", "multisine", "--freqs-hz", "2,5,11", "--amplitude-v", "40",
        "--offset-v", "45", "--duration", "2", "--out", str(out), "--json",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    o = one_json(r)
    assert o["outcome"] == "ok" and o["timing"] == "host" and o["samples"] == o["ticks"]
    assert o["ticks"] > 20000  # 2 s at 10 kHz, then the ramp to safe_v
    return out


def test_excite_writes_the_standard_recording(sim_recording: Path) -> None:
    rec = read_recording(sim_recording)
    assert {"t_s", "u_v", "x_um", "f_n", "latency_us", "compute_us", "flags"} <= set(rec.columns)
    assert rec.header["meta"]["source"] == "rtloop excite" and rec.header["meta"]["controller"] == "open loop"
    assert rec.summary is not None and rec.summary["outcome"] == "ok"
    u, flags = rec.columns["u_v"], rec.columns["flags"]
    main = u[(flags & FLAG_STOPPING) == 0][10:]  # after the first ticks' slew from safe_v
    assert main.min() >= 5.0 - 0.05 and main.max() <= 85.0 + 0.05  # the multisine's peak, ± its design grid
    assert u[-1] == 0.0 and np.any(flags & FLAG_STOPPING) and not np.any(flags & FLAG_FAULT)  # ramped to safe
    tr = read_trace(sim_recording)
    assert tr.f_n is not None and np.ptp(tr.x_um) > 50.0


def test_identify_evaluate_and_diagnose_read_an_excite_recording(sim_recording: Path, tmp_path: Path) -> None:
    model = tmp_path / "m.json"
    r = run_cli("identify", str(sim_recording), "--window", "0.3:1.4", "--out", str(model), "--json")
    assert r.returncode == 0, r.stderr
    r = run_cli("evaluate", str(model), str(sim_recording), "--window", "1.4:2", "--json")
    assert r.returncode == 0, r.stderr
    assert one_json(r)["nrmse_pct"] < 5.0
    r = run_cli(
        "diagnose", "--real", str(sim_recording), "--twin", "pi", "--effects", "sensor_delay",
        "--workers", "1", "--json", timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert {"gap", "candidates", "verdict"} <= set(one_json(r))


def test_excite_device_timed_on_the_simulated_plant(tmp_path: Path) -> None:
    out = tmp_path / "dt.rtlrec"
    r = run_cli("excite", SIM, *SINE, "--duration", "0.5", "--device-timed", "--rate-hz", "5000", "--out",
                str(out), "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    o = one_json(r)
    assert o["timing"] == "device" and o["rate_hz"] == 5000.0 and o["device_timing"]["oversample"] == 10
    rec = read_recording(out)
    assert rec.header["period_s"] == pytest.approx(2e-4) and rec.header["meta"]["timing"] == "device"
    t, u = rec.columns["t_s"], rec.columns["u_v"]
    np.testing.assert_allclose(np.diff(t), 2e-4)  # the device's grid: no jitter
    main = t < 0.5
    np.testing.assert_allclose(u[main][5:], 45.0 - 40.0 * np.cos(2 * np.pi * 5 * t[main][5:]), atol=1e-9)
    assert u[-1] == 0.0 and np.all(rec.columns["flags"][~main] & FLAG_STOPPING)
    assert read_trace(out).f_n is not None


def test_simulate_is_the_device_timed_playback_of_synthesize(tmp_path: Path) -> None:
    from rtloop.app.simulate import simulate
    from rtloop.config import load_rig
    from rtloop.signals.config import waveform_spec
    from sim_backends.synthetic import synthesize

    spec = waveform_spec({"kind": "chirp", "amplitude_v": 40, "offset_v": 50, "f0_hz": 2, "f1_hz": 80}, "v")
    simulate(SIM, spec, 5000.0, 0.2, tmp_path / "s.csv")
    rig = load_rig(SIM)
    res = synthesize(rig.config.plant, spec.build(rig.base_dir), 5000.0, 0.2, rig.base_dir)
    tr = read_trace(tmp_path / "s.csv")
    for key in ("t_s", "u_v", "x_um", "f_n"):
        np.testing.assert_array_equal(getattr(tr, key), res[key])  # bit for bit


# ------------------------------------------------------------------------------- excite, bad input
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--excitation", "sine", "--amplitude-v", "80", "--offset-v", "50"], "beyond u_max_v = 120"),
        (["--excitation", "sine", "--amplitude-v", "50", "--offset-v", "10"], "beyond u_min_v = -20"),
        (["--excitation", "steps", "--freq-hz", "5"], "slews at 1e+06 V/s"),  # 0 ↔ 100 V in one 0.1 ms tick
        (["--excitation", "sine", "--freq-hz", "8000"], "half the loop rate"),
        (["--excitation", "sine", "--rate-hz", "100"], "--rate-hz"),
    ],
)
def test_excite_outside_the_limits_is_refused_before_anything_moves(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    out = tmp_path / "x.rtlrec"
    r = run_cli("excite", SIM, *VIRTUAL, *args, "--duration", "0.5", "--out", str(out), "--json")
    assert r.returncode == 2
    assert needle in one_line(r) and json.loads(r.stdout)["error"]["kind"] == "bad_input"
    assert not out.exists()  # no recording: the run never started


def test_refusal_comes_before_the_driver_opens(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from rtloop.app.excite import excite
    from rtloop.config import load_rig
    from rtloop.errors import BadInputError
    from rtloop.signals.config import waveform_spec
    from sim_backends.driver import SimDriver

    def never(self: SimDriver) -> None:
        raise AssertionError("the driver was opened")

    monkeypatch.setattr(SimDriver, "open", never)
    spec = waveform_spec({"kind": "sine", "amplitude_v": 100.0, "offset_v": 50.0, "freq_hz": 5.0}, "v")
    for timed in (False, True):
        with pytest.raises(BadInputError, match="refused before anything moved"):
            excite(load_rig(SIM), spec, 0.5, tmp_path / "x.rtlrec", device_timed=timed)


def test_device_timed_needs_a_device_that_can(tmp_path: Path) -> None:
    r = run_cli(
        "excite", str(CONFIGS / "rig-pci1716.toml"), "--set", "driver.backend=emulated", *VIRTUAL, *SINE,
        "--duration", "0.2", "--device-timed", "--out", str(tmp_path / "x.rtlrec"),
    )  # fmt: skip
    assert r.returncode == 2 and "the pci1716 driver cannot time a waveform itself" in one_line(r)


def test_excite_unreachable_device_is_one_line_exit_3(tmp_path: Path) -> None:
    for timed in ([], ["--device-timed"]):
        r = run_cli("excite", GCS, "--set", "driver.url=socket://127.0.0.1:1", *SINE, "--duration", "0.5",
                    *timed, "--out", str(tmp_path / "x.rtlrec"))  # fmt: skip
        assert r.returncode == 3
        assert "cannot reach the gcs device over socket://127.0.0.1:1" in one_line(r)
        assert not (tmp_path / "x.rtlrec").exists()


# ------------------------------------------------------------------------------- excite, faults
def _fault_checks(out: Path, r: subprocess.CompletedProcess[str], fault_at_s: float) -> dict[str, Any]:
    assert r.returncode == 3, r.stderr
    o = one_json(r)
    assert o["outcome"] == "fault" and o["faults"]
    rec = read_recording(out)
    assert not rec.torn and rec.n_ticks == o["samples"] > 0
    t, u, flags = rec.columns["t_s"], rec.columns["u_v"], rec.columns["flags"]
    t_fault = o["faults"][0]["t_s"]
    assert t_fault <= fault_at_s + 0.5 and t[0] < 0.01  # every sample from the start up to the fault,
    assert np.all(flags[t > t_fault] & FLAG_FAULT) and u[-1] == 0.0  # then the ramp to safe_v
    return o


def test_sim_device_that_stops_answering_mid_excitation(tmp_path: Path) -> None:
    out = tmp_path / "f.rtlrec"
    r = run_cli("excite", SIM, *VIRTUAL, *SINE, "--duration", "2", "--set", "driver.inject_timeout_at_s=0.6",
                "--out", str(out), "--json")  # fmt: skip
    o = _fault_checks(out, r, 0.6)
    assert o["faults"][0]["kind"] == "driver_timeout"
    u = read_recording(out).columns["u_v"]
    assert np.all(np.abs(np.diff(u[-60:])) <= 2e5 * 1e-4 + 1e-9)  # a slew-limited ramp, not a jump


def test_daq_card_that_fails_mid_excitation(tmp_path: Path) -> None:
    out = tmp_path / "daq.rtlrec"
    r = run_cli("excite", str(CONFIGS / "rig-pci1716.toml"), "--set", "driver.backend=emulated", *VIRTUAL,
                *SINE, "--duration", "2", "--set", "driver.emulator.fault_at_s=0.5", "--out", str(out),
                "--json")  # fmt: skip
    assert r.returncode == 3, r.stderr
    o = one_json(r)
    assert o["faults"][0]["kind"] == "driver_error" and "comedi" in o["faults"][0]["detail"]
    rec = read_recording(out)
    assert not rec.torn and rec.columns["t_s"][-1] == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize("timed", [False, True])
def test_gcs_controller_that_stops_answering_mid_excitation(tmp_path: Path, timed: bool) -> None:
    # device-timed: muted 1.2 s into the playback itself (the table's upload takes a varying time first)
    mute = ["--mute-at-s", "1.2", "--mute-from", "wgo"] if timed else ["--mute-at-s", "1.5"]
    proc, info = spawn_device("gcs", "--rig", GCS, "--tcp", "127.0.0.1:0", *mute)
    try:
        out = tmp_path / "g.rtlrec"
        mode = ["--device-timed"] if timed else []
        r = run_cli("excite", GCS, "--set", f"driver.url={info['url']}", "--set", "driver.timeout_s=0.1",
                    "--set", "loop.max_consecutive_overruns=0", *SINE, "--duration", "4", *mode,
                    "--out", str(out), "--json")  # fmt: skip
    finally:
        stop_device(proc)
    if not timed:
        o = _fault_checks(out, r, 1.5)
        assert o["faults"][0]["kind"] == "driver_timeout"
        return
    assert r.returncode == 3, r.stderr
    o = one_json(r)
    assert o["faults"][0]["kind"] == "driver_error" and "Timeout" in o["faults"][0]["detail"]
    rec = read_recording(out)  # the recorder's chunks read while it played are kept, up to the fault
    assert not rec.torn and rec.summary is not None and rec.summary["outcome"] == "fault"
    assert rec.summary["stop"]["by"] == "driver_error"
    t, x, u = rec.columns["t_s"], rec.columns["x_um"], rec.columns["u_v"]
    period = rec.header["period_s"]
    assert 0.2 <= t.size * period <= 1.2 + 1e-9  # at least one whole chunk, nothing from after the mute
    assert np.allclose(np.diff(t), period) and np.all(np.isfinite(x))
    assert np.ptp(u) > 20.0 and np.max(np.abs(np.diff(u))) <= 2e5 * period + 1e-9  # played, slew-limited


# ------------------------------------------------------------------------------- excite, GCS over TCP
def test_excite_through_the_virtual_gcs_controller(gcs: str, tmp_path: Path) -> None:
    common = [
        "--set",
        gcs,
        "--set",
        "driver.timeout_s=0.5",
        "--set",
        "loop.max_consecutive_overruns=0",
        *SINE,
    ]  # fmt: skip  (a loaded machine must not end the run on overruns)
    host, dev = tmp_path / "host.rtlrec", tmp_path / "dev.rtlrec"
    # host-timed: 3 s, so that a stall of the VM still leaves enough ticks to fit on (a window of 0.3:1.2 s
    # once kept 214 of its 900 here, four runs in a row over a few bad minutes)
    r = run_cli("excite", GCS, *common, "--duration", "3", "--out", str(host), "--json")
    assert r.returncode == 0, r.stderr
    o = one_json(r)
    assert o["device"].startswith("rtloop, virtual GCS") and o["timing"] == "host" and o["samples"] > 100
    r = run_cli("excite", GCS, *common, "--duration", "1.5", "--device-timed", "--out", str(dev), "--json")
    assert r.returncode == 0, r.stderr
    o = one_json(r)
    info = o["device_timing"]
    assert (
        o["timing"] == "device"
        and info["servo_period_s"] == 1e-4
        and info["record_points_per_table"] == 32768
    )
    rec = read_recording(dev)
    t = rec.columns["t_s"]
    np.testing.assert_allclose(np.diff(t), info["record_table_rate"] * 1e-4)  # the controller's clock
    assert rec.n_ticks == o["samples"] and rec.header["period_s"] == pytest.approx(o["period_s"])
    u, x = rec.columns["u_v"], rec.columns["x_um"]
    assert u[-1] == 0.0 and np.corrcoef(u[:-20], x[20:])[0, 1] > 0.95
    for path, fit, score in ((host, "0.3:2.7", "2.7:3.0"), (dev, "0.3:1.2", "1.2:1.5")):
        model = tmp_path / f"{path.stem}.json"
        r = run_cli("identify", str(path), "--window", fit, "--out", str(model), "--json")
        assert r.returncode == 0, r.stderr
        r = run_cli("evaluate", str(model), str(path), "--window", score, "--json")
        assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("timed", [False, True])
def test_excite_from_python_reports_progress_and_keeps_the_rig(tmp_path: Path, timed: bool) -> None:
    from rtloop.app.excite import excite
    from rtloop.config import load_rig
    from rtloop.signals.config import waveform_spec

    rig = load_rig(SIM, ["loop.clock='virtual'", "loop.duration_s=9.0"])
    spec = waveform_spec({"kind": "sine", "amplitude_v": 30.0, "offset_v": 40.0, "freq_hz": 5.0}, "v")
    calls: list[tuple[float, float]] = []
    result, code = excite(
        rig,
        spec,
        0.4,
        tmp_path / "p.rtlrec",
        device_timed=timed,
        progress=lambda done, total: calls.append((done, total)),
        install_signals=False,
    )
    assert code == 0 and result["ok"] and result["samples"] > 0
    assert calls and calls[-1] == (0.4, 0.4) and all(0 <= d <= t == 0.4 for d, t in calls)
    assert rig.config.loop.duration_s == 9.0  # the caller's rig is untouched
