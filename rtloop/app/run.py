"""``rtloop run``: one run of a rig through the daemon, and where its recording goes.

Start-up, in order: the stop signals are caught (SIGINT, SIGTERM: from here on a stop is honoured); the
kernels the run needs are compiled, or loaded from numba's cache, in a helper thread (:func:`warm_kernels`:
the controller's, the supervisor's, the recorder's, and for an in-process driver a three-tick run of the
rig on the virtual clock, which compiles the plant and the compiled tick exactly as the run will call
them); then the daemon runs. On a fresh install the compilation takes long (:data:`COLD_COMPILE_S`) and
says so on stderr, and for an in-process driver a second process compiles beside this one
(:mod:`rtloop.app.compile_helper`); a stop during it ends the run at once with exit 130, before any
hardware is opened or anything armed (the helper thread is abandoned: the command line leaves with
``os._exit``, which ends the second process too)."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from rtloop.app.wiring import build_clock, build_controller, build_controllers, build_driver
from rtloop.config import Rig, resolve_path
from rtloop.runtime.stop_signals import stop_on_signals

if TYPE_CHECKING:
    from rtloop.control.base import Controller
    from rtloop.runtime.loop import StopRequest

COLD_COMPILE_S = 15
"""What a first run of the default rig spends compiling, for the message a cold start prints: 11-17 s of
wall time with an empty numba cache on this project's 2-core VM, in two processes (numba's pipeline,
~0.25 s for each of the 94 kernels a run needs; 22-27 s in one process); a busy machine takes longer."""

_abandoned: list[threading.Thread] = []


def record_path(rig: Rig, given: str | Path | None) -> Path | None:
    """The recording of a run: ``given`` (relative to the working directory), else the rig file's
    ``telemetry.record`` (relative to the rig file), else none."""
    if given is not None:
        return Path(given)
    if rig.config.telemetry.record:
        return resolve_path(rig.base_dir, rig.config.telemetry.record)
    return None


def control_endpoint(rig: Rig, given: str | None, token_file: str | None) -> Any:
    """The control endpoint of a run: ``given`` (``--control``) else the rig's ``control.endpoint``; a
    TCP endpoint with ``token_file`` (``--control-token``) else the rig's ``control.token_file``."""
    from rtloop.runtime.endpoint import parse_endpoint

    ctl = rig.config.control
    token = (
        token_file
        if token_file is not None
        else (str(rig.resolve(ctl.token_file)) if ctl.token_file else None)
    )
    stem = rig.path.stem if rig.path is not None else "rtloop"
    return parse_endpoint(given if given is not None else ctl.endpoint, stem, token)


class _EarlyStop:
    """The stop requests that arrive before the daemon's StopRequest exists (it imports numba)."""

    def __init__(self) -> None:
        self.requests: list[tuple[str, int]] = []
        self.target: StopRequest | None = None

    def request(self, why: str, signum: int = 0) -> None:
        if self.target is not None:
            self.target.request(why, signum)
        else:
            self.requests.append((why, signum))

    def hand_to(self, stop: StopRequest) -> None:
        self.target = stop
        for why, signum in self.requests:
            stop.request(why, signum)


def skip_numba_blas_probe() -> None:
    """numba's first compile imports ``numba.np.arraymath``, whose ``_check_blas`` imports
    ``scipy.linalg`` (and, through scipy's array-API shim, ``numpy.f2py``) to learn whether BLAS is there:
    0.2-0.5 s, for a BLAS no kernel of a run uses. Import arraymath with that probe answered "yes" (scipy
    is a dependency: it is true); a kernel that does use BLAS still imports it when it compiles
    (``numba.np.linalg.ensure_blas`` is put back at once). Only for a run that compiles: a load from the
    cache under :func:`lean_cache_loads` imports neither arraymath nor the probe, and importing them costs
    a warm start 0.1-0.2 s. Does nothing on a numba without these internals, or once arraymath is
    imported."""
    if "numba.np.arraymath" in sys.modules:
        return
    try:
        import numba.np.linalg as linalg
    except ImportError:
        return
    real = getattr(linalg, "ensure_blas", None)
    if real is None:
        return
    linalg.ensure_blas = lambda: None
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        linalg.ensure_blas = real


def lean_cache_loads() -> None:
    """numba refreshes its target context before every cache load (``Cache.load_overload``): the first
    refresh imports numba's whole library of implementations (arrays, linalg, random, typed containers,
    …) and installs 2 000 registries, 0.15-0.35 s of a warm start, for lowering that a kernel loaded from
    the cache never does. Make a load initialise only what loaded code runs on (the NRT, which is what
    the refresh starts with); a load that misses falls through to a compile, and numba's compiler
    refreshes in full before it compiles (``CompilerBase.__init__``), as its lowering does on a first
    lookup. Loads run under numba's global compiler lock, so the shadowed ``refresh`` is never seen by a
    compile in another thread. Does nothing on a numba without these internals, or when applied before."""
    try:
        from numba.core import caching
        from numba.core.runtime import rtsys
    except ImportError:
        return
    real = getattr(caching.Cache, "load_overload", None)
    if real is None or getattr(real, "_rtloop_lean", False) or not hasattr(rtsys, "initialize"):
        return

    def load_overload(self: Any, sig: Any, target_context: Any) -> Any:
        target_context.refresh = lambda: rtsys.initialize(target_context)
        try:
            return real(self, sig, target_context)
        finally:
            del target_context.refresh

    load_overload._rtloop_lean = True  # type: ignore[attr-defined]
    caching.Cache.load_overload = load_overload  # type: ignore[method-assign]


