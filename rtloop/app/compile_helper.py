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

It only speeds things up: the run still calls every kernel itself afterwards (a load when the helper got
there first), so a helper that fails, is slow or is missing changes nothing but the time. It reads
pickles on stdin, first ``(rig, live)`` then the tick's argument types, and leaves as soon as stdin closes
(the run is done compiling, or died), whatever it is doing; on stdout it writes how many kernels it has
compiled, a line after step 1 and one after each kernel of step 2.

    python -m rtloop.app.compile_helper < pickles
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import select
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rtloop.config import Rig


class CompileHelper:
    """The run's side: the helper process, started with the rig (``live``: every controller the rig may
    switch to, as :func:`rtloop.app.run.warm_kernels` builds them)."""

    def __init__(self, rig: Rig, live: bool) -> None:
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
        self._send((rig, live))

    def _send(self, obj: Any) -> None:
        try:
            assert self.proc is not None and self.proc.stdin is not None
            pickle.dump(obj, self.proc.stdin)
            self.proc.stdin.flush()
        except (OSError, ValueError, pickle.PicklingError):
            pass  # gone (or never started): nothing to hand over; close() tidies up

    @contextlib.contextmanager
    def sending_tick_types(self, tick: Any) -> Iterator[None]:
        """Within: the first time numba starts compiling the dispatcher ``tick``, send the helper the
        argument types (step 2 of the module docstring)."""
        from rtloop.jitcache import CompileEvents

        sent = False

        def started(data: Any) -> None:
            nonlocal sent
            if not sent and data.get("dispatcher") is tick:
                sent = True
                self._send(tuple(data["args"]))

        events = CompileEvents(on_start=started)
        try:
            yield
        finally:
            events.close()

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


def _messages(into: queue.Queue[Any]) -> None:
    """The reader thread: each pickle on stdin into ``into``; when the run closes the pipe, or dies, leave
    at once. numba holds no lock across processes, and a cache file is written to a temporary name and
    renamed, so leaving mid-compile leaves nothing half written."""
    with contextlib.suppress(Exception):
        while True:
            into.put(pickle.load(sys.stdin.buffer))
    os._exit(0)


def main() -> int:
    from rtloop import jitcache

    jitcache.configure()  # a no-op when the run chose the folder (it did): the same cache
    messages: queue.Queue[Any] = queue.Queue()
    threading.Thread(target=_messages, args=(messages,), name="rtloop-helper-stdin", daemon=True).start()
    rig, live = messages.get()
    from rtloop.app.run import skip_numba_blas_probe, warm_python_kernels
    from rtloop.jitcache import CompileCount

    skip_numba_blas_probe()
    counted = CompileCount()

    def tell() -> None:
        sys.stdout.write(f"{counted.count}\n")
        sys.stdout.flush()

    warm_python_kernels(rig, live)
    tell()
    from rtloop.runtime.compiled_tick import callee_signatures

    for dispatcher, sig in callee_signatures(messages.get()):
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
