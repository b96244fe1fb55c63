"""A cold start (issue 13): a fresh numba cache, SIGTERM while the kernels compile. The run says that it
compiles and how far it has got, stops at once with exit 130 and arms nothing (no timing asserted beyond a
generous timeout). At a terminal (tmux) the progress is a counter that grows. The compile helper (issue
16): it fills the run's cache, leaves with the run, and a failed one changes nothing."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from rtloop.telemetry.recording import read_recording
from tests.conftest import ROOT


def test_sigterm_while_compiling_exits_130_without_arming(tmp_path: Path) -> None:
    rec = tmp_path / "cold.rtrec"
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    child = subprocess.Popen(
        [sys.executable, "-m", "rtloop", "run", "--json", "--duration", "5", "--record", str(rec)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert child.stderr is not None
    seen = threading.Event()
    err: list[str] = []

    def watch() -> None:
        assert child.stderr is not None
        for line in child.stderr:
            err.append(line)
            # away from a terminal the progress is a line every few seconds: wait for one that counts
            m = re.match(r"rtloop: (\d+) kernels compiled in \d+ s so far$", line.strip())
            if m and int(m.group(1)) > 0:
                seen.set()

    reader = threading.Thread(target=watch, daemon=True)
    reader.start()
    try:
        assert seen.wait(120), "".join(err)
        child.send_signal(signal.SIGTERM)
        out, _ = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()  # only the child started here
            child.wait()
    reader.join(5)
    assert "compiling kernels (first run only" in err[0], "".join(err)
    assert child.returncode == 130, "".join(err)
    summary = json.loads(out)
    assert summary["outcome"] == "interrupted"
    assert summary["ticks"] == 0 and summary["transitions"] == []  # never armed
    assert summary["stop"]["by"] == "signal SIGTERM"
    r = read_recording(rec)
    assert r.n_ticks == 0 and r.summary is not None and r.summary["transitions"] == []
    deadline = time.monotonic() + 10
    while _helpers_using(tmp_path / "numba-cache"):  # the run's compile helper left with it
        assert time.monotonic() < deadline
        time.sleep(0.1)


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_a_cold_start_at_a_terminal_counts_the_kernels_it_compiles(tmp_path: Path) -> None:
    session = f"rtloop-cold-{os.getpid()}"
    tmux = ["tmux", "-L", session]

    def screen() -> str:
        return subprocess.run(
            [*tmux, "capture-pane", "-p", "-t", session], capture_output=True, text=True
        ).stdout

    def counts() -> list[int]:
        return [int(n) for n in re.findall(r"rtloop: compiling: (\d+) kernels", screen())]

    cmd = (
        f"cd {tmp_path} && PYTHONPATH={ROOT} NUMBA_CACHE_DIR={tmp_path / 'numba-cache'} "
        f"{sys.executable} -m rtloop run --duration 1; sleep 60"
    )
    try:
        subprocess.run([*tmux, "new-session", "-d", "-s", session, "-x", "120", "-y", "20", cmd], check=True)
        deadline = time.monotonic() + 120
        first: list[int] = []
        while not first or first[-1] == 0:
            assert time.monotonic() < deadline, screen()
            time.sleep(0.3)
            first = counts()
        while not counts() or counts()[-1] <= first[-1]:  # it grows in place
            assert time.monotonic() < deadline, screen()
            time.sleep(0.3)
        assert "compiling kernels (first run only" in screen()
        assert len(counts()) == 1  # one counter, redrawn, not a line per update
        while "kernels compiled in" not in screen():
            assert time.monotonic() < deadline, screen()
            time.sleep(0.3)
        # the kernels Python calls were compiled by a second process, which is gone
        assert re.search(
            r"kernels compiled in [\d.]+ s \(\d+ kernels, and \d+ in a second process\)", screen()
        )
        assert _helpers_using(tmp_path / "numba-cache") == []
    finally:
        subprocess.run([*tmux, "kill-server"], capture_output=True)  # the server of this test's socket only


def _helpers_using(cache: Path) -> list[int]:
    """Pids of compile helpers (``rtloop.app.compile_helper``) whose numba cache is under ``cache``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes()
            env = (proc / "environ").read_bytes()
        except OSError:
            continue
        if b"rtloop.app.compile_helper" in cmd and str(cache).encode() in env:
            pids.append(int(proc.name))
    return pids


@pytest.fixture
def helper_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """This process's environment as a run's after rtloop.jitcache.configure: a helper it starts compiles
    into this empty folder."""
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    monkeypatch.setenv("RTLOOP_JITCACHE_DIR", str(cache))
    return cache


def _default_rig_helper() -> Any:
    from rtloop.app.compile_helper import CompileHelper
    from rtloop.config import embedded_rig, load_rig

    return CompileHelper(load_rig(embedded_rig()), live=False)


