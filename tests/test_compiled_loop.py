"""The compiled tick (``rtloop.runtime.compiled``) runs the same run as the Python loop: the same ticks,
recording and summary on the virtual clock, the same faults and stops, with or without the control
endpoint; and who gets it (the default rig with its endpoint does), and that a run that cannot have it
says why. The control plane's own behaviour on both loops: tests/test_control_plane.py."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtloop.app.run import run_rig
from rtloop.config import embedded_rig, load_rig
from rtloop.telemetry.recording import read_recording

VIRTUAL = ["loop.clock='virtual'", "loop.duration_s=0.3"]


def _both(
    tmp_path: Path, extra: list[str], control: bool = False
) -> dict[str, tuple[dict[str, Any], int, Any]]:
    from rtloop.runtime.endpoint import Endpoint

    out = {}
    for tick in ("python", "auto"):
        rig = load_rig(embedded_rig(), [*VIRTUAL, *extra, f"loop.tick='{tick}'"])
        rec = tmp_path / f"{tick}.rtrec"
        endpoint = Endpoint("unix", tmp_path / f"{tick}.sock") if control else None
        summary, code = run_rig(rig, rec, quiet=True, control=endpoint)
        out[tick] = (summary, code, read_recording(rec))
    return out


def _same_run(runs: dict[str, tuple[dict[str, Any], int, Any]]) -> None:
    (sp, cp, rp), (sc, cc, rc) = runs["python"], runs["auto"]
    assert sp["tick"] == "python" and sc["tick"] == "compiled"
    assert cp == cc
    for key in ("ticks", "skipped_ticks", "overruns", "outcome", "final_u_v", "tracking", "stop"):
        assert sp[key] == sc[key], key
    assert [(t["from"], t["to"], t["why"]) for t in sp["transitions"]] == [
        (t["from"], t["to"], t["why"]) for t in sc["transitions"]
    ]
    assert [f["kind"] for f in sp["faults"]] == [f["kind"] for f in sc["faults"]]
    assert rp.n_ticks == rc.n_ticks
    for col in rp.columns:
        if col == "compute_us":  # real compute time, measured on each path
            continue
        np.testing.assert_array_equal(rp.columns[col], rc.columns[col], err_msg=col)


@pytest.mark.parametrize(
    "extra",
    [
        [],
        ["controller.kind='pid'"],
        ["reference.kind='triangle'"],
        ["controller.delay_filter_s=1.5e-4"],  # the default rig's delay compensation, its lead filtered
        ["controller.delay_compensation='none'"],  # the paper's law alone
        # the repetitive correction: the sine repeats from 0.22 s (after its fade-in), learns from 0.24 s
        ["controller.repetitive='reference'", "reference.freq_hz=50.0", "loop.duration_s=0.6"],
    ],
)
def test_same_run_on_both_paths(tmp_path: Path, extra: list[str]) -> None:
    runs = _both(tmp_path, extra)
    _same_run(runs)
    assert runs["auto"][0]["outcome"] == "ok" and runs["auto"][0]["ticks"] > 3000


def test_the_default_rig_with_its_control_endpoint_gets_the_compiled_tick(tmp_path: Path) -> None:
    runs = _both(tmp_path, [], control=True)
    _same_run(runs)
    summary = runs["auto"][0]
    assert summary["control"] is not None and summary["controller_final"] == "mrac"
    assert summary["tick_why"] is None
    assert not any("Python loop" in w for w in summary["warnings"])


def test_same_fault_on_both_paths(tmp_path: Path) -> None:
    # an envelope the stage leaves once it moves: the same fault, tick and ramp-down on both paths
    runs = _both(tmp_path, ["safety.x_max_um=30.0"])
    _same_run(runs)
    summary, code, _ = runs["auto"]
    assert code == 3 and [f["kind"] for f in summary["faults"]] == ["envelope"]


@pytest.mark.parametrize(
    ("extra", "why", "warned"),
    [
        (["loop.tick='python'"], "loop.tick = 'python'", False),
        (["driver.inject_nan_at_s=0.1"], "injects faults", True),  # fault injection stays in Python
        (["reference.kind='chirp'", "reference.f1_hz=10.0", "reference.sweep_s=1.0"], "Chirp", True),
    ],
)
def test_python_loop_where_there_is_no_compiled_tick(
    tmp_path: Path, extra: list[str], why: str, warned: bool
) -> None:
    rig = load_rig(embedded_rig(), [*VIRTUAL, *extra])
    summary, _ = run_rig(rig, None, quiet=True)
    assert summary["tick"] == "python" and why in summary["tick_why"]
    said = [w for w in summary["warnings"] if "the Python loop runs this rig" in w]
    assert bool(said) == warned and (not said or why in said[0])


_COVERED = r"""
import pickle, sys
from numba.core import event
from rtloop.runtime.compiled_tick import callee_signatures, run_ticks
arg_types = pickle.loads(bytes.fromhex(sys.argv[1]))
for dispatcher, sig in callee_signatures(arg_types):
    dispatcher.compile(sig)
stack, inside = [], []
class Listener(event.Listener):
    def on_start(self, ev):
        f = ev.data["dispatcher"].py_func
        # ours, but not the driver's dispatch shims (one call each), which numba types inside the tick
        shim = f.__qualname__.split(".")[0] in ("_driver_read", "_driver_write")
        if stack and not shim and f.__module__.split(".")[0] in ("rtloop", "sim_backends", "drivers"):
            inside.append(f"{f.__module__}.{f.__qualname__} {ev.data['args']}")
        stack.append(f)
    def on_end(self, ev):
        stack.pop()
event.register("numba:compile", Listener())
run_ticks.compile(arg_types)
print("\n".join(inside))
"""


def assert_callees_cover(arg_types: tuple[Any, ...], tmp_path: Path) -> None:
    """In a fresh process with an empty cache: with the kernels of ``callee_signatures(arg_types)``
    compiled first, compiling ``run_ticks`` on ``arg_types`` compiles none of ours."""
    import os
    import pickle
    import subprocess
    import sys

    from tests.conftest import ROOT

    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_CACHE_DIR=str(tmp_path / "cold"))
    env.pop("RTLOOP_JITCACHE_DIR", None)
    proc = subprocess.run(
        [sys.executable, "-c", _COVERED, pickle.dumps(tuple(arg_types)).hex()],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "", proc.stdout


def test_the_compile_helpers_list_covers_every_kernel_the_tick_calls(tmp_path: Path) -> None:
    """With the kernels of ``callee_signatures`` compiled first, compiling the tick itself compiles none
    of ours (an omitted callee, or one listed with other types than the tick calls it with, would be).
    The simulated rig's specialisations; the DAQ card's: tests/test_compiled_daq.py."""
    from numba.core import types

    from rtloop.runtime.compiled_tick import run_ticks

    rig = load_rig(embedded_rig(), [*VIRTUAL, "loop.tick='auto'"])
    assert run_rig(rig, quiet=True)[0]["tick"] == "compiled"
    sims = [sig for sig in run_ticks.signatures if not isinstance(sig[4], types.NoneType)]
    assert sims
    for arg_types in sims:  # this run's, and any other this process has loaded
        assert_callees_cover(tuple(arg_types), tmp_path)
