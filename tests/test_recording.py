"""Native recordings: round-trip, torn tail recovered, corruption is bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rtloop.errors import BadInputError
from rtloop.telemetry.recording import RecordingWriter, read_recording
from rtloop.telemetry.tables import read_trace

COLS = {"t_s": "<f8", "u_v": "<f8", "x_um": "<f8", "f_n": "<f8", "flags": "<i4"}


def _write(path: Path, blocks: int = 3, n: int = 100) -> None:
    with RecordingWriter(path, COLS, {"rig": {"loop": {"period_s": 1e-3}}}) as w:
        for b in range(blocks):
            t = (np.arange(n) + b * n) * 1e-3
            w.write_block(
                {
                    "t_s": t,
                    "u_v": np.sin(t),
                    "x_um": 2 * t,
                    "f_n": np.full(n, np.nan),
                    "flags": np.zeros(n, dtype=np.int32),
                }
            )
        w.write_summary({"ticks": blocks * n})


def test_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "r.rtrec"
    _write(p)
    rec = read_recording(p)
    assert rec.n_ticks == 300 and rec.blocks == 3 and not rec.torn
    assert rec.summary == {"ticks": 300}
    assert rec.header["rig"]["loop"]["period_s"] == 1e-3
    np.testing.assert_array_equal(rec.columns["x_um"], 2 * np.arange(300) * 1e-3)
    tr = read_trace(p)  # the same reader identify and diagnose use
    assert tr.f_n is None and len(tr) == 300


@pytest.mark.parametrize("cut", [1, 7, 50, 200])
def test_torn_tail_recovers_whole_blocks(tmp_path: Path, cut: int) -> None:
    p = tmp_path / "r.rtrec"
    _write(p, blocks=3)
    data = p.read_bytes()
    p.write_bytes(data[:-cut])  # the summary frame (and perhaps part of the last block) is gone
    rec = read_recording(p)
    assert rec.torn
    assert rec.n_ticks in (200, 300)
    assert rec.n_ticks % 100 == 0


def test_corrupt_middle_frame_is_bad_input(tmp_path: Path) -> None:
    p = tmp_path / "r.rtrec"
    _write(p)
    data = bytearray(p.read_bytes())
    data[200] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(BadInputError) as ei:
        read_recording(p)
    assert str(p) in str(ei.value)


def test_not_a_recording(tmp_path: Path) -> None:
    p = tmp_path / "r.rtrec"
    p.write_bytes(b"hello world")
    with pytest.raises(BadInputError):
        read_recording(p)
