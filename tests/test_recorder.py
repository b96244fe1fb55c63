"""The tick ring and its writer thread: block boundaries, deferred columns, flush, overflow, SIGKILL."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtloop.errors import BadInputError
from rtloop.telemetry.recorder import COLUMNS, FLAG_OVERRUN, Recorder, TickRing, append_tick
from rtloop.telemetry.recording import read_recording
from tests.conftest import CONFIGS, ROOT


def _tick(ring: TickRing | Recorder, k: int, prev_compute: float = 0.0, prev_flags: int = 0) -> None:
    r = ring.ring if isinstance(ring, Recorder) else ring
    row = (k * 1e-3, 1.0 * k, 2.0 * k, 0.0, 3.0 * k, 4.0 * k, 0.0, 0.0, 0.5, 1.0)
    append_tick(r.data, r.lengths, r.rs, prev_compute, prev_flags, *row)


def test_blocks_publish_after_their_last_row_is_completed() -> None:
    ring = TickRing(block_ticks=7, n_blocks=8)
    for k in range(7):
        _tick(ring, k, prev_compute=10.0 + k)
    assert ring.published == 0  # the 7th row still waits for its compute time
    _tick(ring, 7, prev_compute=99.0, prev_flags=FLAG_OVERRUN)
    assert ring.published == 1
    cols = ring.take()
    assert cols is not None
    np.testing.assert_array_equal(cols["t_s"], np.arange(7) * 1e-3)
    # row k carries the compute time passed with tick k + 1
    np.testing.assert_array_equal(cols["compute_us"], [11, 12, 13, 14, 15, 16, 99])
    assert int(cols["flags"][6]) == 1 | FLAG_OVERRUN and int(cols["flags"][0]) == 1
    ring.release()
    assert ring.take() is None


def test_flush_publishes_the_part_filled_block() -> None:
    ring = TickRing(block_ticks=10, n_blocks=4)
    for k in range(23):
        _tick(ring, k)
    assert ring.published == 2
    ring.flush(last_compute_us=5.0)
    assert ring.published == 3
    lengths = []
    while (cols := ring.take()) is not None:
        lengths.append(len(cols["t_s"]))
        last = cols
        ring.release()
    assert lengths == [10, 10, 3]
    assert last["compute_us"][-1] == 5.0 and last["x_um"][-1] == 44.0
    # the ring goes on in a fresh block after a flush
    _tick(ring, 23)
    ring.flush()
    cols = ring.take()
    assert cols is not None and len(cols["t_s"]) == 1 and cols["t_s"][0] == pytest.approx(0.023)


def test_flush_right_after_a_full_block_adds_no_empty_block() -> None:
    ring = TickRing(block_ticks=5, n_blocks=4)
    for k in range(5):
        _tick(ring, k)
    ring.flush()
    ring.flush()
    assert ring.published == 1


def test_a_full_ring_drops_and_counts() -> None:
    ring = TickRing(block_ticks=4, n_blocks=2)
    for k in range(20):
        _tick(ring, k)
    assert ring.published == 2 and ring.dropped_ticks == 20 - 8
    ring.take()
    ring.release()
    _tick(ring, 20)
    assert ring.ticks == 9  # room again: recording resumes


def test_writer_thread_writes_every_block_and_the_summary(tmp_path: Path) -> None:
    p = tmp_path / "r.rtrec"
    rec = Recorder(p, {"period_s": 1e-3, "rig": {"name": "t"}}, block_ticks=64, ring_blocks=4, poll_s=0.001)
    rec.start()
    n = 1000
    for k in range(n):
        _tick(rec, k, prev_compute=float(k))
        if k % 50 == 0:
            time.sleep(0.003)  # let the writer keep up with a 4-block ring
    rec.close({"ticks": n}, last_compute_us=7.0)
    assert rec.error is None and rec.ring.dropped_ticks == 0
    r = read_recording(p)
    assert r.n_ticks == n and not r.torn and r.summary == {"ticks": n}
    assert list(r.columns) == list(COLUMNS) and r.columns["flags"].dtype == np.int32
    np.testing.assert_array_equal(r.columns["x_um"], 2.0 * np.arange(n))
    np.testing.assert_array_equal(r.columns["compute_us"], np.r_[np.arange(1, n), 7.0])
    assert r.header["block_ticks"] == 64 and r.header["rig"] == {"name": "t"}


def test_overflow_becomes_an_error_for_the_loop(tmp_path: Path) -> None:
    p = tmp_path / "r.rtrec"
    rec = Recorder(
        p, {}, block_ticks=2, ring_blocks=2, poll_s=3600.0
    )  # the thread never polls: a stalled disk
    rec.start()
    for k in range(10):
        _tick(rec, k)
    assert rec.ring.dropped_ticks == 6 and rec.error is None
    rec.poll()  # what the writer thread does every poll_s
    assert rec.error is not None and "6 ticks dropped" in rec.error
    rec.close({"ticks": 10})
    r = read_recording(p)
    assert r.n_ticks == 4 and r.summary == {"ticks": 10}  # what was kept is written


def test_unwritable_path_is_bad_input(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    rec = Recorder(tmp_path / "f" / "r.rtrec", {}, block_ticks=10)
    with pytest.raises(BadInputError) as ei:
        rec.start()
    assert "cannot create the recording" in str(ei.value)


def test_sigkill_loses_at_most_the_last_block(tmp_path: Path) -> None:
    """kill -9 of ``rtloop run`` on the sim rig: the recording reads back, torn tail or not, with every
    tick up to at most one block (and the writer's poll) before the kill."""
    rec, status = tmp_path / "run.rtrec", tmp_path / "status.json"
    args = [
        "run", str(CONFIGS / "sim.toml"), "--record", str(rec),
        "--set", "loop.period_s=0.001", "--set", "loop.spin_s=0.0002",
        "--set", "controller.kind='pid'", "--set", "controller.bias_v=40.0",
        "--set", "loop.duration_s=60.0", "--set", "telemetry.block_s=0.05",
        "--set", f"loop.status_file='{status}'", "--set", "loop.status_interval_s=0.1",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen(
        [sys.executable, "-m", "rtloop", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        ticks_seen = 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and ticks_seen < 600:
            time.sleep(0.05)
            if status.exists():
                with contextlib.suppress(ValueError, KeyError):  # mid-replace: try again
                    ticks_seen = json.loads(status.read_text())["ticks"]
            assert child.poll() is None, child.stderr.read() if child.stderr else ""
        assert ticks_seen >= 600
        assert oct(os.stat(status).st_mode & 0o777) == "0o600"
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    r = read_recording(rec)
    assert r.summary is None  # the run never ended
    block = 50
    # the status file is written after the tick count it reports: a lower bound of what had run
    assert r.n_ticks >= ticks_seen - 2 * block
    assert r.n_ticks % block == 0
    assert np.all(np.diff(r.columns["t_s"]) > 0)
    assert r.header["rig"]["telemetry"]["block_s"] == 0.05
