"""``rtloop bench loop``'s allocation measurement (:mod:`rtloop.bench.loop`, measurement 4): the Python
allocations the loop keeps per tick, on either loop, with or without the control plane."""

from __future__ import annotations

import gc
import threading
import tracemalloc
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtloop.runtime.clock import VirtualClock
from rtloop.runtime.jitter import JitterMonitor
from rtloop.runtime.loop import FixedRateLoop, StopRequest
from rtloop.runtime.safety import Supervisor
from rtloop.telemetry.recorder import Recorder

if TYPE_CHECKING:
    from rtloop.bench.loop import LoopBench


def kernel_call_filter() -> tracemalloc.Filter:
    """A filter that leaves out the blocks made in C during the call into the compiled tick (the most
    recent frame is the ``run_ticks(...)`` line of ``CompiledLoop._ticks``): numba's handling of the call's
    arguments. tracemalloc keeps 40–440 of them (53–62 bytes each) for 40 calls, while numba's own
    counters (:func:`nrt_counts`) show every allocation of the call freed; their number follows the
    calls and rises and falls between measurements of either length, so they count nothing per tick."""
    import inspect

    from rtloop.runtime import compiled

    lines, first = inspect.getsourcelines(compiled.CompiledLoop._ticks)
    at = [first + i for i, line in enumerate(lines) if "= run_ticks(" in line]
    if len(at) != 1:
        raise RuntimeError(f"expected one call of run_ticks in CompiledLoop._ticks, found {len(at)}")
    return tracemalloc.Filter(False, compiled.__file__, at[0])


def nrt_counts() -> tuple[int, int]:
    """numba's runtime's allocations and frees since its counters were switched on (here, at the first
    call): every array a compiled kernel makes or is handed goes through them."""
    # the module numba's own tests switch its counters on with (a C extension: no attribute stubs)
    from numba.core.runtime import _nrt_python  # type: ignore[attr-defined]

    if not _nrt_python.memsys_stats_enabled():
        _nrt_python.memsys_enable_stats()
    return int(_nrt_python.memsys_get_stats_alloc()), int(_nrt_python.memsys_get_stats_free())


def allocation(bench: LoopBench, tmp: Path, tick: str = "python", control: bool = False) -> dict[str, Any]:
    """Blocks kept after runs of two lengths on the virtual clock (``tick``: ``python``, or ``auto`` for
    the compiled tick; the kernels' own memory is preallocated numpy arrays, and tracemalloc sees only
    Python's heap). ``control``: with the control plane attached and a thread publishing a change
    whenever the last one was applied (as the server does)."""

    def blocks_after(n: int) -> tuple[int, int]:
        rig = bench._rig(1000.0, 3600.0, "virtual", realtime=False)
        clock = VirtualClock()
        driver = bench.make_driver(rig, clock)
        controller = bench.make_controller(rig)
        with driver:
            sup = Supervisor(rig.config.safety, rig.config.loop.period_s, driver.limits)
            jm = JitterMonitor()
            # a ring that holds the whole run: on the virtual clock the compiled tick outruns the
            # writer thread, and a full ring would fault the run (events allocate; ticks must not)
            rec = Recorder(tmp / f"alloc{n}.rtrec", {}, block_ticks=100, ring_blocks=n // 100 + 16)
            rec.start()
            reference: Any = rig.config.reference.build(rig.base_dir)
            ctrl: Any = controller
            plane = None
            if control:
                from rtloop.runtime.control import ControlPlane, LiveController, LiveReference
                from rtloop.runtime.live import LiveSettings

                blend = rig.config.control.blend_s
                kind = rig.config.controller.kind
                reference = LiveReference(reference, rig.config.reference, blend)
                ctrl = LiveController({kind: controller}, kind, sup.st, blend)
                live = LiveSettings(rig.config, [kind], blend)
                plane = ControlPlane(sup, reference, ctrl, StopRequest(), live.payload())
            args: dict[str, Any] = {
                "clock": clock,
                "driver": driver,
                "controller": ctrl,
                "reference": reference,
                "supervisor": sup,
                "jitter": jm,
                "period_s": rig.config.loop.period_s,
                "duration_s": None,
                "recorder": rec,
                "control": plane,
            }
            from rtloop.runtime.compiled import compiled_loop_for

            compiled, _ = compiled_loop_for(mode=tick, **args)
            loop: Any = compiled if compiled is not None else FixedRateLoop(**args)
            if compiled is not None:
                compiled.warm_up()
            else:
                sup.warm_up()
                jm.warm_up()
                rec.ring.warm_up()
                if plane is not None:
                    plane.warm_up()
            ctrl.reset()
            sup.arm()
            loop.run(max_ticks=200)  # warm: first-call caches, the file's buffer
            done = threading.Event()

            def changer() -> None:
                from rtloop.runtime import control as C

                k = (900.0, 1000.0)
                i = 0
                while plane is not None and not done.is_set():
                    if not plane.pending:
                        i += 1
                        plane.publish({C.F_K: k[i % 2]}, C.M_GAINS)
                    done.wait(0.0005)

            th = threading.Thread(target=changer, daemon=True)
            if plane is not None:
                th.start()
            gc.collect()
            tracemalloc.start(25)
            before = tracemalloc.take_snapshot()
            loop.run(max_ticks=n)
            after = tracemalloc.take_snapshot()
            tracemalloc.stop()
            done.set()
            if plane is not None:
                th.join()
            rec.close()
        # the writer thread packs and frees blocks while the loop runs (its frames start in
        # threading.py): count what the loop thread keeps
        keep = [
            tracemalloc.Filter(False, tracemalloc.__file__),
            tracemalloc.Filter(False, threading.__file__, all_frames=True),
            kernel_call_filter(),
        ]
        diff = after.filter_traces(keep).compare_to(before.filter_traces(keep), "filename")
        return sum(d.count_diff for d in diff), sum(d.size_diff for d in diff)

    n1 = max(200, bench.alloc_ticks // 10)
    n2 = n1 + bench.alloc_ticks
    b1, s1 = blocks_after(n1)
    b2, s2 = blocks_after(n2)
    return {
        "tick": tick,
        "control": control,
        "ticks": [n1, n2],
        "net_blocks": [b1, b2],
        "net_bytes": [s1, s2],
        "net_blocks_per_tick": (b2 - b1) / (n2 - n1),
        "net_bytes_per_tick": (s2 - s1) / (n2 - n1),
    }
