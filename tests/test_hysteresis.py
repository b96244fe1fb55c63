"""The hysteresis core: play operator (1), PI (2), RDPI (3)–(4), H2 (8), Λ (9), CRPI (10),
inverse (27)–(29)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtloop.hysteresis import (
    CouplingNetwork,
    DeadZoneOutput,
    HysteresisModel,
    NotInvertibleError,
    PlayOperatorBank,
    RateDependentPI,
    inverse_parameters,
)


def _path(turns: list[float], per_segment: int) -> np.ndarray:
    """A piecewise-linear input through ``turns``, ``per_segment`` samples per segment."""
    pts = [np.linspace(a, b, per_segment, endpoint=False) for a, b in itertools.pairwise(turns)]
    return np.r_[np.concatenate(pts), turns[-1]]


def _pi(n: int = 8, seed: int = 0, span: float = 100.0) -> HysteresisModel:
    rng = np.random.default_rng(seed)
    r = np.arange(n) / n * span
    w = rng.uniform(0.0, 0.05, n)
    w[0] = 0.2
    return HysteresisModel("pi", RateDependentPI.classical(r, w))


def _crpi(seed: int = 0) -> HysteresisModel:
    """A CRPI with every part present: rate-dependent H1, S, rate-dependent H2, Λ."""
    rng = np.random.default_rng(seed)
    n1, n2, h = 10, 6, 8
    r1 = np.arange(n1) / n1 * 100.0
    b1 = rng.uniform(0.0, 0.04, n1)
    b1[0] = 0.2
    k1 = rng.uniform(-2e-7, 2e-7, n1)
    h1 = RateDependentPI(r1, b1, k1, center=0.0, rate_tau_s=5e-4, rate_range=(-2e4, 2e4))
    r2 = np.arange(n2) / n2 * 60.0
    h2 = RateDependentPI(
        r2, -rng.uniform(0.001, 0.01, n2), rng.uniform(-1e-6, 1e-6, n2), 0.0, 5e-4, (-1e4, 1e4)
    )
    net = CouplingNetwork(
        rng.normal(0, 1, h),
        rng.normal(0, 1, h),
        rng.normal(0, 0.5, h),
        rng.normal(0, 0.3, h),
        0.0,
        u_center=50.0,
        u_scale=30.0,
        f_center=0.0,
        f_scale=30.0,
        out_scale_um=0.4,
    )
    S = DeadZoneOutput(np.array([-5.0, 4.0, 12.0]), np.array([0.9, 1.0, 1.1, 1.3]))
    return HysteresisModel("crpi", h1, S, h2, net, offset_um=-1.0)


# ------------------------------------------------------------------------------------------- play (1)
def test_play_operator_explicit_initial_state_and_definition() -> None:
    bank = PlayOperatorBank([0.0, 1.0, 2.0], y0=[0.0, 0.5, -2.0])
    y = bank.step(0.0).copy()
    # y = max(v − r, min(v + r, y0)): r=1 keeps 0.5; r=2 keeps −2 (inside [−2, 2])
    np.testing.assert_array_equal(y, [0.0, 0.5, -2.0])
    y = bank.step(3.0).copy()
    np.testing.assert_array_equal(y, [3.0, 2.0, 1.0])
    bank.reset()
    np.testing.assert_array_equal(bank.y, [0.0, 0.5, -2.0])


@given(st.lists(st.floats(-100, 100), min_size=2, max_size=200), st.integers(0, 3))
@settings(max_examples=60, deadline=None)
def test_play_streaming_equals_batch_and_stays_within_r(values: list[float], seed: int) -> None:
    rng = np.random.default_rng(seed)
    r = np.sort(rng.uniform(0, 50, 6))
    y0 = rng.uniform(-10, 10, 6)
    bank = PlayOperatorBank(r, y0)
    v = np.asarray(values)
    Y = bank.batch(v)
    streamed = np.array([bank.step(x).copy() for x in v])
    np.testing.assert_array_equal(Y, streamed)
    # (1) clips into [v − r, v + r]: an operator output is never farther than r from its input
    assert np.all(np.abs(Y - v[:, None]) <= r[None, :] + 1e-9)


# ------------------------------------------------------------------------------------------- PI (2)
def test_classical_pi_is_rate_independent() -> None:
    """The same path traversed at any speed (and any sampling of it) gives the same output at the turns."""
    model = _pi()
    turns = [0.0, 80.0, 20.0, 60.0, -40.0, 90.0, 10.0]
    slow = _path(turns, 37)
    fast = _path(turns, 5)
    z_slow = model.simulate(np.arange(slow.size) * 1e-3, slow)
    z_fast = model.simulate(np.arange(fast.size) * 1e-6, fast)  # a thousand times faster, coarser
    idx_slow = np.arange(len(turns)) * 37
    idx_fast = np.arange(len(turns)) * 5
    np.testing.assert_allclose(z_slow[idx_slow], z_fast[idx_fast], rtol=0, atol=1e-12)


def test_return_point_memory_and_wiping_out() -> None:
    model = _pi(seed=3)
    # return-point memory: 0 → 70 → 30 → 70 comes back to the output it had at the first 70
    u = _path([0.0, 70.0, 30.0, 70.0], 50)
    z = model.simulate(np.arange(u.size) * 1e-3, u)
    assert z[-1] == pytest.approx(z[50], abs=1e-12)
    # wiping out: 0 → 50 → 20 → 80 ends where 0 → 80 ends: the larger maximum erased the minor loop
    a = _path([0.0, 50.0, 20.0, 80.0], 40)
    b = _path([0.0, 80.0], 40)
    za = model.simulate(np.arange(a.size) * 1e-3, a)
    zb = model.simulate(np.arange(b.size) * 1e-3, b)
    assert za[-1] == pytest.approx(zb[-1], abs=1e-12)


def test_pi_output_bounded_by_weights_and_input_range() -> None:
    model = _pi(seed=5)
    rng = np.random.default_rng(1)
    u = np.clip(np.cumsum(rng.normal(0, 5, 5000)), -100, 100)
    z = model.simulate(np.arange(u.size) * 1e-3, u)
    bound = float(np.sum(np.abs(model.h1.b))) * 100.0
    assert np.all(np.abs(z) <= bound + 1e-9)


# ------------------------------------------------------------------------------------------- RDPI (3)-(4)
def test_rate_dependent_loop_widens_with_frequency() -> None:
    n = 10
    r = np.arange(n) / n * 50.0
    b = np.full(n, 0.02)
    b[0] = 0.1
    k = np.full(n, 2e-6)  # weights grow with |rate|
    k[0] = 0.0
    h1 = RateDependentPI(r, b, k, rate_tau_s=1e-4, rate_range=(-1e5, 1e5))

    def loop_area(f: float) -> float:
        t = np.arange(0, 3 / f, 1 / (2000 * f))
        u = 50 * np.sin(2 * np.pi * f * t)
        z = h1.simulate(t, np.abs(u))  # |u|: rate-dependent weights multiply positive operators
        last = t >= 2 / f
        return float(abs(np.trapezoid(z[last], np.abs(u)[last])))

    assert loop_area(50.0) > 1.2 * loop_area(1.0)


def test_rate_estimate_on_noisy_input_keeps_weights_in_range() -> None:
    r = np.arange(6) / 6 * 10.0
    h1 = RateDependentPI(r, np.full(6, 0.1), np.full(6, 1e-3), rate_tau_s=1e-3, rate_range=(-50.0, 50.0))
    rng = np.random.default_rng(0)
    t = np.arange(20000) * 1e-4
    u = 5 * np.sin(2 * np.pi * t) + rng.normal(0, 0.05, t.size)  # noise: raw rate ~700 V/s
    z = h1.simulate(t, u)
    assert np.all(np.isfinite(z))
    w_lo, w_hi = h1.weights(-1e9), h1.weights(1e9)  # clamped to the rate range
    np.testing.assert_allclose(w_lo, 0.1 - 0.05)
    np.testing.assert_allclose(w_hi, 0.1 + 0.05)


# ------------------------------------------------------------------------------------------- CRPI (10)
def test_crpi_streaming_equals_batch_bitwise() -> None:
    model = _crpi()
    t = np.arange(3000) * 2e-4
    u = 50 + 40 * np.sin(2 * np.pi * 20 * t)
    f = 30 * np.sin(2 * np.pi * 20 * t + 0.3)
    z_batch = model.simulate(t, u, f)
    model.reset()
    z_stream = np.array([model.step(u[i], f[i], t[i] - t[i - 1] if i else 0.0) for i in range(t.size)])
    np.testing.assert_array_equal(z_batch, z_stream)


def test_crpi_is_the_sum_of_its_branches() -> None:
    """(10): z = S(H1[u]) + H2[F] + Λ[u, F] + offset, each branch computed on its own."""
    model = _crpi(seed=2)
    t = np.arange(2000) * 2e-4
    u = 50 + 40 * np.sin(2 * np.pi * 10 * t)
    f = 20 * np.sin(2 * np.pi * 7 * t)
    assert model.h2 is not None and model.coupling is not None
    h1 = model.h1.simulate(t, u)
    expected = model.output(h1) + model.h2.simulate(t, f) + model.coupling(u, f) + model.offset_um
    np.testing.assert_allclose(model.simulate(t, u, f), expected, rtol=0, atol=1e-12)


def test_no_load_sensor_reads_as_no_load() -> None:
    model = _crpi()
    t = np.arange(100) * 1e-3
    u = np.linspace(0, 80, 100)
    a = model.simulate(t, u, np.full(100, np.nan))
    b = model.simulate(t, u, np.zeros(100))
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------------------- inverse
def test_inverse_parameters_known_values() -> None:
    r = np.array([0.0, 1.0, 2.0])
    w = np.array([1.0, 0.5, 0.25])
    r_inv, w_inv = inverse_parameters(r, w)
    # (28): r'_1 = w0 (r1 − r0) + w1 (r1 − r1) = 1; r'_2 = 1·2 + 0.5·1 = 2.5
    np.testing.assert_allclose(r_inv, [0.0, 1.0, 2.5])
    # (29): w'_0 = 1, w'_1 = −0.5/(1.5·1), w'_2 = −0.25/(1.75·1.5)
    np.testing.assert_allclose(w_inv, [1.0, -0.5 / 1.5, -0.25 / (1.75 * 1.5)])


def test_analytic_inverse_pi_composes_to_identity() -> None:
    """The inverse PI built from r', w' (27)–(29), run on z, returns the input that produced z."""
    model = _pi(seed=7)
    t = np.arange(4000) * 1e-3
    u = 60 * np.sin(2 * np.pi * 1.3 * t) * np.exp(-t / 3) + 20 * np.sin(2 * np.pi * 0.31 * t)
    z = model.simulate(t, u)
    r_inv, w_inv = inverse_parameters(model.h1.thresholds, model.h1.b)
    inverse_pi = RateDependentPI.classical(r_inv, w_inv)
    np.testing.assert_allclose(inverse_pi.simulate(t, z), u, atol=1e-9)


paths = st.lists(st.floats(-1.0, 1.0), min_size=5, max_size=300)


@given(paths, st.integers(0, 20))
@settings(max_examples=40, deadline=None)
def test_forward_of_inverse_is_identity_pi_rdpi(steps: list[float], seed: int) -> None:
    model = _pi(n=10, seed=seed)
    rd = HysteresisModel(
        "rdpi",
        RateDependentPI(model.h1.thresholds, model.h1.b, np.full(10, 1e-7), 0.0, 5e-4, (-1e4, 1e4)),
        DeadZoneOutput(np.array([-3.0, 2.0]), np.array([0.8, 1.0, 1.4])),
    )
    z = np.cumsum(np.asarray(steps)) * 3.0
    t = np.arange(z.size) * 1e-4
    for m in (model, rd):
        u = m.inverse().simulate(t, z)
        np.testing.assert_allclose(m.simulate(t, u), z, rtol=0, atol=1e-9)


@given(paths, st.integers(0, 20))
@settings(max_examples=30, deadline=None)
def test_forward_of_inverse_is_identity_crpi(steps: list[float], seed: int) -> None:
    model = _crpi(seed=seed)
    z = 10 + np.cumsum(np.asarray(steps)) * 2.0
    t = np.arange(z.size) * 2e-4
    f = 20 * np.sin(2 * np.pi * 5 * t)
    u = model.inverse().simulate(t, z, f)
    # Λ depends on u: resolved by a fixed point, so exact only to its tolerance
    np.testing.assert_allclose(model.simulate(t, u, f), z, rtol=0, atol=1e-4)


def test_inverse_of_forward_is_identity_pi() -> None:
    model = _pi(seed=11)
    rng = np.random.default_rng(4)
    t = np.arange(5000) * 1e-4
    u = 70 * np.sin(2 * np.pi * 3 * t) + np.cumsum(rng.normal(0, 0.5, t.size))
    z = model.simulate(t, u)
    np.testing.assert_allclose(model.inverse().simulate(t, z), u, atol=1e-8)


def test_inverse_refuses_non_positive_cumulative_weight() -> None:
    r = np.array([0.0, 1.0, 2.0])
    bad = HysteresisModel("pi", RateDependentPI.classical(r, [0.3, -0.4, 0.5]))
    with pytest.raises(NotInvertibleError, match="W_1"):
        bad.inverse()
    zero = HysteresisModel("pi", RateDependentPI.classical(r, [0.0, 0.1, 0.1]))
    with pytest.raises(NotInvertibleError, match="W_0"):
        zero.inverse()
    with pytest.raises(NotInvertibleError):
        inverse_parameters(r, [0.0, 0.1, 0.1])
    # rate dependent: positive at rest but not at the fast end of the rate range
    rd = RateDependentPI(r, [0.3, 0.1, 0.1], [0.0, -1e-3, 0.0], rate_range=(-1000.0, 1000.0))
    with pytest.raises(NotInvertibleError, match="rate"):
        HysteresisModel("rdpi", rd).inverse()
    S = DeadZoneOutput(np.array([1.0]), np.array([1.0, 0.0]))
    with pytest.raises(NotInvertibleError, match="slope"):
        HysteresisModel("pi", RateDependentPI.classical(r, [0.3, 0.1, 0.1]), S).inverse()


# ------------------------------------------------------------------------------------------- S and Λ
def test_output_operator_inverse_exact_and_basis_linear() -> None:
    S = DeadZoneOutput(np.array([-4.0, -1.0, 2.0, 6.0]), np.array([0.6, 0.9, 1.0, 1.2, 1.7]))
    h = np.linspace(-10, 12, 301)
    np.testing.assert_allclose(S.inverse(S(h)), h, atol=1e-12)
    np.testing.assert_allclose(S.basis(h) @ S.slopes, S(h), atol=1e-12)
    assert S(np.array([0.0]))[0] == 0.0
    assert np.all(np.diff(S(h)) > 0)


def test_coupling_network_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    net = CouplingNetwork(
        rng.normal(size=4),
        rng.normal(size=4),
        rng.normal(size=4),
        rng.normal(size=4),
        0.1,
        10.0,
        20.0,
        -5.0,
        15.0,
        0.7,
    )
    u = rng.uniform(-30, 50, 7)
    f = rng.uniform(-20, 10, 7)
    _, grad = net.forward_and_gradient(u, f, want_gradient=True)
    assert grad is not None
    th = net.theta()
    for j in range(th.size):
        d = np.zeros_like(th)
        d[j] = 1e-6
        num = (net.with_theta(th + d)(u, f) - net.with_theta(th - d)(u, f)) / 2e-6
        np.testing.assert_allclose(grad[:, j], num, rtol=1e-5, atol=1e-8)
