"""A cold start's second compiling process. numba compiles in one thread per process; with a second core,
the two halves of a cold start overlap here, into the same numba cache (a kernel one process finds saved
by the other is loaded, not compiled again):

1. while the run builds its plant (``plant_reset``), the helper compiles the kernels Python calls (the
   controllers' steps, the supervisor's, the jitter monitor's and the recorder's:
   :func:`rtloop.app.run.warm_python_kernels`), which the compiled tick calls too;
2. when the run starts compiling the compiled tick (:func:`rtloop.runtime.compiled_tick.run_ticks`), it
   sends the helper the tick's argument types, and the helper compiles the tick's callees from its last
   call backwards (:func:`~rtloop.runtime.compiled_tick.callee_signatures`) while numba, in the run,
   compiles them from the first call on.

A rig whose tick the daemon compiles (a DAQ card's: no scratch run before the daemon opens the card) gets
step 2 alone, from :class:`TickCompileHelp`, started when numba starts compiling the tick.

It only speeds things up: the run still calls every kernel itself afterwards (a load when the helper got
there first), so a helper that fails, is slow or is missing changes nothing but the time. It reads
pickles on stdin (each after its length: :data:`_HEAD`), first ``(rig, live)`` (None: no step 1) then the
tick's argument types, and leaves as soon as stdin closes (the run is done compiling, or died), whatever it
is doing; on stdout it writes how many kernels it has compiled, a line after step 1 and one after each
kernel of step 2.

    python -m rtloop.app.compile_helper < pickles
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import select
import struct
import subprocess
import sys
import threading
import time
from typing import TYPE_CHECKING, Any, BinaryIO

if TYPE_CHECKING:
    from rtloop.config import Rig


_HEAD = struct.Struct("<Q")
"""A message's head on the helper's stdin: the length of the pickle that follows (bytes)."""


class CompileHelper:
    """The run's side: the helper process, started with the rig (``live``: every controller the rig may
    switch to, as :func:`rtloop.app.run.warm_kernels` builds them), or None for step 2 alone."""

    def __init__(self, rig: Rig | None, live: bool = False) -> None:
        self.count = 0  # the last count the helper wrote
        self._out = b""
        self.proc: subprocess.Popen[bytes] | None = None
        try:
            # NUMBA_CACHE_DIR and RTLOOP_JITCACHE_DIR are set by now (rtloop.jitcache.configure): the
            # helper inherits the run's cache folder
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rtloop.app.compile_helper"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,  # a helper's failure costs time only; the run reports its own
                env=dict(os.environ),
            )
        except OSError:
            return  # no helper (no interpreter to start, no process to spare): the run compiles alone
        self._send(None if rig is None else (rig, live))

    def _send(self, obj: Any) -> None:
        try:
            assert self.proc is not None and self.proc.stdin is not None
            body = pickle.dumps(obj)
            self.proc.stdin.write(_HEAD.pack(len(body)) + body)
            self.proc.stdin.flush()
        except Exception:
            # gone (or never started), or the types do not pickle: nothing to hand over, close() tidies
            # up. This runs inside numba's compile event too, where an exception would fail the compile
            pass

    def send_tick_types(self, arg_types: tuple[Any, ...]) -> None:
        """Hand the helper the tick's argument types (numba types): step 2 starts."""
        self._send(arg_types)

    def _read(self, timeout_s: float) -> bool:
        """Take what the helper wrote within ``timeout_s``; False at its end of output."""
        out = self.proc.stdout if self.proc is not None else None
        if out is None or out.closed:
            return False
        if not select.select([out], [], [], max(timeout_s, 0.0))[0]:
            return True
        chunk = os.read(out.fileno(), 4096)
        self._out += chunk
        counts = [int(w) for w in self._out.split() if w.isdigit()]
        if counts:
            self.count = counts[-1]
        return bool(chunk)

    def wait_python_half(self, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) until the helper has done step 1, or has left."""
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._out and time.monotonic() < deadline:
            if not self._read(deadline - time.monotonic()):
                return

    def close(self) -> int:
        """Stop the helper (closing its stdin is what tells it); how many kernels it compiled."""
        proc = self.proc
        if proc is None:
            return self.count
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        try:
            proc.wait(2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        deadline = time.monotonic() + 1.0  # what it wrote before it left (its end of output follows)
        while time.monotonic() < deadline and self._read(deadline - time.monotonic()):
            pass
        if proc.stdout is not None:
            proc.stdout.close()
        return self.count


class TickCompileHelp:
    """Within (``with TickCompileHelp(tick, helper):``): the first time numba starts compiling the
    dispatcher ``tick`` in this process (a cache miss), ``helper`` gets the tick's argument types (step 2
    of the module docstring). Without a ``helper``, one starts then for step 2 alone (not on one CPU) and
    is closed at the end of the block; :attr:`count` then says how many kernels it compiled."""

    def __init__(self, tick: Any, helper: CompileHelper | None = None) -> None:
        self.tick = tick
        self.count = 0
        self.helper = helper
        self._own = helper is None
        self._sent = False
        self._events: Any = None

    def _started(self, data: Any) -> None:
        if self._sent or data.get("dispatcher") is not self.tick:
            return
        self._sent = True
        if self.helper is None and len(os.sched_getaffinity(0)) > 1:
            self.helper = CompileHelper(None)
        if self.helper is not None:
            self.helper.send_tick_types(tuple(data["args"]))

    def __enter__(self) -> TickCompileHelp:
        from rtloop.jitcache import CompileEvents

        self._events = CompileEvents(on_start=self._started)
        return self

    def __exit__(self, *exc: object) -> None:
        self._events.close()
        if self._own and self.helper is not None:
            self.count = self.helper.close()


def read_messages(stream: BinaryIO, into: queue.Queue[bytes]) -> None:
    """Each message's pickle on ``stream`` into ``into``, as bytes, until the stream ends (or ends inside
    a message). The bytes, not the objects: this runs in the helper's reader thread, and unpickling
    imports (numba's types); an import there while the main thread imports numba met numba's modules half
    initialised, and the helper left having compiled nothing."""
    with contextlib.suppress(Exception):
        while True:
            head = stream.read(_HEAD.size)
            if len(head) < _HEAD.size:
                return
            (n,) = _HEAD.unpack(head)
            body = stream.read(n)
            if len(body) < n:
                return
            into.put(body)


def _messages(into: queue.Queue[bytes]) -> None:
    """The reader thread: :func:`read_messages` from stdin; when the run closes the pipe, or dies, leave at
    once. numba holds no lock across processes, and a cache file is written to a temporary name and
    renamed, so leaving mid-compile leaves nothing half written."""
    read_messages(sys.stdin.buffer, into)
    os._exit(0)


def main() -> int:
    from rtloop import jitcache

    jitcache.configure()  # a no-op when the run chose the folder (it did): the same cache
    messages: queue.Queue[bytes] = queue.Queue()
    threading.Thread(target=_messages, args=(messages,), name="rtloop-helper-stdin", daemon=True).start()
    first = pickle.loads(messages.get())
    from rtloop.app.run import skip_numba_blas_probe, warm_python_kernels
    from rtloop.jitcache import CompileCount

    skip_numba_blas_probe()
    counted = CompileCount()

    def tell() -> None:
        sys.stdout.write(f"{counted.count}\n")
        sys.stdout.flush()

    if first is not None:
        warm_python_kernels(*first)
    tell()
    from rtloop.runtime.compiled_tick import callee_signatures

    for dispatcher, sig in callee_signatures(pickle.loads(messages.get())):
        dispatcher.compile(sig)  # a load when the run saved it first
        tell()
    messages.get()  # nothing more comes: wait for the run to close the pipe
    return 0


if __name__ == "__main__":
    try:
        status = main()
    except BaseException:
        import traceback

        traceback.print_exc()
        status = 1
    os._exit(status)  # not through the interpreter's shutdown: the reader thread is blocked on stdin