def kernels_cached() -> bool:
    """True when numba's cache holds the kernels of a run (their index files exist): a warm start."""
    from rtloop.control.kernels import mrac_step
    from rtloop.runtime.compiled import run_ticks
    from rtloop.runtime.safety import _filter

    dispatchers: tuple[Any, ...] = (run_ticks, mrac_step, _filter)
    for disp in dispatchers:
        try:
            if not os.path.exists(disp._cache._cache_file._index_path):
                return False
        except AttributeError:  # a numba without these internals: say nothing rather than guess
            return True
    return True


def _controllers(rig: Rig, live: bool) -> dict[str, Controller]:
    """The run's controllers: with a control endpoint every one of the rig's a live setting may switch to
    (the configured one first), else the configured one alone."""
    if live:
        return build_controllers(rig)
    return {str(rig.config.controller.kind): build_controller(rig)}


def warm_python_kernels(rig: Rig, live: bool, controllers: dict[str, Controller] | None = None) -> None:
    """Compile (or load from numba's cache) the kernels Python calls, on scratch objects: the controllers'
    steps (of ``controllers``, else :func:`_controllers`), the supervisor's, the jitter monitor's and the
    recorder's."""
    from drivers.base import Measurement
    from rtloop.runtime.jitter import JitterMonitor
    from rtloop.runtime.safety import Supervisor
    from rtloop.telemetry.recorder import TickRing

    cfg = rig.config
    for controller in (controllers if controllers is not None else _controllers(rig, live)).values():
        with contextlib.suppress(Exception):  # a controller that fails here fails again in the run
            controller.step(cfg.reference.build(rig.base_dir).value(0.0), Measurement())
            controller.reset()
    Supervisor(cfg.safety, cfg.loop.period_s).warm_up()
    JitterMonitor().warm_up()
    ring = TickRing(2, 2)
    ring.warm_up()
    ring.flush()


def warm_kernels(
    rig: Rig, scratch_run: bool = True, live: bool = False, helper: bool = False
) -> tuple[dict[str, Controller], int]:
    """Build the rig's controllers (:func:`_controllers`) and compile (or load from numba's cache) every
    kernel the run calls: :func:`warm_python_kernels` and, for an in-process driver, three ticks of the
    rig on the virtual clock (the plant, and the compiled tick when the run gets it: its one
    specialisation serves runs with and without a control plane). ``scratch_run`` False (a warm start):
    the controllers alone; the run loads the cached kernels it calls itself, which costs the same there.
    ``helper`` (a cold start of an in-process driver, on two CPUs or more): a second process compiles
    beside this one (:mod:`rtloop.app.compile_helper`): :func:`warm_python_kernels` while this one builds
    the plant, then the tick's callees from the far end; :func:`warm_python_kernels` then runs here too
    (loads, mostly). Also returns how many kernels the helper compiled."""
    in_process = rig.config.driver.kind == "sim"
    second = None
    if scratch_run and helper and in_process and len(os.sched_getaffinity(0)) > 1:  # one CPU: no gain
        from rtloop.app.compile_helper import CompileHelper, TickCompileHelp

        second = CompileHelper(rig, live)  # first: it starts while this process builds the controllers
    try:
        controllers = _controllers(rig, live)
        if not scratch_run:  # warm: the run loads what it calls itself (the compiled tick needs less)
            return controllers, 0
        helped = 0
        if second is None:
            warm_python_kernels(rig, live, controllers)
            if in_process:
                _scratch_run(rig)
        else:
            from rtloop.runtime.compiled import run_ticks

            with TickCompileHelp(run_ticks, second):
                _scratch_run(rig)
            second.wait_python_half(HELPER_WAIT_S)
            helped = second.close()
            warm_python_kernels(rig, live, controllers)  # loads, unless the helper left some undone
        return controllers, helped
    finally:
        if second is not None:
            second.close()


HELPER_WAIT_S = 120.0
"""How long a cold start waits, once its plant and tick are compiled, for the compile helper to finish the
kernels Python calls (s); past it, the run compiles what the helper has not saved yet itself."""


def _scratch_run(rig: Rig) -> None:
    """Three ticks of ``rig`` on the virtual clock, through the daemon, on a scratch driver."""
    from rtloop.runtime.daemon import Daemon

    cfg = rig.config
    loop = cfg.loop.model_copy(update={"clock": "virtual", "duration_s": 3 * cfg.loop.period_s})
    scratch = Rig(cfg.model_copy(update={"loop": loop}), rig.driver_settings, rig.path, rig.raw)
    clock = build_clock(scratch)
    Daemon(scratch, build_driver(scratch, clock), build_controller(scratch), clock, stream=None).run()


