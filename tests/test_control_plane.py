"""The control plane's handover on the virtual clock: a change takes effect at the first tick boundary
after it is published, blended references stay smooth, limits tighten without a step in the output,
gain changes and controller switches are bumpless, a run can wait for start, and the tick allocates
nothing. No socket and no thread here: the handover is driven directly. Every test runs on both loops
(the Python loop and the compiled tick), and the two give the same recording to the bit."""

from __future__ import annotations

import gc
import math
import threading
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtloop.bench.loop_alloc import kernel_call_filter, nrt_counts
from rtloop.runtime import control as C
from rtloop.runtime.live import Refused
from rtloop.runtime.safety import IDLE, RUNNING
from rtloop.telemetry.recording import read_recording
from tests.control_harness import harness


@pytest.fixture(params=["python", "compiled"])
def tick(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def test_a_set_takes_effect_at_the_next_tick_boundary(tick: str) -> None:
    h = harness(tick=tick)
    h.run(300)
    for changes in (
        {"controller.k": 250.0},
        {"reference.amplitude_um": 10.0, "reference.freq_hz": 8.0},
        {"safety.u_max_v": 110.0},
        {"controller.kind": "feedforward"},
    ):
        before = h.plane.ticks
        seq = h.set(changes)
        assert not h.plane.applied(seq)  # published between ticks: nothing happened yet
        h.run(1)
        assert h.plane.applied(seq)
        tick, t_s = h.plane.applied_at()
        assert tick == before  # the first tick after it arrived: within 2 ticks
        assert t_s == pytest.approx(h.last("t_s"))
        h.run(200)
    assert h.sup.prm[C.P_U_MAX] == 110.0 and h.ctrl.name == "feedforward"


def test_reference_change_is_blended_smoothly_and_its_phase_runs_on(tick: str) -> None:
    h = harness("control.blend_s=0.1", tick=tick)
    h.run(500)
    start = h.plane.ticks
    h.set({"reference.amplitude_um": 5.0, "reference.freq_hz": 12.0, "reference.offset_um": 40.0})
    h.run(400)
    r = np.array(h.column("ref_um", start - 100))
    t = np.array(h.column("t_s", start - 100))
    assert np.all(np.diff(t) > 0)
    # no jump in x_d or its first two derivatives anywhere: the second difference stays of the size the
    # sines themselves have (a jump of 1 µm would show as 1 µm)
    d2 = np.abs(np.diff(r, 2))
    accel = max(20.0 * (2 * math.pi * 5) ** 2, 5.0 * (2 * math.pi * 12) ** 2) + 2.0 * 5.0 / 0.1**2
    peak = accel * 1e-6  # µm/s² over one 1 ms tick squared
    assert d2.max() < 3 * peak
    # after the blend: the new sine, about the new offset
    tail = r[-150:]
    assert 34.0 < tail.min() < 36.0 and 44.0 < tail.max() < 46.0
    assert not h.ref.blending
    # a second change while one blends is refused
    h.set({"reference.amplitude_um": 6.0})
    h.run(10)
    with pytest.raises(Refused, match="still blending"):
        h.live.check({"reference.amplitude_um": 7.0}, h.present())


def test_tightening_u_max_below_the_output_moves_at_the_slew_rate(tick: str) -> None:
    h = harness("safety.slew_v_per_s=20000.0", tick=tick)
    h.run(400)
    u_now = h.sup.u_v
    assert u_now > 30.0
    start = h.plane.ticks
    h.set({"safety.u_max_v": u_now - 25.0})
    h.run(50)
    u = np.array(h.column("u_v", start - 1))
    assert np.all(np.abs(np.diff(u)) <= 20000.0 * 1e-3 * (1 + 1e-9))  # never faster than the slew limit
    assert u[-1] <= u_now - 25.0 + 1e-9
    assert h.sup.prm[C.P_U_MAX] == pytest.approx(u_now - 25.0) and not h.plane.busy


def test_gain_changes_and_switches_are_bumpless(tick: str) -> None:
    h = harness(first="pid", tick=tick)
    h.run(600)

    def jump_after(changes: dict[str, object]) -> float:
        start = h.plane.ticks
        h.set(changes)
        h.run(3)
        u = h.column("u_v", start - 3)
        typical = max(abs(u[1] - u[0]), abs(u[2] - u[1]))
        return abs(u[3] - u[2]) - typical

    assert jump_after({"controller.kp_v_per_um": 1.5}) < 0.2  # a 5x gain without absorption: volts
    h.run(300)
    assert jump_after({"controller.kind": "mrac"}) < 0.5
    h.run(300)
    assert jump_after({"controller.k": 150.0, "controller.s": 30.0}) < 0.2
    h.run(300)
    assert jump_after({"controller.kind": "pid"}) < 0.5
    assert h.sup.state == RUNNING and not h.sup.faults


def test_wait_start_idles_at_safe_v_then_plays_the_reference_from_its_start(tick: str) -> None:
    h = harness(wait_start=True, tick=tick)
    h.run(200)
    assert h.sup.state == IDLE and h.sup.u_v == h.sup.safe_v
    h.plane.publish({}, C.M_CMD, C.CMD_START)
    h.run(1)
    t_start = h.last("t_s")
    h.run(300)
    assert h.sup.state == RUNNING
    # the rig's reference fades in from its own time 0 at the start, not from the loop's
    assert h.ref.value(t_start) == pytest.approx(45.0)
    h.plane.publish({}, C.M_CMD, C.CMD_HOLD)
    h.run(200)
    held = h.column("ref_um", h.plane.ticks - 50)
    assert max(held) - min(held) < 1e-9 and h.plane.holding
    h.plane.publish({}, C.M_CMD, C.CMD_STOP)
    h.run(200)
    assert h.sup.state_name == "stopped" and h.loop.stop.requested and not h.loop.stop.interrupted


def test_the_tick_allocates_nothing_with_changes_arriving(tick: str) -> None:
    h = harness(tick=tick)
    h.run(500)
    done = threading.Event()

    def changer() -> None:  # another thread, as the server is: its own allocations do not count
        k = 300.0
        while not done.is_set():
            if not h.plane.pending:
                k = 600.0 - k
                h.plane.publish({C.F_K: k}, C.M_GAINS)
            done.wait(0.001)

    keep = [
        tracemalloc.Filter(False, tracemalloc.__file__),
        tracemalloc.Filter(False, threading.__file__, all_frames=True),
        # numba's handling of each call's arguments, which tracemalloc cannot follow (40 to 440 blocks
        # left for 40 calls, at random: one CI run failed on 426 against 407); the kernel's own
        # allocations are counted below by numba's runtime instead
        kernel_call_filter(),
    ]

    def run_paced(n: int, chunks: int = 40) -> None:
        # in 40 runs of n/40 ticks, each begun with a change pending: on the virtual clock the compiled
        # tick runs 9000 ticks faster than the changer's 1 ms can fill them, and how many changes a free
        # run met depended on this machine's speed (94 in one CI run, against the 100 asserted below).
        # The same number of runs for either length: a run of the loop keeps a little of its own
        for _ in range(chunks):
            for _ in range(2000):
                if h.plane.pending:
                    break
                done.wait(0.0005)
            h.run(n // chunks)

    def kept_after(n: int) -> tuple[int, int, int]:
        """Python blocks kept, then numba's runtime's allocations and the frees it is short of."""
        gc.collect()
        a0, f0 = nrt_counts()
        tracemalloc.start(12)
        before = tracemalloc.take_snapshot()
        run_paced(n)
        after = tracemalloc.take_snapshot()
        tracemalloc.stop()
        a1, f1 = nrt_counts()
        diff = after.filter_traces(keep).compare_to(before.filter_traces(keep), "filename")
        return sum(d.count_diff for d in diff), a1 - a0, (a1 - a0) - (f1 - f0)

    th = threading.Thread(target=changer)
    th.start()
    try:
        run_paced(2000)
        (short, nrt_short, unfreed_short), (long, nrt_long, unfreed_long) = kept_after(1000), kept_after(6000)
    finally:
        done.set()
        th.join()
    # what a run keeps does not grow with its length: no allocation per tick (as `rtloop bench loop`
    # measures it), with a change applied every few ticks
    assert (long - short) / 5000 < 2e-3
    # the kernels keep no array: every one numba's runtime made was freed
    assert unfreed_short == 0 and unfreed_long == 0
    if tick == "compiled":
        # and the compiled tick makes none: what numba's runtime allocates follows the 40 calls, not the
        # 5000 ticks more (the Python loop calls kernels every tick, and each call wraps its arrays)
        assert (nrt_long - nrt_short) / 5000 < 2e-3
    assert int(h.plane.hdr[C.H_APPLIED]) > 100


def _scripted_run(tick: str, record: Path) -> tuple[list[tuple[int, float]], Any]:
    """One run through every kind of live change, at fixed ticks: the ticks and times they were applied
    at, and the run's recording."""
    h = harness("safety.slew_v_per_s=20000.0", wait_start=True, tick=tick, record=record)
    applied: list[tuple[int, float]] = []

    def then(ticks: int, changes: dict[str, Any] | None = None, cmd: int = 0) -> None:
        if changes is not None:
            h.set(changes)
        elif cmd:
            h.plane.publish({}, C.M_CMD, cmd)
        h.run(ticks)
        applied.append(h.plane.applied_at())

    then(50)  # idle, at safe_v
    then(400, cmd=C.CMD_START)
    then(150, {"controller.k": 250.0, "controller.s": 50.0})
    then(300, {"reference.amplitude_um": 8.0, "reference.freq_hz": 9.0})
    then(300, {"controller.kind": "pid"})
    then(200, {"controller.kp_v_per_um": 0.5})
    then(300, {"controller.kind": "feedforward"})
    then(300, {"controller.kind": "mrac"})
    then(200, {"safety.u_max_v": h.sup.u_v - 10.0, "safety.x_max_um": 95.0})
    then(300, {"reference.kind": "triangle", "reference.offset_um": 40.0})
    then(300, cmd=C.CMD_HOLD)
    then(300, cmd=C.CMD_START)  # resume
    then(0, cmd=C.CMD_STOP)
    h.run_until_stopped()
    h.close()
    return applied, read_recording(record)


def test_both_loops_give_the_same_recording_with_live_changes(tmp_path: Path) -> None:
    (ap, rp), (ac, rc) = (_scripted_run(t, tmp_path / f"{t}.rtrec") for t in ("python", "compiled"))
    assert ap == ac  # every change applied at the same tick and loop time
    assert rp.n_ticks == rc.n_ticks > 3000
    for col in rp.columns:
        if col == "compute_us":  # real compute time, measured on each path
            continue
        np.testing.assert_array_equal(rp.columns[col], rc.columns[col], err_msg=col)
    flags = rc.columns["flags"].astype(np.int64)
    assert (flags & 8).any()  # the stop's ramp is in it: the run ended through the stop command
