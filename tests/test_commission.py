"""``rtloop commission``: end to end on the simulated rig and through the emulated PCI-1716 (short
versions), resumable stages, bad input in one line, an interrupted commissioning (behaviour, never timing)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from tests.conftest import CONFIGS, ROOT, run_cli

STAGES = ["probe", "excite", "identify", "diagnose", "tune", "verify", "write"]


def _check_outputs(out: Path) -> dict[str, object]:
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] and summary["stages_done"] == STAGES
    for name in ("model.json", "rig.toml", "report.html", "summary.json", "state.json"):
        assert (out / name).is_file(), name
    text = (out / "rig.toml").read_text()
    tree = tomllib.loads(text)
    ctrl = tree["controller"]
    assert ctrl["kind"] == "mrac" and ctrl["model"] == "model.json"
    assert ctrl["reference_model"]["kind"] == "trajectory"
    assert ctrl["k"] == summary["gains"]["k"] and ctrl["s"] == summary["gains"]["s"]  # type: ignore[index]
    assert "tune --criterion tracking" in text  # each value says where it came from
    # the identification excitation holds no fixed-frequency sine and no load locked to the drive
    state = json.loads((out / "state.json").read_text())
    names = [s["name"] for s in state["stages"]["excite"]["design"]["segments"]]
    assert {"amplitude ladder", "steps", "swept sine", "multisine"} <= set(names)
    return summary


@pytest.mark.timeout(900)
def test_commission_the_simulated_rig_end_to_end_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "c"
    # --out relative to the working directory, not to the rig file's folder (the excitation tables the
    # stages write there are played back by path)
    r = run_cli(
        "commission", str(CONFIGS / "sim.toml"), "--out", "c", "--quick", "--json", timeout=900, cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["out"] == str(out.resolve())
    summary = json.loads(r.stdout)
    _check_outputs(out)
    assert summary["model_kind"] in ("pi", "rdpi", "crpi")
    # closed-loop verification across the band, none at the paper's four frequencies
    freqs = [row["freq_hz"] for row in summary["verify"]]
    assert len(freqs) >= 3 and not {5.0, 20.0, 50.0, 100.0} & set(freqs)
    # every delay-compensation setting the search chose is in the written rig, the two-tick average too
    written = tomllib.loads((out / "rig.toml").read_text(encoding="utf-8"))["controller"]
    tuned = json.loads((out / "state.json").read_text())["stages"]["tune"]["params"]
    for key in ("delay_lag_s", "delay_filter_s", "delay_filter_taps"):
        assert written[key] == tuned[key], key
    assert written["delay_filter_taps"] in (1, 2)
    # verification ran the band with and without the repetitive correction; the rig has it when kept
    ver = json.loads((out / "state.json").read_text())["stages"]["verify"]
    assert len(ver["rows_repetitive"]) == len(ver["rows_without_repetitive"]) == len(freqs)
    assert summary["repetitive"] == ver["repetitive"]
    assert written.get("repetitive", "off") == ("reference" if ver["repetitive"] else "off")
    chosen = ver["rows_repetitive"] if ver["repetitive"] else ver["rows_without_repetitive"]
    assert [r["rmse_um"] for r in summary["verify"]] == [r["rmse_um"] for r in chosen]
    # identified with every branch slope bounded below (a well-conditioned inverse)
    fit = json.loads((out / "model.json").read_text())["fit"]
    assert fit["options"]["min_slope_fraction"] == 0.25
    # the commissioned rig runs the MRAC
    run = run_cli(
        "run", str(out / "rig.toml"), "--duration", "0.3", "--set", "loop.clock='virtual'", "--json"
    )
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["controller"] == "mrac"
    # a later stage resumes from the finished ones on disk
    before = (out / "state.json").read_text()
    again = run_cli("commission", str(CONFIGS / "sim.toml"), "--out", str(out), "--quick", "--from", "write",
                    "--json")  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["stages_done"] == STAGES
    assert (
        json.loads(before)["stages"]["tune"] == json.loads((out / "state.json").read_text())["stages"]["tune"]
    )


@pytest.mark.timeout(900)
def test_commission_through_the_emulated_pci1716(tmp_path: Path) -> None:
    out = tmp_path / "daq"
    r = run_cli(
        "commission",
        str(CONFIGS / "rig-pci1716.toml"),
        "--out",
        str(out),
        "--quick",
        "--set",
        "driver.backend='emulated'",
        "--set",
        "loop.clock='virtual'",
        "--json",
        timeout=900,
    )
    assert r.returncode == 0, r.stderr
    summary = _check_outputs(out)
    state = json.loads((out / "state.json").read_text())
    assert state["stages"]["excite"]["timing"].startswith("host")  # played through the driver
    assert state["stages"]["verify"]["device"] == "pci1716"
    assert summary["verify"]
    tree = tomllib.loads((out / "rig.toml").read_text())
    assert tree["driver"]["kind"] == "pci1716" and tree["driver"]["backend"] == "emulated"


@pytest.mark.parametrize(
    ("args", "where"),
    [
        (["nope.toml", "--out", "OUT"], "nope.toml"),
        ([str(CONFIGS / "sim.toml"), "--out", "OUT", "--from", "later"], "--from"),
        ([str(CONFIGS / "sim.toml"), "--out", "OUT", "--from", "tune"], "state.json"),
        ([str(CONFIGS / "sim.toml"), "--out", "OUT", "--set", "loop.period_s=-1"], "loop.period_s"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, args: list[str], where: str) -> None:
    args = [str(tmp_path / "out") if a == "OUT" else a for a in args]
    r = run_cli("commission", *args, "--json")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and where in lines[0] and "Traceback" not in r.stderr
    assert json.loads(r.stdout)["error"]["kind"] == "bad_input"


def _has_ticks(path: Path) -> bool:
    """The recording being written holds ticks (a reader stops cleanly at the frame being written)."""
    from rtloop.telemetry.recording import read_recording

    try:
        return path.is_file() and read_recording(path).n_ticks > 0
    except Exception:  # the header frame not written whole yet
        return False


def test_interrupted_commissioning_leaves_finished_stages_and_a_safe_output(tmp_path: Path) -> None:
    out = tmp_path / "int"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    # overruns do not fault this run: it tests a stop, and one CI run's excitation faulted on a burst of
    # them (a fault ends the commissioning with exit 3, here before the signal was sent)
    cmd = [sys.executable, "-m", "rtloop", "commission", str(CONFIGS / "rig-pci1716.toml"), "--out", str(out),
           "--set", "driver.backend='emulated'", "--set", "loop.clock='realtime'",
           "--set", "loop.max_consecutive_overruns=0", "--json"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        # wait until the excitation is playing through the card in real time (the probe has finished):
        # its recording holds ticks. The file alone is not enough: the daemon creates it before the
        # driver opens and the loop arms, and a stop before the loop arms ends the run with nothing
        # armed and nothing played (tests/test_cold_start.py)
        played = out / "excitation.rtrec"
        while time.monotonic() < deadline and proc.poll() is None and not _has_ticks(played):
            time.sleep(0.1)
        assert _has_ticks(played)
        time.sleep(0.5)
        if proc.poll() is None:  # else it ended by itself: the status and output below say how
            proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, f"{stdout[-1500:]}\n{stderr[-1500:]}"
    summary = json.loads(stdout)
    assert summary["outcome"] == "interrupted" and "safe_v" in summary["detail"]
    assert summary["stages_done"] == ["probe"]
    state = json.loads((out / "state.json").read_text())
    assert list(state["stages"]) == ["probe"]
    # the output was ramped to safe_v: the excitation's recording ends there
    from rtloop.telemetry.recording import read_recording

    rec = read_recording(out / "excitation.rtrec")
    assert abs(float(rec.columns["u_v"][-1]) - 0.0) < 1e-6
    assert rec.summary is None or rec.summary.get("final_u_v") == 0.0