class _CompileProgress:
    """What a cold start has compiled so far (:class:`rtloop.jitcache.CompileCount`), told on ``stream``:
    a tqdm counter at a terminal, else a line every :data:`PROGRESS_EVERY_S`; the last line says how
    many."""

    def __init__(self, stream: TextIO) -> None:
        from rtloop.jitcache import CompileCount

        self.stream = stream
        self.counted = CompileCount()
        self.told = 0.0
        self.bar: Any = None
        if getattr(stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self.bar = tqdm(desc="rtloop: compiling", unit=" kernels", file=stream, leave=False)

    @property
    def count(self) -> int:
        return self.counted.count

    def tell(self, elapsed_s: float) -> None:
        if self.bar is not None:
            self.bar.update(self.count - self.bar.n)
        elif elapsed_s - self.told >= PROGRESS_EVERY_S:
            self.told = elapsed_s
            self.stream.write(f"rtloop: {self.count} kernels compiled in {elapsed_s:.0f} s so far\n")
            self.stream.flush()

    def close(self) -> None:
        self.counted.close()
        if self.bar is not None:
            self.bar.close()


PROGRESS_EVERY_S = 5.0
"""How often a cold start away from a terminal says how far its compiling has got (s)."""


def _prepare(
    rig: Rig, stop: StopRequest, stream: TextIO | None, live: bool, cold: bool
) -> dict[str, Controller] | None:
    """:func:`warm_kernels` in a helper thread while this one watches for a stop (``cold``: numba's cache
    lacks the run's kernels, and this one tells how far the compiling has got); the controllers, or None
    when a stop came first (the helper is then abandoned)."""
    result: list[Any] = []
    done = threading.Event()

    def work() -> None:
        try:
            result.append(warm_kernels(rig, scratch_run=cold, live=live, helper=cold))
        except BaseException as exc:  # handed back to the caller's thread
            result.append(exc)
        finally:
            done.set()

    t0 = time.monotonic()
    progress = None
    if cold and stream is not None:
        stream.write(
            f"rtloop: compiling kernels (first run only, about {COLD_COMPILE_S} s, longer on a busy "
            "machine; cached for the next runs); Ctrl-C or SIGTERM stops\n"
        )
        stream.flush()
        progress = _CompileProgress(stream)
    th = threading.Thread(target=work, name="rtloop-compile", daemon=True)
    th.start()
    try:
        while not done.is_set() and not stop.requested:
            done.wait(0.05)  # a signal's handler runs in this thread between the waits
            if progress is not None:
                progress.tell(time.monotonic() - t0)
    finally:
        if progress is not None:
            progress.close()
    if stop.requested and not done.is_set():
        _abandoned.append(th)
        return None
    out = result[0]
    if isinstance(out, BaseException):
        raise out
    controllers, helped = out
    if progress is not None and stream is not None:
        also = f", and {helped} in a second process" if helped else ""
        stream.write(
            f"rtloop: kernels compiled in {time.monotonic() - t0:.1f} s ({progress.count} kernels{also})\n"
        )
        stream.flush()
    return dict(controllers)


def abandoned_work() -> bool:
    """True when a compilation was left running by a stop (leave with ``os._exit`` then)."""
    return any(t.is_alive() for t in _abandoned)


def run_rig(
    rig: Rig,
    record_path: Path | None = None,
    quiet: bool = False,
    control: Any = None,
    wait_start: bool = False,
    on_listen: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], int]:
    """One run of ``rig`` as ``rtloop run`` does it: clock, driver, controller, daemon; the summary (the
    object ``--json`` prints) and the exit status. ``quiet``: no status stream and no signal handlers (for
    runs inside tune and bench workers). ``control``: the endpoint (:func:`control_endpoint`; None: no
    endpoint), with every controller of the rig ready to switch to; ``wait_start``: arm only on
    ``start``; ``on_listen(endpoint)`` once the endpoint serves."""
    early = _EarlyStop()
    stream = None if quiet else sys.stderr
    live = control is not None and control.kind != "off"
    with contextlib.nullcontext() if quiet else stop_on_signals(early):
        lean_cache_loads()
        from rtloop.app.compile_helper import TickCompileHelp
        from rtloop.runtime.daemon import Daemon  # after the rig file is known good: numba
        from rtloop.runtime.loop import StopRequest

        stop = StopRequest()
        early.hand_to(stop)
        cold = not kernels_cached()
        if cold:
            skip_numba_blas_probe()
        # quiet runs (tune, bench workers) run many times in one process: the kernels are compiled by then
        controllers = _controllers(rig, live) if quiet else _prepare(rig, stop, stream, live, cold)
        clock = build_clock(rig)
        driver = build_driver(rig, clock)
        return Daemon(
            rig,
            driver,
            next(iter(controllers.values())) if controllers else None,
            clock,
            record_path=record_path,
            stream=stream,
            install_signals=not quiet,
            stop=stop,
            controllers=controllers if live else None,
            control=control,
            wait_start=wait_start,
            on_listen=on_listen,
            tick_help=None if quiet else TickCompileHelp,  # a DAQ card's tick compiles in the daemon
        ).run()
