"""The compiled tick on the DAQ card (``rtloop.runtime.daq_io``): through the real C API of the fake
``libcomedi.so.0`` (``tests/fake_comedi``), called by address from the kernel, the card's rig runs the same
run as on the Python loop, which calls the same library through ctypes: the same ticks, recording and
summary on the virtual clock, the same fault with the same words when a call fails, the clamps held. The
card emulator (a Python back-end) keeps the Python loop and says why."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtloop.app.run import run_rig
from rtloop.config import embedded_rig, load_rig
from rtloop.telemetry.recording import read_recording
from tests.fake_comedi_lib import subprocess_env
from tests.test_cold_start import _helpers_using
from tests.test_compiled_loop import VIRTUAL, _same_run

RIG = embedded_rig("rig-pci1716.toml")  # 5 kHz, PID on the card (backend "comedi")


@pytest.fixture
def card(fake_comedi: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The fake library as this process's libcomedi."""
    import drivers.comedi

    monkeypatch.setattr(drivers.comedi, "LIBRARY_NAME", str(fake_comedi))
    return fake_comedi


def _both(
    tmp_path: Path, extra: list[str], no_load_cell: bool = False
) -> dict[str, tuple[dict[str, Any], int, Any]]:
    replace = None
    if no_load_cell:  # the rig file without its ai_f_channel
        driver = tomllib.loads(RIG.read_text(encoding="utf-8"))["driver"]
        del driver["ai_f_channel"]
        replace = {"driver": driver}
    out = {}
    for tick in ("python", "auto"):
        rig = load_rig(RIG, [*VIRTUAL, *extra, f"loop.tick='{tick}'"], replace=replace)
        rec = tmp_path / f"{tick}.rtrec"
        summary, code = run_rig(rig, rec, quiet=True)
        out[tick] = (summary, code, read_recording(rec))
    return out


@pytest.mark.parametrize(
    "extra",
    [
        [],
        # partly out of reach (x = 1.2 µm/V × u): the PID winds up into the voltage limit
        ["reference.offset_um=100.0", "safety.x_max_um=130.0", "safety.u_max_v=80.0"],
        ["no load cell"],
    ],
)
def test_the_card_runs_the_same_run_on_both_loops(card: Path, tmp_path: Path, extra: list[str]) -> None:
    no_load_cell = extra == ["no load cell"]
    runs = _both(tmp_path, [] if no_load_cell else extra, no_load_cell)
    _same_run(runs)
    summary, code, rec = runs["auto"]
    assert code == 0 and summary["outcome"] == "ok" and summary["ticks"] > 1400
    u = rec.columns["u_v"]
    # the supervisor's limits, and behind them the card's: AO ±10 V times the amplifier's gain of 10
    assert np.nanmax(u) <= 100.0 and np.nanmin(u) >= -20.0
    if "safety.u_max_v=80.0" in extra:
        assert np.nanmax(u) == 80.0  # it did reach the limit
    if no_load_cell:
        assert np.all(np.isnan(rec.columns["f_n"]))
    if extra:
        return
    x = rec.columns["x_um"][rec.columns["u_v"] > 1.0]
    assert np.all(np.isfinite(x)) and x.size > 1000  # the loopback's sample: x = 12 µm/V × u / 10


_ERR = "TransportError: /dev/comedi0: comedi_data_"


@pytest.mark.parametrize(
    ("env", "words", "ticks"),
    [
        # two reads a tick (x, then F), after the daemon's one before the loop: tick 400 fails
        ("FAKE_COMEDI_FAIL_READ_AFTER=800", "read: " + _ERR + "read(subdevice 0, channel 0)", 399),
        ("FAKE_COMEDI_FAIL_READ_AFTER=801", "read: " + _ERR + "read(subdevice 0, channel 1)", 399),
        # one write a tick, after the driver's at open: tick 899 fails
        ("FAKE_COMEDI_FAIL_WRITE_AFTER=900", "write: " + _ERR + "write(subdevice 1, channel 0)", 898),
    ],
)  # fmt: skip
def test_a_failing_card_call_faults_the_same_way_on_both_loops(
    card: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, env: str, words: str, ticks: int
) -> None:
    name, value = env.split("=")
    monkeypatch.setenv(name, value)  # read by the fake at comedi_open: each run's own count
    runs = _both(tmp_path, [])
    _same_run(runs)
    summary, code, rec = runs["auto"]
    assert code == 3 and summary["outcome"] == "fault"
    (fault,) = summary["faults"]
    assert fault["kind"] == "driver_error" and fault["detail"].startswith(words), fault
    assert "Input/output error (comedi errno 5)" in fault["detail"]
    # every tick before the failing one is recorded, and nothing of that one
    assert rec.n_ticks == summary["ticks"] == ticks


def test_the_emulated_card_keeps_the_python_loop_and_says_why() -> None:
    rig = load_rig(RIG, [*VIRTUAL, "driver.backend='emulated'"])
    summary, code = run_rig(rig, None, quiet=True)
    assert code == 0 and summary["tick"] == "python"
    assert (
        summary["tick_why"] == "the DAQ card's back-end 'emulated' answers in Python, not through libcomedi"
    )


def test_the_compile_helpers_list_covers_the_cards_tick(card: Path, tmp_path: Path) -> None:
    """``callee_signatures`` on the card's specialisation of the tick (``p`` None): compiling them first
    leaves the tick none of ours to compile (see tests/test_compiled_loop.py)."""
    from numba.core import types

    from rtloop.runtime.compiled_tick import run_ticks
    from tests.test_compiled_loop import assert_callees_cover

    summary, _ = run_rig(load_rig(RIG, [*VIRTUAL, "loop.tick='auto'"]), None, quiet=True)
    assert summary["tick"] == "compiled"
    cards = [sig for sig in run_ticks.signatures if isinstance(sig[4], types.NoneType)]
    assert cards
    for arg_types in cards:
        assert_callees_cover(tuple(arg_types), tmp_path)


def test_rtloop_run_drives_the_card_with_the_compiled_tick_in_real_time(
    fake_comedi: Path, tmp_path: Path
) -> None:
    """The command a lab types, on the real-time clock, from an empty numba cache: the run says that it
    compiles the card's tick (after the kernels of the cold start's message), with a second process on a
    machine of two CPUs or more, then the tick thread calls the library."""
    env = subprocess_env(fake_comedi)
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "cold")
    env.pop("RTLOOP_JITCACHE_DIR", None)  # not this process's folder
    proc = subprocess.run(
        [sys.executable, "-m", "rtloop", "run", str(RIG), "--duration", "0.5", "--json"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    assert summary["tick"] == "compiled" and summary["outcome"] == "ok"
    assert summary["ticks"] > 1000 and summary["final_u_v"] == 0.0
    lines = proc.stderr.splitlines()
    said = [
        i
        for i, line in enumerate(lines)
        if line.startswith("rtloop: compiling the tick for this rig's driver")
    ]
    done = [i for i, line in enumerate(lines) if line.startswith("rtloop: tick compiled in ")]
    armed = [i for i, line in enumerate(lines) if "idle → armed" in line]
    assert len(said) == len(done) == 1 and said[0] < done[0] < armed[0], proc.stderr
    helped = re.fullmatch(
        r"rtloop: tick compiled in [\d.]+ s(, \d+ kernels of it in a second process)?", lines[done[0]]
    )
    assert helped is not None, lines[done[0]]
    if len(os.sched_getaffinity(0)) > 1:
        assert helped.group(1), lines[done[0]]
        assert _helpers_using(tmp_path / "cold") == []  # it left with the compile
