"""The per-tick kernel of the MRAC (18)–(26) with inverse-CRPI compensation, compiled by numba.

One call per tick: reference model, ẋ estimate, the backstepping law, and the CRPI inverse (25) with the
load and coupling branches, on preallocated arrays (no allocation). Layout of the controller's parameter
array ``cp`` (``C_*`` indices) and state array ``cs`` (``X_*`` indices) below; the reference model's
matrices follow the header of ``cp``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rtloop.hysteresis.kernels import S_FDOT, S_UDOT, crpi_inverse_step, rate_update
from rtloop.jitcache import kernel

FloatArray = NDArray[np.float64]

# presets of the design model ẍ = a(x, ẋ, F) + b·w
PRESET_QUASISTATIC, PRESET_STAGE, PRESET_PAPER, PRESET_FEEDFORWARD = 0, 1, 2, 3
REF_TRANSFER_FUNCTION, REF_TRAJECTORY = 0, 1

# controller parameters
C_PRESET, C_K, C_S = 0, 1, 2
C_KE = 3  # k_s/m in 1/s² (k_s in N/µm × 1e6 / m in kg)
C_CM = 4  # c/m in 1/s
C_FM = 5  # 1e6/m: F (N) → acceleration (µm/s²)
C_KS = 6  # k_s (N/µm), for the compliance term F/k_s
C_LEAD = 7  # lead τ (s): the model's input delay + half a period of hold + lag_s; H leads x_m by it
C_TAUD = 8  # time constant of the ẋ estimate (s)
C_LOADCOMP = 9  # 1: add F/k_s to the commanded strain (a model without a load branch)
C_REFKIND = 10
C_NREF = 11
C_T = 12  # nominal period (s)
C_UMIN, C_UMAX = 13, 14  # output limits (V), for conditional integration (anti-windup)
C_CAB = 15
C_RATE_PLANNED = 16  # 1: the inverse's rate-dependent weights follow the planned (feedforward) voltage
C_SMITH = 17  # 1: delay compensation (a Smith predictor: an addition to the paper, see rtloop.control.mrac)
C_SP_DELAY = 18  # its delay τ_p (s): the model's input delay + half a period + delay_lag_s
C_SP_TAUF = 19  # the low-pass (s) of the error in the correction's lead
C_SP_AVG = 20  # 1: that error also averaged over the last two ticks (a zero at the Nyquist frequency)
C_RC_N = 21  # repetitive correction (not in the paper): the reference's period in ticks N (0: off)
C_RC_GAIN = 22  # its learning gain g (0 < g ≤ 1)
C_RC_LEAD = 23  # its lead m (ticks): the error of m ticks after a tick answers that tick's H
C_RC_MAX = 24  # the bound of its output (µm)
C_RC_TOL = 25  # the reference repeats when r(t) and r(t − N T) differ by at most this (µm)
C_RC_O = 26  # where its rings begin in the state (the end of the correction history)
C_HEADER = 27

# controller state
X_INIT, X_TPREV, X_XPREV, X_XDOT, X_I1, X_I2 = 0, 1, 2, 3, 4, 5
X_NREFS = 6  # reference samples kept (up to 4) for the trajectory's derivatives
X_XM, X_XMD, X_XMDD, X_E, X_E1, X_H, X_U = 9, 10, 11, 12, 13, 14, 15
X_R0, X_R1, X_R2, X_R3 = 16, 17, 18, 19  # the last four reference samples, newest first
X_T0, X_T1, X_T2, X_T3 = 20, 21, 22, 23  # and their times
X_EP = 24  # the error the integrators take: e, or with delay compensation the predicted error ê (µm)
X_SP_I, X_SP_N = 25, 26  # the correction history's newest slot and its number of entries
X_SP_EF = 27  # ê through the low-pass C_SP_TAUF (µm)
X_SP_EPREV = 28  # the previous tick's ê (µm), for the two-tick average C_SP_AVG
X_RC = 29  # the repetitive correction q of the tracked reference this tick (µm): x_m + q is tracked
X_RC_T0 = 30  # since when (s) the reference has repeated with the period N T
X_HEADER = 31
# after the header: the reference model's state and its scratch (2n), then the correction history of the
# delay compensation: its times (s), then its values (µm), a ring of equal halves (none when it is off),
# from ``cp[C_RC_O]`` the repetitive correction's three rings of equal length L, indexed by the tick
# number round(t/T) mod L: its outputs (µm), the errors e (µm) and the references r (µm)


@kernel(internal=True)
def trajectory_derivatives(cs: FloatArray, r: float, t: float) -> tuple[float, float]:
    """ẋ_m and ẍ_m of a planned trajectory from its last four samples (non-uniform spacing allowed): the
    derivatives at the newest sample of the cubic through them (Newton's divided differences), exact for
    cubics, error O(T²) otherwise and without the half-sample lag of a plain difference."""
    for i in range(3, 0, -1):
        cs[X_R0 + i] = cs[X_R0 + i - 1]
        cs[X_T0 + i] = cs[X_T0 + i - 1]
    cs[X_R0] = r
    cs[X_T0] = t
    n = int(cs[X_NREFS]) + 1
    if n > 4:
        n = 4
    cs[X_NREFS] = n
    if n < 2:
        return 0.0, 0.0
    t0, t1 = cs[X_T0], cs[X_T1]
    f01 = (cs[X_R0] - cs[X_R1]) / (t0 - t1)
    if n == 2:
        return f01, 0.0
    t2 = cs[X_T2]
    f12 = (cs[X_R1] - cs[X_R2]) / (t1 - t2)
    f012 = (f01 - f12) / (t0 - t2)
    d1 = f01 + f012 * (t0 - t1)
    d2 = 2.0 * f012
    if n == 3:
        return d1, d2
    t3 = cs[X_T3]
    f23 = (cs[X_R2] - cs[X_R3]) / (t2 - t3)
    f123 = (f12 - f23) / (t1 - t3)
    f0123 = (f012 - f123) / (t0 - t3)
    d1 += f0123 * (t0 - t1) * (t0 - t2)
    d2 += 2.0 * f0123 * ((t0 - t1) + (t0 - t2))
    return d1, d2


@kernel(internal=True)
def past_correction(cs: FloatArray, o: int, end: int, t: float, delay_s: float) -> float:
    """The applied correction c_a (µm) as it was ``delay_s`` before ``t``, from the history at ``cs[o:]``
    of the ticks before this one (``cs[o:end]``): linear between the ticks around t − delay_s, the newest
    when the delay is shorter than a tick (x cannot answer this tick's output yet), zero before the
    history begins (a reset or a takeover: no correction had been applied)."""
    n = (end - o) // 2
    filled = int(cs[X_SP_N])
    if n < 1 or filled < 1:
        return 0.0
    tq = t - delay_s
    j = int(cs[X_SP_I])
    t_new, c_new = cs[o + j], cs[o + n + j]
    if t_new <= tq:
        return c_new
    for _ in range(filled - 1):
        j = (j - 1 + n) % n
        tj, cj = cs[o + j], cs[o + n + j]
        if tj <= tq:
            return cj + (tq - tj) / (t_new - tj) * (c_new - cj)
        t_new, c_new = tj, cj
    return 0.0


@kernel(internal=True)
def push_correction(cs: FloatArray, o: int, end: int, t: float, c: float) -> None:
    """Record this tick's applied correction ``c`` (µm) at time ``t`` (s) in the history at ``cs[o:end]``."""
    n = (end - o) // 2
    if n < 1:
        return
    i = (int(cs[X_SP_I]) + 1) % n
    cs[o + i] = t
    cs[o + n + i] = c
    cs[X_SP_I] = i
    if cs[X_SP_N] < n:
        cs[X_SP_N] += 1.0


@kernel(internal=True)
def _ring_at(cs: FloatArray, o: int, L: int, q: float) -> float:
    """The ring ``cs[o:o+L]`` at the fractional tick number ``q``: linear between the ticks around it."""
    i0 = math.floor(q)
    w = q - i0
    j = int(i0) % L
    return (1.0 - w) * cs[o + j] + w * cs[o + (j + 1) % L]


@kernel(internal=True)
def repetitive_correction(
    cp: FloatArray, cs: FloatArray, r: float, e: float, t: float, first: bool
) -> tuple[float, float]:
    """The repetitive correction q (µm) of the reference, for a reference of period N T (not in the
    paper): the loop tracks x_m + q, and q is learnt over the periods from the tracking error
    e = x − x_m (µm) of the period before at the same phase,

        q(t) = Q[q(t − N T) − g e(t − N T)],   Q = (z⁻¹ + 2 + z)/4 about t − N T,

    zero-phase, so that it does not learn above a quarter of the loop rate. It is computed m = C_RC_LEAD
    ticks ahead (the feedforward leads x_m + q by the loop's delay, as it leads x_m). Returns q(t) and
    q(t + m T). It learns once the reference has repeated for a whole period (|r − r(· − N T)| ≤ C_RC_TOL
    plus the interpolation's error at every tick since t − N T: one tick is not enough, a sine fading in
    about its offset passes at each zero crossing), so never from the error of a start or of a change of
    reference; until then the q it schedules is 0 (a new reference is learnt afresh). Not while the last
    output was at a voltage limit; |q| ≤ C_RC_MAX."""
    T = cp[C_T]
    N = cp[C_RC_N]
    m = cp[C_RC_LEAD]
    o = int(cp[C_RC_O])
    L = (cs.shape[0] - o) // 3
    o_e = o + L
    o_r = o + 2 * L
    jt = math.floor(t / T + 0.5)
    cs[o_e + int(jt) % L] = e
    # r(t − N T) is interpolated between ticks i and i + 1 when N is fractional, off by up to a quarter of
    # the reference's second differences there (an eighth of one for a sine; a triangle's corner between
    # them splits its change of slope over the two): that much more is allowed, so a fast sine or a
    # triangle still repeats
    i = math.floor(jt - N)
    r0, r1, r2 = cs[o_r + (i - 1) % L], cs[o_r + i % L], cs[o_r + (i + 1) % L]
    r3 = cs[o_r + (i + 2) % L]
    tol = cp[C_RC_TOL] + 0.25 * (abs(r2 - 2.0 * r1 + r0) + abs(r3 - 2.0 * r2 + r1))
    if first or abs(r - _ring_at(cs, o_r, L, jt - N)) > tol:
        cs[X_RC_T0] = t
    q = 0.0
    if t - cs[X_RC_T0] >= N * T:
        u = cs[X_U]
        g = 0.0 if (u >= cp[C_UMAX] or u <= cp[C_UMIN]) else cp[C_RC_GAIN]
        p = jt + m - N
        for d in range(-1, 2):
            w = 0.5 if d == 0 else 0.25
            q += w * (_ring_at(cs, o, L, p + d) - g * _ring_at(cs, o_e, L, p + d))
        lim = cp[C_RC_MAX]
        q = min(max(q, -lim), lim)
    cs[o_r + int(jt) % L] = r
    cs[o + int(jt + m) % L] = q
    q_now = cs[o + int(jt) % L]
    cs[X_RC] = q_now
    return q_now, q


@kernel
def mrac_step(
    cp: FloatArray,
    cs: FloatArray,
    hp: FloatArray,
    hs: FloatArray,
    hs_ff: FloatArray,
    r: float,
    x: float,
    F: float,
    t: float,
) -> float:
    """One tick: the control voltage u (V) for reference r (µm), measured x (µm), load F (N, nan: none) at
    time t (s). Keeps x_m, e, e1, H in ``cs`` for the recording. ``hs_ff``: the state of a second inverse
    that follows the feedforward target alone, whose rate the main inverse's weights use (see
    ``rtloop.control.mrac``)."""
    n = int(cp[C_NREF])
    o_ad = C_HEADER
    o_bd = o_ad + n * n
    o_c = o_bd + n
    o_ca = o_c + n
    o_ca2 = o_ca + n
    o_xr = X_HEADER
    first = cs[X_INIT] < 0.5
    dt = cp[C_T] if first else t - cs[X_TPREV]
    if not dt > 0.0:
        dt = cp[C_T]
    # after a stall, integrate (and differentiate) over at most ten periods: the gap is not error the
    # loop could have acted on, and integrating all of it would overshoot when the loop resumes
    if dt > 10.0 * cp[C_T]:
        dt = 10.0 * cp[C_T]
    have_f = F == F
    Fv = F if have_f else 0.0

    # reference model: x_m, ẋ_m, ẍ_m
    if int(cp[C_REFKIND]) == REF_TRAJECTORY:
        xm = r
        xmd, xmdd = trajectory_derivatives(cs, r, t)
    else:
        xm = 0.0
        xmd = 0.0
        xmdd = cp[C_CAB] * r
        for i in range(n):
            xi = cs[o_xr + i]
            xm += cp[o_c + i] * xi
            xmd += cp[o_ca + i] * xi
            xmdd += cp[o_ca2 + i] * xi
        # advance the state (zero-order hold on r over the coming period)
        for i in range(n):
            acc = cp[o_bd + i] * r
            for j in range(n):
                acc += cp[o_ad + i * n + j] * cs[o_xr + j]
            cs[o_xr + n + i] = acc  # scratch: the next state
        for i in range(n):
            cs[o_xr + i] = cs[o_xr + n + i]

    # ẋ from the sampled x: backward difference through a one-pole low-pass (time constant C_TAUD)
    if x != x:
        cs[X_XM], cs[X_XMD], cs[X_XMDD] = xm, xmd, xmdd
        cs[X_U] = math.nan
        return math.nan  # no measurement: no control; the safety supervisor faults on it
    xdot = 0.0 if first else rate_update(x, cs[X_XPREV], cs[X_XDOT], dt, cp[C_TAUD])
    cs[X_XPREV] = x
    cs[X_XDOT] = xdot
    cs[X_TPREV] = t
    cs[X_INIT] = 1.0

    k = cp[C_K]
    s = cp[C_S]
    e = x - xm  # (18)
    ed = xdot - xmd
    e1 = ed + k * e  # e1 = ẋ − α, α = −k e + ẋ_m (20)
    preset = int(cp[C_PRESET])
    ei = e  # the error the integrators take
    comp = Fv / cp[C_KS] if (cp[C_LOADCOMP] > 0.5 and have_f) else 0.0
    if preset == PRESET_QUASISTATIC:
        # x = H − F/k_s below the first resonance, dynamically extended: w = d²H/dt², a = −F̈/k_s, b = 1,
        # so H = x_m(t + τ) + F/k_s − (k + s)∫e − (1 + k s)∬e and the error obeys (30) exactly;
        # x_m(t + τ) ≈ x_m + τ ẋ_m + τ²/2 ẍ_m leads the target by the rig's delay τ.
        lead = cp[C_LEAD]
        H_ff = xm + lead * xmd + 0.5 * lead * lead * xmdd + comp
        if cp[C_RC_N] > 0.0:
            # the repetitive correction (not in the paper): the loop tracks x_m + q, the feedforward
            # leads by q's value m ticks ahead, and e stays the tracking error x − x_m
            q_now, q_ahead = repetitive_correction(cp, cs, r, e, t, first)
            H_ff += q_ahead
            ei = e - q_now
        if cp[C_SMITH] > 0.5:
            # delay compensation (not in the paper; see rtloop.control.mrac): x(t) answers the correction
            # applied τ_p ago, so the integrators take the error of the undelayed design model,
            # ê = e − c(t) + c_a(t − τ_p), and the applied correction leads by τ_p as x_m does:
            # c_a = c + τ_p ċ, ċ = (k + s) ê + (1 + k s) ∫ê exactly (no differentiation; that ê through
            # the low-pass C_SP_TAUF, which keeps the lead off the stage's resonance)
            o_sp = o_xr + 2 * n
            tau_p = cp[C_SP_DELAY]
            c = (k + s) * cs[X_I1] + (1.0 + k * s) * cs[X_I2]
            ei = ei - c + past_correction(cs, o_sp, int(cp[C_RC_O]), t, tau_p)
            tf = cp[C_SP_TAUF]
            a = math.exp(-dt / tf) if (tf > 0.0 and not first) else 0.0
            # the two-tick average (1 + z⁻¹)/2 has a zero at the Nyquist frequency, where a resonance
            # near half the loop rate aliases, for half a tick of delay (9° at 500 Hz and 10 kHz)
            el = 0.5 * (ei + cs[X_SP_EPREV]) if (cp[C_SP_AVG] > 0.5 and not first) else ei
            cs[X_SP_EPREV] = ei
            cs[X_SP_EF] = a * cs[X_SP_EF] + (1.0 - a) * el
            ca = c + tau_p * ((k + s) * cs[X_SP_EF] + (1.0 + k * s) * cs[X_I1])
            push_correction(cs, o_sp, int(cp[C_RC_O]), t, ca)
            H = H_ff - ca
        else:
            H = H_ff - (k + s) * cs[X_I1] - (1.0 + k * s) * cs[X_I2]
    elif preset == PRESET_STAGE:
        H_ff = math.nan
        # mass–spring–damper: a = −(k_s x + c ẋ + F)/m, b = k_s/m; (24) generalised
        a = -cp[C_KE] * x - cp[C_CM] * xdot - cp[C_FM] * Fv
        H = (xmdd - a + (k * k - 1.0) * e - (k + s) * e1) / cp[C_KE]
    elif preset == PRESET_PAPER:
        H_ff = math.nan
        # the paper's (17): a = F/m, b = −K_E, so K_E H = e − k²e + k e1 + s e1 − ẍ_m + F/m (24)
        H = (e - k * k * e + k * e1 + s * e1 - xmdd + cp[C_FM] * Fv) / cp[C_KE]
    else:
        lead = cp[C_LEAD]
        H = xm + lead * xmd + 0.5 * lead * lead * xmdd + comp  # open-loop inverse feedforward
        H_ff = math.nan

    if H != H or abs(H) > 1e12:
        cs[X_XM], cs[X_XMD], cs[X_XMDD], cs[X_E], cs[X_E1], cs[X_H] = xm, xmd, xmdd, e, e1, H
        cs[X_U] = math.nan
        return math.nan
    if cp[C_RATE_PLANNED] > 0.5 and H_ff == H_ff:
        # the rate that sets the inverse's weights (3) is that of the planned voltage: the inverse of the
        # feedforward target alone. The feedback's corrections then do not modulate the weights, which
        # would close a loop through the rate estimate that high gains drive unstable.
        hs[S_UDOT] = hs_ff[S_UDOT]
        hs[S_FDOT] = hs_ff[S_FDOT]
        crpi_inverse_step(hp, hs_ff, H_ff, F, dt)
    u = crpi_inverse_step(hp, hs, H, F, dt)  # (25) through the inverse (27)–(29), load and Λ compensated
    if preset == PRESET_QUASISTATIC:
        # integrate after use (explicit Euler); hold the integrators while the output is past the limits
        # (conditional integration) so they do not wind up against the clamp
        saturated = (u >= cp[C_UMAX] and ei < 0.0) or (u <= cp[C_UMIN] and ei > 0.0)
        if not saturated:
            # after skipped ticks, integrate over at most 1/(k + s): a longer explicit-Euler step of the
            # high-gain integrators would overshoot (their discrete stability needs (k + s)·dt < 2)
            di = dt if dt * (k + s) <= 1.0 else 1.0 / (k + s)
            cs[X_I2] += cs[X_I1] * di
            cs[X_I1] += ei * di
    cs[X_EP] = ei
    cs[X_XM] = xm
    cs[X_XMD] = xmd
    cs[X_XMDD] = xmdd
    cs[X_E] = e
    cs[X_E1] = e1
    cs[X_H] = H
    cs[X_U] = u
    return u


@kernel
def mrac_retune(
    cp: FloatArray,
    cs: FloatArray,
    aux: FloatArray,
    k: float,
    s: float,
    lag_s: float,
    lead: bool,
    active: bool,
) -> None:
    """New gains k, s and lead at a tick boundary (``MracController.retune``): the lead is the model's
    input delay ``aux[0]`` + half a period + ``lag_s`` (``lead`` False: none); when ``active``, the
    quasistatic law keeps its output (its second integrator is rescaled, so the correction's history
    stays valid; the delay compensation's delay is not a live setting)."""
    lead_s = (aux[0] + 0.5 * cp[C_T] + lag_s) if lead else 0.0
    if active and int(cp[C_PRESET]) == PRESET_QUASISTATIC and cs[X_INIT] > 0.5:
        k0, s0, l0 = cp[C_K], cp[C_S], cp[C_LEAD]
        corr = (k0 + s0) * cs[X_I1] + (1.0 + k0 * s0) * cs[X_I2]
        dff = (lead_s - l0) * cs[X_XMD] + 0.5 * (lead_s * lead_s - l0 * l0) * cs[X_XMDD]
        cs[X_I2] = (corr + dff - (k + s) * cs[X_I1]) / (1.0 + k * s)
    cp[C_K] = k
    cp[C_S] = s
    cp[C_LEAD] = lead_s


@kernel
def mrac_take_over(
    cp: FloatArray,
    cs: FloatArray,
    hs: FloatArray,
    hs_ff: FloatArray,
    aux: FloatArray,
    ocp: FloatArray,
    ocs: FloatArray,
    ohs: FloatArray,
    ohs_ff: FloatArray,
    same_family: bool,
    ref_um: float,
) -> None:
    """Become the running controller (``MracController.take_over``): from one of the same family (``o*``
    arrays of the same shapes) its reference model, ẋ filter and inverse memory are copied, the
    integrators emptied when the laws differ; from another kind the reference model starts at rest at
    ``ref_um`` (``aux[1:]``: its state at rest for a unit input)."""
    same_shapes = ocs.shape[0] == cs.shape[0] and ohs.shape[0] == hs.shape[0]
    if same_family and same_shapes and ohs_ff.shape[0] == hs_ff.shape[0]:
        # element loops, not ``cs[:] = ocs``: a slice assignment compiles numba's shape-mismatch error
        # path (its string formatting), about 2 s of a cold start; the shapes are checked above
        for i in range(cs.shape[0]):
            cs[i] = ocs[i]
        for i in range(hs.shape[0]):
            hs[i] = ohs[i]
        for i in range(hs_ff.shape[0]):
            hs_ff[i] = ohs_ff[i]
        if int(ocp[C_PRESET]) != int(cp[C_PRESET]):
            cs[X_I1] = 0.0
            cs[X_I2] = 0.0
            cs[X_SP_N] = 0.0  # the correction's history was the other law's
        return
    cs[:] = 0.0
    n = int(cp[C_NREF])
    for i in range(n):
        cs[X_HEADER + i] = aux[1 + i] * ref_um
