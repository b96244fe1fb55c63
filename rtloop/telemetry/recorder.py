"""Recording every tick: a preallocated ring the loop writes into, a writer thread that writes blocks.

The loop's :func:`append_tick` is one numba call that stores one tick's row into the current block of the ring
(float64, ``[blocks, columns, ticks]``). A block is handed to the writer thread when it is full (after its
last row is completed, see below); the writer packs each whole block as one columnar frame of the native
recording (:class:`rtloop.telemetry.recording.RecordingWriter`) and frees its slot. The hand-off is two
counters in a shared int64 array (published, consumed) under the GIL: no lock, no queue, no allocation
on the tick.

Two columns are only known after the row is appended — the tick's compute time (which includes the
append itself) and whether the tick overran its next deadline — so each ``append`` first completes the
previous row with them; :meth:`Recorder.flush` and :meth:`Recorder.close` complete the last one.

Events of the control endpoint (live settings, commands, marks) are queued by :meth:`Recorder.post_event`
(from the control thread, never the tick) and written by the writer thread as ``event`` frames between
blocks.

``flush`` hands the part-filled block over at once (on a fault, a signal and at the end), so a ``kill -9``
loses at most the block being filled (``block_s``, 0.1 s by default) and the writer's poll interval
(10 ms). If the writer falls ``ring_blocks`` blocks behind, ticks are dropped and counted
(``dropped_ticks``) and ``error`` is set, which the loop turns into a ``recorder`` fault: the loop never
waits for the disk, and a run that cannot be recorded whole stops.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.errors import BadInputError
from rtloop.jitcache import kernel
from rtloop.telemetry.recording import RecordingWriter

COLUMNS = (
    "t_s",
    "ref_um",
    "x_um",
    "f_n",
    "u_raw_v",
    "u_v",
    "xm_um",
    "e_um",
    "latency_us",
    "compute_us",
    "flags",
)
"""Recorded columns: loop time (s), reference (µm), measured x (µm) and F (N), controller voltage and the
voltage the driver got (V), reference-model output x_m and error e (µm), wake latency and compute time
(µs), ``flags`` (supervisor and loop bits, see :data:`FLAG_BITS`; the sample's status << 16)."""

COLUMN_DTYPES = {name: ("<i4" if name == "flags" else "<f8") for name in COLUMNS}
C_COMPUTE = COLUMNS.index("compute_us")
C_FLAGS = COLUMNS.index("flags")
N_COLS = len(COLUMNS)

FLAG_OVERRUN = 64  # this tick ended after the next deadline
FLAG_LATE = 128  # deadlines were skipped before this tick (overrun policy "skip")
STATUS_SHIFT = 16  # Measurement.status sits above the loop's own bits
FLAG_BITS = {
    "clamped": 1,
    "slew_limited": 2,
    "hold": 4,
    "stopping": 8,
    "fault": 16,
    "transition": 32,
    "overrun": FLAG_OVERRUN,
    "late": FLAG_LATE,
}

POLL_S = 0.01  # the writer thread looks for full blocks this often

# ring state (int64)
R_HEAD, R_TAIL, R_FILL, R_WRITING, R_HAS_PREV, R_PREV_SLOT, R_PREV_IDX, R_PREV_CLOSES = range(8)
R_DROPPED, R_TICKS, R_BLOCK_TICKS = 8, 9, 10
N_RSTATE = 11


@kernel(internal=True)
def _complete_prev(data: Any, lengths: Any, rs: Any, prev_compute_us: float, prev_flags: int) -> None:
    if rs[R_HAS_PREV]:
        slot, i = rs[R_PREV_SLOT], rs[R_PREV_IDX]
        data[slot, C_COMPUTE, i] = prev_compute_us
        data[slot, C_FLAGS, i] = float(int(data[slot, C_FLAGS, i]) | prev_flags)
        rs[R_HAS_PREV] = 0
        if rs[R_PREV_CLOSES]:
            lengths[slot] = rs[R_BLOCK_TICKS]
            rs[R_HEAD] += 1


@kernel
def append_tick(
    data: Any,
    lengths: Any,
    rs: Any,
    prev_compute_us: float,
    prev_flags: int,
    t_s: float,
    ref_um: float,
    x_um: float,
    f_n: float,
    u_raw_v: float,
    u_v: float,
    xm_um: float,
    e_um: float,
    latency_us: float,
    flags: float,
) -> None:
    """The loop's per-tick call, on a ring's ``data``, ``lengths``, ``rs``: complete the previous row with
    its compute time (µs) and late flag bits, then store this tick's row (dropped and counted when the
    writer is a whole ring behind)."""
    _complete_prev(data, lengths, rs, prev_compute_us, prev_flags)
    n_blocks = data.shape[0]
    if rs[R_WRITING] == 0:
        if rs[R_HEAD] - rs[R_TAIL] >= n_blocks:  # the writer is a whole ring behind: drop, never wait
            rs[R_DROPPED] += 1
            return
        rs[R_WRITING] = 1
        rs[R_FILL] = 0
    slot = rs[R_HEAD] % n_blocks
    i = rs[R_FILL]
    data[slot, 0, i] = t_s
    data[slot, 1, i] = ref_um
    data[slot, 2, i] = x_um
    data[slot, 3, i] = f_n
    data[slot, 4, i] = u_raw_v
    data[slot, 5, i] = u_v
    data[slot, 6, i] = xm_um
    data[slot, 7, i] = e_um
    data[slot, 8, i] = latency_us
    data[slot, 9, i] = 0.0
    data[slot, 10, i] = flags
    rs[R_FILL] = i + 1
    rs[R_TICKS] += 1
    rs[R_HAS_PREV] = 1
    rs[R_PREV_SLOT] = slot
    rs[R_PREV_IDX] = i
    closes = i + 1 >= rs[R_BLOCK_TICKS]
    rs[R_PREV_CLOSES] = 1 if closes else 0
    if closes:
        rs[R_WRITING] = 0


@kernel
def _flush(data: Any, lengths: Any, rs: Any, prev_compute_us: float, prev_flags: int) -> None:
    """Complete the last row and hand the part-filled block to the writer."""
    closes = rs[R_HAS_PREV] and rs[R_PREV_CLOSES]
    _complete_prev(data, lengths, rs, prev_compute_us, prev_flags)
    if not closes and rs[R_WRITING] and rs[R_FILL] > 0:
        lengths[rs[R_HEAD] % data.shape[0]] = rs[R_FILL]
        rs[R_HEAD] += 1
        rs[R_WRITING] = 0


class TickRing:
    """The preallocated ring: ``n_blocks`` blocks of ``block_ticks`` rows of :data:`COLUMNS`."""

    def __init__(self, block_ticks: int, n_blocks: int) -> None:
        if block_ticks < 1 or n_blocks < 2:
            raise ValueError("block_ticks must be >= 1 and n_blocks >= 2")
        self.block_ticks = int(block_ticks)
        self.n_blocks = int(n_blocks)
        self.data = np.zeros((n_blocks, N_COLS, block_ticks), dtype=np.float64)
        self.lengths = np.zeros(n_blocks, dtype=np.int64)
        self.rs = np.zeros(N_RSTATE, dtype=np.int64)
        self.rs[R_BLOCK_TICKS] = block_ticks

    def flush(self, last_compute_us: float = 0.0, last_flags: int = 0) -> None:
        """Complete the last row and publish the part-filled block."""
        _flush(self.data, self.lengths, self.rs, last_compute_us, last_flags)

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernels on a scratch ring before the run."""
        scratch = TickRing(2, 2)
        for _ in range(3):
            append_tick(
                scratch.data,
                scratch.lengths,
                scratch.rs,
                0.0,
                0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
        scratch.flush()

    @property
    def published(self) -> int:
        """Blocks handed to the writer so far."""
        return int(self.rs[R_HEAD])

    @property
    def consumed(self) -> int:
        """Blocks the writer has taken."""
        return int(self.rs[R_TAIL])

    @property
    def ticks(self) -> int:
        """Rows stored so far (dropped ones not counted)."""
        return int(self.rs[R_TICKS])

    @property
    def dropped_ticks(self) -> int:
        """Ticks lost because the writer was a whole ring behind."""
        return int(self.rs[R_DROPPED])

    def take(self) -> dict[str, NDArray[Any]] | None:
        """The oldest published block's columns (views into the ring) or None; call :meth:`release` after."""
        tail = int(self.rs[R_TAIL])
        if tail >= int(self.rs[R_HEAD]):
            return None
        slot = tail % self.n_blocks
        n = int(self.lengths[slot])
        return {name: self.data[slot, c, :n] for c, name in enumerate(COLUMNS)}

    def release(self) -> None:
        """Free the slot of the block :meth:`take` returned."""
        self.rs[R_TAIL] += 1


class Recorder:
    """The ring plus a writer thread that writes its blocks to a native recording.

    ``start`` opens the file (header frame) and starts the thread; the loop calls :func:`append_tick` on
    ``ring`` every tick and ``flush`` on a fault or a signal; ``close(summary)`` drains the ring, appends
    the summary frame and closes the file. ``error`` is set (text) when the writer failed; the loop turns
    it into a fault.
    """

    def __init__(
        self,
        path: str | Path,
        header: Mapping[str, Any],
        block_ticks: int,
        ring_blocks: int = 32,
        poll_s: float = POLL_S,
    ) -> None:
        self.path = Path(path)
        self.header = dict(header)
        self.ring = TickRing(block_ticks, ring_blocks)
        self.poll_s = float(poll_s)
        self.error_flag = np.zeros(1, dtype=np.int64)  # 1 once ``error`` is set (the compiled tick reads it)
        self._error: str | None = None
        self._io_failed = False
        self.blocks_written = 0
        self.ticks_written = 0
        self._writer: RecordingWriter | None = None
        self.thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._events: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()

    def post_event(self, event: Mapping[str, Any]) -> None:
        """Queue an event (a live change, a command, a mark) for the recording; any thread but the tick's."""
        self._events.put(dict(event))

    def _write_events(self) -> None:
        writer = self._writer
        if writer is None:
            return
        while True:
            try:
                ev = self._events.get_nowait()
            except queue.Empty:
                return
            try:
                writer.write_event(ev)
            except (OSError, ValueError, TypeError) as exc:
                self.error = f"cannot write the recording {self.path} ({exc})"
                self._io_failed = True
                return

    @property
    def error(self) -> str | None:
        """Why the recording failed (None: it has not)."""
        return self._error

    @error.setter
    def error(self, text: str | None) -> None:
        self._error = text
        self.error_flag[0] = 0 if text is None else 1

    def start(self) -> None:
        """Create the file (header frame) and start the writer thread. A path that cannot be created is
        bad input (exit 2), found before the run starts."""
        header = dict(self.header)
        header.setdefault("block_ticks", self.ring.block_ticks)
        header.setdefault("flag_bits", FLAG_BITS)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = RecordingWriter(self.path, COLUMN_DTYPES, header)
        except OSError as exc:
            raise BadInputError(
                str(self.path), None, f"cannot create the recording ({exc.strerror or exc})"
            ) from None
        self.thread = threading.Thread(target=self._run, name="rtloop-recorder", daemon=True)
        self.thread.start()

    def flush(self, last_compute_us: float = 0.0, last_flags: int = 0) -> None:
        """Hand the part-filled block to the writer now (fault, signal); the writer writes it within
        ``poll_s``."""
        self.ring.flush(last_compute_us, last_flags)

    def _write_pending(self) -> None:
        ring, writer = self.ring, self._writer
        if writer is None:
            return
        while True:
            cols = ring.take()
            if cols is None:
                return
            try:
                writer.write_block(cols)
            except (OSError, ValueError) as exc:
                self.error = f"cannot write the recording {self.path} ({exc})"
                self._io_failed = True
                return
            n = len(cols["t_s"])
            ring.release()
            self.blocks_written += 1
            self.ticks_written += n

    def poll(self) -> None:
        """One pass of the writer thread: write every published block; turn dropped ticks into ``error``."""
        if self._io_failed:
            return
        self._write_pending()
        self._write_events()
        dropped = self.ring.dropped_ticks
        if dropped and self.error is None:
            self.error = f"the recording fell {self.ring.n_blocks} blocks behind; {dropped} ticks dropped"

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            self.poll()

    def close(
        self, summary: Mapping[str, Any] | None = None, last_compute_us: float = 0.0, last_flags: int = 0
    ) -> None:
        """Stop the thread, write every remaining block and the summary frame, close the file."""
        self.ring.flush(last_compute_us, last_flags)
        self._stop.set()
        if self.thread is not None:
            self.thread.join()
            self.thread = None
        if self._writer is None:
            return
        if not self._io_failed:
            self._write_pending()
            self._write_events()
        try:
            if summary is not None and not self._io_failed:
                self._writer.write_summary(summary)
            self._writer.close()
        except OSError as exc:
            self.error = f"cannot write the recording {self.path} ({exc})"
        self._writer = None
