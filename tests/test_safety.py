"""The safety supervisor: limits and slew for any controller output, each fault kind, the state machine."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import STATUS_DEVICE_ERROR, STATUS_SATURATED, STATUS_STALE, HardwareLimits
from rtloop.config import SafetyConfig
from rtloop.runtime import safety as S
from rtloop.runtime.safety import Supervisor

PERIOD = 1e-3

any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, 5e-324]),
)


def _sup(**kw: float) -> Supervisor:
    cfg = SafetyConfig(**{"u_min_v": -20.0, "u_max_v": 120.0, "slew_v_per_s": 1e4, "ramp_s": 0.01, **kw})
    sup = Supervisor(cfg, PERIOD)
    sup.arm()
    return sup


def _check_limits_and_slew(sup: Supervisor, outs: list[float], times: list[float], u0: float) -> None:
    prev_u, prev_t = u0, None
    for u, t in zip(outs, times, strict=True):
        assert sup.u_min_v <= u <= sup.u_max_v
        dt = PERIOD if prev_t is None else min(max(t - prev_t, 0.0), PERIOD)
        assert abs(u - prev_u) <= sup.config.slew_v_per_s * dt * (1 + 1e-12) + 1e-9
        prev_u, prev_t = u, t


@settings(max_examples=300, deadline=None)
@given(
    outputs=st.lists(any_float, min_size=1, max_size=60),
    dts=st.lists(st.floats(0.0, 3 * PERIOD), min_size=60, max_size=60),
    u_min=st.floats(-200.0, 100.0),
    span=st.floats(1e-3, 300.0),
    slew=st.floats(1.0, 1e7),
)
def test_any_controller_output_stays_in_limits_and_slew(
    outputs: list[float], dts: list[float], u_min: float, span: float, slew: float
) -> None:
    cfg = SafetyConfig(u_min_v=u_min, u_max_v=u_min + span, slew_v_per_s=slew, safe_v=u_min, ramp_s=0.0)
    sup = Supervisor(cfg, PERIOD)
    sup.arm()
    t, times, outs = 0.0, [], []
    for u_raw, dt in zip(outputs, dts, strict=False):
        t += dt
        times.append(t)
        outs.append(sup.filter(u_raw, 1.0, 0, t))
    _check_limits_and_slew(sup, outs, times, cfg.safe_v)


@settings(max_examples=200, deadline=None)
@given(
    outputs=st.lists(any_float, min_size=1, max_size=40),
    xs=st.lists(any_float, min_size=40, max_size=40),
    statuses=st.lists(
        st.sampled_from([0, 0, 0, STATUS_STALE, STATUS_SATURATED, STATUS_DEVICE_ERROR]),
        min_size=40,
        max_size=40,
    ),
    ok=st.lists(st.booleans(), min_size=40, max_size=40),
)
def test_limits_hold_whatever_the_sensor_does(
    outputs: list[float], xs: list[float], statuses: list[int], ok: list[bool]
) -> None:
    sup = _sup(stale_ticks=3, stuck_ticks=3, max_driver_timeouts=2)
    times, outs = [], []
    for k, u_raw in enumerate(outputs):
        t = (k + 1) * PERIOD
        times.append(t)
        outs.append(sup.filter(u_raw, xs[k], statuses[k], t, ok[k]))
    _check_limits_and_slew(sup, outs, times, sup.safe_v)


def test_clamp_flags_and_slew_limited_ramp_up() -> None:
    sup = _sup(slew_v_per_s=1e4)  # 10 V per 1 ms tick
    u = [sup.filter(1e308, 0.0, 0, (k + 1) * PERIOD) for k in range(15)]
    assert u[:3] == pytest.approx([10.0, 20.0, 30.0])
    assert u[-1] == 120.0  # clamped to u_max_v, reached at the slew limit
    assert int(sup.flags) & S.FLAG_CLAMPED
    assert sup.state_name == "running" and not sup.faulted


def test_hardware_limits_narrow_the_range() -> None:
    cfg = SafetyConfig(u_min_v=-20.0, u_max_v=120.0, slew_v_per_s=1e9)
    sup = Supervisor(cfg, PERIOD, HardwareLimits(0.0, 100.0))
    sup.arm()
    assert sup.filter(500.0, 0.0, 0, PERIOD) == 100.0
    assert sup.filter(-500.0, 0.0, 0, 2 * PERIOD) == 0.0


def _run_until_fault(
    sup: Supervisor, x_of_k: object, status_of_k: object = None, u: float = 50.0, n: int = 400
) -> int:
    for k in range(n):
        x = x_of_k(k)  # type: ignore[operator]
        status = status_of_k(k) if status_of_k else 0  # type: ignore[operator]
        sup.filter(u, x, status, (k + 1) * PERIOD)
        if sup.faulted:
            return k
    return -1


@pytest.mark.parametrize(
    ("kind", "x", "status"),
    [
        ("sensor_nonfinite", lambda k: math.nan if k >= 10 else 1.0, None),
        ("sensor_nonfinite", lambda k: -math.inf if k >= 10 else 1.0, None),
        ("device_error", lambda k: 1.0, lambda k: STATUS_DEVICE_ERROR if k >= 10 else 0),
        ("sensor_saturated", lambda k: 1.0, lambda k: STATUS_SATURATED if k >= 10 else 0),
        ("envelope", lambda k: 1.0 + k, None),
    ],
)
def test_sensor_faults_latch_at_once(kind: str, x: object, status: object) -> None:
    sup = _sup(x_min_um=-5.0, x_max_um=20.0)
    k = _run_until_fault(sup, x, status)
    assert sup.faults[0].kind == kind
    assert k == (20 if kind == "envelope" else 10)
    assert sup.faults[0].t_s == pytest.approx((k + 1) * PERIOD)
    assert sup.state_name == "fault"


def test_stale_sensor_after_stale_ticks() -> None:
    sup = _sup(stale_ticks=50)
    k = _run_until_fault(sup, lambda k: 0.001 * k, lambda k: STATUS_STALE if k >= 100 else 0)
    assert sup.faults[0].kind == "stale_sensor" and k == 149


def test_stuck_sensor_only_while_u_moves() -> None:
    # x frozen while u stays put: not stuck (a stage at rest reads the same value)
    sup = _sup(stuck_ticks=100, stuck_min_du_v=1.0)
    for k in range(500):
        sup.filter(5.0, 0.1 * k if k < 20 else 3.25, 0, (k + 1) * PERIOD)
    assert not sup.faulted
    # x frozen while u sweeps: stuck after stuck_ticks
    sup = _sup(stuck_ticks=100, stuck_min_du_v=1.0)
    k_fault = -1
    for k in range(500):
        x = 0.01 * k if k < 50 else 0.49
        sup.filter(5.0 + 0.1 * k, x, 0, (k + 1) * PERIOD)
        if sup.faulted:
            k_fault = k
            break
    assert sup.faults[0].kind == "stuck_sensor"
    assert k_fault == 49 + 100
    assert "frozen at 0.49" in sup.faults[0].detail


def test_controller_nonfinite_faults_and_ramps_to_safe() -> None:
    sup = _sup(slew_v_per_s=1e5, ramp_s=0.01, safe_v=0.0)
    for k in range(20):
        sup.filter(80.0, 1.0, 0, (k + 1) * PERIOD)
    assert sup.u_v == 80.0
    outs = []
    for k in range(20, 60):
        outs.append(sup.filter(math.nan, 1.0, 0, (k + 1) * PERIOD))
    assert sup.faults[0].kind == "controller_nonfinite"
    # 80 V → 0 V over ramp_s = 10 ms: 8 V per tick, then stopped at safe_v
    assert outs[0] == pytest.approx(72.0)
    assert outs[8] == pytest.approx(8.0)
    assert outs[9] == pytest.approx(0.0, abs=1e-9)  # dt of each tick is t − t_prev, rounded
    assert outs[10] == 0.0 and sup.state_name == "stopped"
    assert [t.new for t in sup.transitions] == ["armed", "running", "fault", "stopped"]


def test_fault_ramp_never_faster_than_slew() -> None:
    sup = _sup(slew_v_per_s=1e3, ramp_s=0.0)  # ramp_s 0: as fast as the slew limit allows
    for k in range(200):
        sup.filter(100.0, 1.0, 0, (k + 1) * PERIOD)
    sup.trip("overrun", 0.2, "test")
    outs = [sup.filter(100.0, 1.0, 0, 0.2 + (k + 1) * PERIOD) for k in range(150)]
    assert outs[0] == pytest.approx(99.0)
    steps = [abs(b - a) for a, b in itertools.pairwise(outs)]
    assert max(steps) <= 1.0 + 1e-9
    assert outs[-1] == 0.0


def test_driver_timeouts_in_a_row() -> None:
    sup = _sup(max_driver_timeouts=3)
    sup.filter(10.0, 1.0, 0, PERIOD)
    sup.filter(10.0, 1.0, 0, 2 * PERIOD, sample_ok=False)
    sup.filter(10.0, 1.0, 0, 3 * PERIOD, sample_ok=False)
    sup.filter(10.0, 1.0, 0, 4 * PERIOD)  # a good read resets the count
    for k in range(5, 8):
        u = sup.filter(10.0, 1.0, 0, k * PERIOD, sample_ok=False)
    assert sup.faults[0].kind == "driver_timeout"
    assert sup.faults[0].t_s == pytest.approx(7 * PERIOD)
    assert u <= 10.0


def test_hold_on_timeout_keeps_output() -> None:
    sup = _sup()
    u1 = sup.filter(10.0, 1.0, 0, PERIOD)
    u2 = sup.filter(90.0, 1.0, 0, 2 * PERIOD, sample_ok=False)
    assert u2 == u1 and int(sup.flags) & S.FLAG_HOLD


def test_stop_ramps_and_ends_stopped_without_fault() -> None:
    sup = _sup(slew_v_per_s=1e6, ramp_s=0.005)
    for k in range(10):
        sup.filter(50.0, 1.0, 0, (k + 1) * PERIOD)
    sup.stop(0.01, "end of the run")
    outs = [sup.filter(50.0, 1.0, 0, 0.01 + (k + 1) * PERIOD) for k in range(10)]
    assert outs[:5] == pytest.approx([40.0, 30.0, 20.0, 10.0, 0.0])
    assert sup.done and not sup.faulted
    assert [t.new for t in sup.transitions] == ["armed", "running", "stopping", "stopped"]


def test_first_fault_latches_second_is_listed() -> None:
    sup = _sup()
    sup.filter(10.0, 1.0, 0, PERIOD)
    sup.filter(10.0, math.nan, 0, 2 * PERIOD)
    sup.trip("driver_error", 2 * PERIOD, "port closed")
    assert [f.kind for f in sup.faults] == ["sensor_nonfinite", "driver_error"]
    assert sup.state_name == "fault"


def test_bad_trip_kind_refused() -> None:
    with pytest.raises(ValueError):
        _sup().trip("gremlins", 0.0, "")


def test_disjoint_hardware_range_refused() -> None:
    with pytest.raises(ValueError, match="do not overlap"):
        Supervisor(
            SafetyConfig(u_min_v=200.0, u_max_v=300.0, safe_v=200.0), PERIOD, HardwareLimits(0.0, 100.0)
        )