def test_the_compile_helper_fills_the_runs_cache_with_the_kernels_python_calls(helper_cache: Path) -> None:
    helper = _default_rig_helper()
    helper.wait_python_half(120)
    n = helper.close()
    assert n > 10  # it compiled them, from nothing
    saved = {p.name.split("-")[0] for p in helper_cache.rglob("*.nbi")}
    for name in ("kernels.mrac_step", "safety._filter", "jitter._observe", "recorder.append_tick"):
        assert name in saved, sorted(saved)
    assert not any("run_ticks" in s for s in saved)  # the tick is the run's half
    assert _helpers_using(helper_cache) == []


def test_a_compile_helper_leaves_when_the_run_closes_its_pipe(helper_cache: Path) -> None:
    helper = _default_rig_helper()
    assert helper.proc is not None
    deadline = time.monotonic() + 60
    while not list(helper_cache.rglob("*.nbi")):  # it is compiling
        assert time.monotonic() < deadline and helper.proc.poll() is None
        time.sleep(0.1)
    assert helper.proc.stdin is not None
    helper.proc.stdin.close()
    assert helper.proc.wait(10) == 0  # it left by itself (os._exit(0)), mid-compile, not killed
    helper.close()
    assert _helpers_using(helper_cache) == []


def test_a_compile_helper_that_fails_costs_only_time(
    helper_cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for cannot in ("/bin/false", "/nonexistent/python"):  # exits 1 at once; cannot be started at all
        monkeypatch.setattr(sys, "executable", cannot)
        helper = _default_rig_helper()
        helper.wait_python_half(30)
        assert helper.close() == 0


@pytest.fixture(scope="module")
def sim_tick_types() -> tuple[Any, ...]:
    """The default rig's compiled tick's argument types (numba types), from a run in this process. Module
    scope: before :func:`helper_cache` points numba at the helper's empty folder, which this process's
    compiles would fill too."""
    from rtloop.app.run import run_rig
    from rtloop.config import embedded_rig, load_rig
    from rtloop.runtime.compiled_tick import run_ticks
    from tests.test_compiled_loop import VIRTUAL

    summary, _ = run_rig(load_rig(embedded_rig(), [*VIRTUAL, "loop.tick='auto'"]), None, quiet=True)
    assert summary["tick"] == "compiled"
    return tuple(run_ticks.signatures[0])


def test_a_helper_given_the_ticks_types_at_once_compiles_its_callees_from_the_far_end(
    sim_tick_types: tuple[Any, ...], helper_cache: Path
) -> None:
    """Step 2 alone (a DAQ card's first run: :class:`rtloop.app.compile_helper.TickCompileHelp`), with the
    tick's types sent at once, while the helper still imports numba."""
    from rtloop.app.compile_helper import CompileHelper

    helper = CompileHelper(None)
    helper.send_tick_types(sim_tick_types)

    def saved() -> set[str]:
        return {p.name.split("-")[0] for p in helper_cache.rglob("*.nbi")}

    deadline = time.monotonic() + 120
    # the tick's last call and the kernels it calls: the first the helper compiles
    while not {"jitter._observe", "jitter._record"} <= saved():
        assert time.monotonic() < deadline and helper.proc is not None and helper.proc.poll() is None, saved()
        time.sleep(0.1)
    assert helper.close() >= 2
    assert "compiled_tick.run_ticks" not in saved()  # the tick is the run's half
    assert _helpers_using(helper_cache) == []


def test_the_helpers_reader_hands_over_each_message_as_its_bytes() -> None:
    """Unpickled by the helper's main thread, not its reader (see ``read_messages``): a message that is no
    pickle at all arrives as it was sent, in order; the stream's end, even inside a message, ends it."""
    import io
    import pickle
    import queue

    from rtloop.app.compile_helper import _HEAD, read_messages

    def framed(body: bytes) -> bytes:
        return _HEAD.pack(len(body)) + body

    first, second = b"not a pickle", pickle.dumps(("types", 3))
    for tail in (b"", framed(b"cut short")[:-1], b"\x01"):
        into: queue.Queue[bytes] = queue.Queue()
        read_messages(io.BytesIO(framed(first) + framed(second) + framed(b"") + tail), into)
        got = [into.get_nowait() for _ in range(into.qsize())]
        assert got == [first, second, b""]
        assert pickle.loads(got[1]) == ("types", 3)


def test_a_tick_helper_whose_types_do_not_pickle_costs_only_time(helper_cache: Path) -> None:
    """:class:`rtloop.app.compile_helper.TickCompileHelp` acts inside numba's compile event, where an
    exception would fail the run's compile: types that cannot be handed over leave a helper with nothing
    to do, and the block ends with nothing compiled there."""
    import threading as th

    from rtloop.app.compile_helper import TickCompileHelp

    tick = object()
    with TickCompileHelp(tick) as helped:
        helped._started({"dispatcher": object(), "args": []})  # another kernel: no helper
        assert helped.helper is None
        helped._started({"dispatcher": tick, "args": [th.Lock()]})  # no pickle for a lock
    assert helped.count == 0
    assert _helpers_using(helper_cache) == []
