"""Per-sample kernels of the hysteresis models, compiled by numba.

Everything here works on preallocated float64 arrays and never allocates per sample, so the streaming
forms can run inside the control loop's tick. The streaming and batch forms call the same inner
functions, so they agree to the last bit.

Packed layout of a CRPI-family model (``HysteresisModel.pack``): one flat parameter array ``p`` and one
state array ``s``. Parameter header (indices ``P_*``) then the arrays, in order::

    r1[n1] b1[n1] k1[n1] q1[n1]  bp[m] sig[m+1] Sb[m]  r2[n2] c2[n2] m2[n2] q2[n2]  W1[h] W2[h] bh[h] wo[h]

- H1, the voltage branch (7): thresholds r1 (V), weights w1 = b1 + k1·u̇ + q1·|u̇| (µm/V), centre u0 (V);
- the output operator S (a superposition of dead-zone operators): breakpoints bp (µm), segment slopes
  sig, and S at the breakpoints Sb (precomputed);
- H2, the load branch (8): thresholds r2 (N), weights w2 = c2 + m2·Ḟ + q2·|Ḟ| (µm/N), centre F0 (N);
- Λ, the coupling network (9): input weights W1 (on u), W2 (on F), hidden biases bh, output weights wo,
  output bias bo, and the scales that normalise u and F and map the output to µm.

State: ``s[S_INIT]`` (0 before the first sample), previous input and filtered rates, the last H1 output,
then the play-operator outputs y1[n1] and y2[n2].
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rtloop.jitcache import kernel

FloatArray = NDArray[np.float64]

# parameter header
P_N1, P_M, P_N2, P_H = 0, 1, 2, 3
P_U0, P_F0 = 4, 5
P_TAU_U, P_TAU_F = 6, 7
P_UD_LO, P_UD_HI, P_FD_LO, P_FD_HI = 8, 9, 10, 11
P_OFFSET = 12
P_LAM = 13
P_UC, P_US, P_FC, P_FS = 14, 15, 16, 17
P_BO = 18
P_ITERS = 19
P_TOL = 20
P_HAS_H2, P_HAS_NET = 21, 22
# offsets of the arrays inside p, written by ``layout`` at packing time
P_O_R1, P_O_B1, P_O_K1, P_O_BP, P_O_SIG, P_O_SB, P_O_R2, P_O_C2, P_O_M2, P_O_W1, P_O_Q1, P_O_Q2 = range(
    24, 36
)
P_HEADER = 40

# state header
S_INIT, S_UPREV, S_UDOT, S_FPREV, S_FDOT, S_H1, S_Z, S_U = 0, 1, 2, 3, 4, 5, 6, 7
S_HEADER = 8


def layout(n1: int, m: int, n2: int, h: int) -> dict[int, int]:
    """Header slot → offset of each array in the packed parameters, and the total length at slot -1."""
    sizes = [
        (P_O_R1, n1),
        (P_O_B1, n1),
        (P_O_K1, n1),
        (P_O_Q1, n1),
        (P_O_BP, m),
        (P_O_SIG, m + 1),
        (P_O_SB, m),
        (P_O_R2, n2),
        (P_O_C2, n2),
        (P_O_M2, n2),
        (P_O_Q2, n2),
        (P_O_W1, 4 * h),
    ]
    out: dict[int, int] = {}
    o = P_HEADER
    for slot, size in sizes:
        out[slot] = o
        o += size
    out[-1] = o
    return out


def state_size(n1: int, n2: int) -> int:
    """Length of the packed state array."""
    return S_HEADER + n1 + n2


# ----------------------------------------------------------------------------------------- play (1)
@kernel(inline="always")
def _play(y: float, v: float, r: float) -> float:
    """Backlash operator (1): max(v − r, min(v + r, y))."""
    lo = v - r
    hi = v + r
    if y < lo:
        return lo
    if y > hi:
        return hi
    return y


@kernel
def play_step(r: FloatArray, y: FloatArray, v: float) -> None:
    """One sample of a bank of play operators (1): y ← F_r[v] in place, O(n), no allocation."""
    for i in range(r.shape[0]):
        y[i] = _play(y[i], v, r[i])


@kernel
def play_batch(r: FloatArray, y0: FloatArray, v: FloatArray) -> FloatArray:
    """Operator outputs over a whole signal: Y[t, i] = F_{r_i}[v, y0_i](t), from initial state y0."""
    n = r.shape[0]
    N = v.shape[0]
    Y = np.empty((N, n))
    y = y0.copy()
    for t in range(N):
        vt = v[t]
        for i in range(n):
            yi = _play(y[i], vt, r[i])
            y[i] = yi
            Y[t, i] = yi
    return Y


@kernel
def h1_remember(p: FloatArray, s: FloatArray, first_v: float, last_v: float, rest_v: float) -> None:
    """Set the voltage branch's play operators (1) in the packed state ``s`` to the memory of a drive that
    went from the virgin state at the centre u0 to ``first_v``, then ``last_v``, then ``rest_v`` (V), each
    leg monotonic: a play operator's output after a monotonic leg depends on where the leg ends only, so
    this is exact for any speed the rate-independent operators allow. The rates and the H2 operators are
    left as they are."""
    n1 = int(p[P_N1])
    o_r1 = int(p[P_O_R1])
    u0 = p[P_U0]
    for i in range(n1):
        r = p[o_r1 + i]
        y = _play(0.0, first_v - u0, r)
        y = _play(y, last_v - u0, r)
        s[S_HEADER + i] = _play(y, rest_v - u0, r)


def play_memory(r: FloatArray, first_v: float, last_v: float) -> FloatArray:
    """The outputs of play operators (1) of thresholds ``r`` (about their centre, V) after a drive that
    went from the virgin state at the centre to ``first_v``, then ``last_v``, then back (V, about the
    centre): the state :func:`h1_remember` sets, for designs built outside a packed model."""
    y = np.zeros(r.shape[0])
    for v in (first_v, last_v, 0.0):
        y = np.clip(y, v - r, v + r)
    return np.asarray(y, dtype=float)


# ----------------------------------------------------------------------------------------- rate
@kernel(inline="always")
def rate_update(x: float, x_prev: float, xdot: float, dt: float, tau: float) -> float:
    """Filtered derivative: backward difference through a one-pole low-pass of time constant tau
    (exact discretisation a = exp(−dt/τ)); tau = 0 is the plain backward difference."""
    if dt <= 0.0:
        return xdot
    d = (x - x_prev) / dt
    if tau <= 0.0:
        return d
    a = math.exp(-dt / tau)
    return a * xdot + (1.0 - a) * d


@kernel
def lagged_rates(t: FloatArray, x: FloatArray, tau: float) -> FloatArray:
    """For each sample, the filtered rate estimate available *before* it (one-sample lag), as the
    streaming models use it for their weights; 0 for the first two samples."""
    N = x.shape[0]
    out = np.zeros(N)
    xdot = 0.0
    for i in range(1, N):
        out[i] = xdot
        xdot = rate_update(x[i], x[i - 1], xdot, t[i] - t[i - 1], tau)
    return out


@kernel(inline="always")
def _clamp(x: float, lo: float, hi: float) -> float:
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


# ----------------------------------------------------------------------------------------- S
@kernel
def deadzone_eval(bp: FloatArray, sig: FloatArray, h: float) -> float:
    """Output operator S(h) = ∫₀ʰ σ(η) dη with σ piecewise constant between the breakpoints bp."""
    m = bp.shape[0]
    if m == 0:
        return sig[0] * h
    lo = h if h < 0.0 else 0.0
    hi = h if h > 0.0 else 0.0
    acc = 0.0
    for j in range(m + 1):
        a = -np.inf if j == 0 else bp[j - 1]
        b = np.inf if j == m else bp[j]
        left = a if a > lo else lo
        right = b if b < hi else hi
        if right > left:
            acc += sig[j] * (right - left)
    return acc if h >= 0.0 else -acc


@kernel
def deadzone_inverse(bp: FloatArray, sig: FloatArray, Sb: FloatArray, z: float) -> float:
    """Exact inverse of S: the h with S(h) = z (S is piecewise linear, every slope > 0)."""
    m = bp.shape[0]
    if m == 0:
        return z / sig[0]
    if z < Sb[0]:
        return bp[0] + (z - Sb[0]) / sig[0]
    for j in range(1, m):
        if z < Sb[j]:
            return bp[j - 1] + (z - Sb[j - 1]) / sig[j]
    return bp[m - 1] + (z - Sb[m - 1]) / sig[m]


# ----------------------------------------------------------------------------------------- Λ (9)
@kernel(inline="always")
def _sigmoid(a: float) -> float:
    if a >= 0.0:
        return 1.0 / (1.0 + math.exp(-a))
    e = math.exp(a)
    return e / (1.0 + e)


@kernel(internal=True)
def _network(p: FloatArray, u: float, F: float) -> float:
    """Λ[u, F] (9): λ·(f(Σ wᵢ f(w1ᵢ ū + w2ᵢ F̄ + bᵢ) + b) − ½), f the sigmoid, ū and F̄ normalised."""
    h = int(p[P_H])
    o_w1 = int(p[P_O_W1])
    ub = (u - p[P_UC]) / p[P_US]
    fb = (F - p[P_FC]) / p[P_FS]
    o_w2 = o_w1 + h
    o_bh = o_w2 + h
    o_wo = o_bh + h
    acc = p[P_BO]
    for i in range(h):
        acc += p[o_wo + i] * _sigmoid(p[o_w1 + i] * ub + p[o_w2 + i] * fb + p[o_bh + i])
    return p[P_LAM] * (_sigmoid(acc) - 0.5)


# ----------------------------------------------------------------------------------------- CRPI (10)
@kernel(internal=True)
def _h2_step(p: FloatArray, s: FloatArray, F: float) -> float:
    """Load branch H2[F] (8) with weights at the lagged load rate; commits the H2 operators."""
    n2 = int(p[P_N2])
    o_r2, o_c2, o_m2, o_q2 = int(p[P_O_R2]), int(p[P_O_C2]), int(p[P_O_M2]), int(p[P_O_Q2])
    fd = _clamp(s[S_FDOT], p[P_FD_LO], p[P_FD_HI])
    fv = F - p[P_F0]
    base = S_HEADER + int(p[P_N1])
    acc = 0.0
    for i in range(n2):
        y = _play(s[base + i], fv, p[o_r2 + i])
        s[base + i] = y
        acc += (p[o_c2 + i] + p[o_m2 + i] * fd + p[o_q2 + i] * abs(fd)) * y
    return acc


@kernel(internal=True)
def _commit_rates(p: FloatArray, s: FloatArray, u: float, F: float, dt: float) -> None:
    if s[S_INIT] > 0.5:
        s[S_UDOT] = rate_update(u, s[S_UPREV], s[S_UDOT], dt, p[P_TAU_U])
        s[S_FDOT] = rate_update(F, s[S_FPREV], s[S_FDOT], dt, p[P_TAU_F])
    else:
        s[S_UDOT] = 0.0
        s[S_FDOT] = 0.0
        s[S_INIT] = 1.0
    s[S_UPREV] = u
    s[S_FPREV] = F


@kernel(inline="always")
def _h1_step(p: FloatArray, s: FloatArray, u: float) -> float:
    """The voltage branch H1[u] (7) before S, weights at the lagged rate; commits the H1 operators."""
    n1 = int(p[P_N1])
    o_r1, o_b1, o_k1, o_q1 = int(p[P_O_R1]), int(p[P_O_B1]), int(p[P_O_K1]), int(p[P_O_Q1])
    ud = _clamp(s[S_UDOT], p[P_UD_LO], p[P_UD_HI])
    v = u - p[P_U0]
    h = 0.0
    for i in range(n1):
        y = _play(s[S_HEADER + i], v, p[o_r1 + i])
        s[S_HEADER + i] = y
        h += (p[o_b1 + i] + p[o_k1 + i] * ud + p[o_q1 + i] * abs(ud)) * y
    return h


@kernel
def crpi_step(p: FloatArray, s: FloatArray, u: float, F: float, dt: float) -> float:
    """One sample of the CRPI model (10): z = S(H1[u]) + H2[F] + Λ[u, F] + offset (µm).

    ``u`` in V, ``F`` in N (nan: no load sensor, taken as F0), ``dt`` the time since the previous sample
    (s). The rate-dependent weights (3) use the filtered rates known before this sample (one-sample lag),
    which is what lets the inverse be exact. Commits the operator states.
    """
    m = int(p[P_M])
    o_bp, o_sig = int(p[P_O_BP]), int(p[P_O_SIG])
    if F != F:
        F = p[P_F0]
    h = _h1_step(p, s, u)
    z = deadzone_eval(p[o_bp : o_bp + m], p[o_sig : o_sig + m + 1], h) + p[P_OFFSET]
    if p[P_HAS_H2] > 0.5:
        z += _h2_step(p, s, F)
    if p[P_HAS_NET] > 0.5:
        z += _network(p, u, F)
    _commit_rates(p, s, u, F, dt)
    s[S_H1] = h
    s[S_Z] = z
    s[S_U] = u
    return z


@kernel
def crpi_batch(
    p: FloatArray, s: FloatArray, t: FloatArray, u: FloatArray, F: FloatArray, out: FloatArray
) -> None:
    """``crpi_step`` over whole signals (t in s, u in V, F in N) into ``out`` (µm); commits ``s``."""
    N = u.shape[0]
    for i in range(N):
        dt = t[i] - t[i - 1] if i > 0 else 0.0
        out[i] = crpi_step(p, s, u[i], F[i], dt)


@kernel(internal=True)
def _pi_inverse(p: FloatArray, s: FloatArray, target_h: float) -> float:
    """Inverse of H1 by (27)–(29) at the current (lagged) rate, from the forward operator states.

    With cumulative weights W_i = Σ_{j≤i} w_j: thresholds r'_i = Σ_{j≤i} w_j (r_i − r_j) (28), weights
    w'_0 = 1/w_0 and w'_i = −w_i / (W_i W_{i−1}) (29). The inverse operators' states are derived from the
    forward ones by y'_i = W_i y_i + Σ_{j>i} w_j y_j (the initial-loading relation), so the inverse stays
    exact even when the weights change with the rate. Returns v = u − u0 (V); does not commit.
    """
    n1 = int(p[P_N1])
    o_r1, o_b1, o_k1, o_q1 = int(p[P_O_R1]), int(p[P_O_B1]), int(p[P_O_K1]), int(p[P_O_Q1])
    ud = _clamp(s[S_UDOT], p[P_UD_LO], p[P_UD_HI])
    total = 0.0
    for j in range(n1):
        total += (p[o_b1 + j] + p[o_k1 + j] * ud + p[o_q1 + j] * abs(ud)) * s[S_HEADER + j]
    W_prev = 0.0
    prefix_wy = 0.0  # Σ_{j≤i} w_j y_j
    prefix_wr = 0.0  # Σ_{j≤i} w_j r_j
    v = 0.0
    for i in range(n1):
        w = p[o_b1 + i] + p[o_k1 + i] * ud + p[o_q1 + i] * abs(ud)
        W = W_prev + w
        r = p[o_r1 + i]
        y = s[S_HEADER + i]
        prefix_wy += w * y
        prefix_wr += w * r
        r_inv = W * r - prefix_wr  # (28)
        y_inv = W * y + (total - prefix_wy)
        y_inv = _play(y_inv, target_h, r_inv)
        w_inv = 1.0 / W if i == 0 else -w / (W * W_prev)  # (29)
        v += w_inv * y_inv
        W_prev = W
    return v


@kernel
def crpi_inverse_step(p: FloatArray, s: FloatArray, z: float, F: float, dt: float) -> float:
    """The voltage u (V) that makes the CRPI model output ``z`` (µm) under load ``F`` (N), and commit it.

    (25) with the model's inverse: H1[u] = S⁻¹(z − offset − H2[F] − Λ[u, F]). Λ depends on u itself; it is
    resolved by fixed-point iteration started from the previous sample's u (at most ``P_ITERS`` passes,
    stopping when u moves less than ``P_TOL`` V); the iteration contracts while |∂Λ/∂u| is below the slope
    of S∘H1. The forward state is then committed with the u found, so forward(inverse(z)) = z to rounding
    for the PI/RDPI kinds and within the fixed-point tolerance with a coupling network.
    """
    m = int(p[P_M])
    o_bp, o_sig, o_sb = int(p[P_O_BP]), int(p[P_O_SIG]), int(p[P_O_SB])
    if F != F:
        F = p[P_F0]
    base = z - p[P_OFFSET]
    if p[P_HAS_H2] > 0.5:
        base -= _h2_step(p, s, F)  # H2 does not depend on u: commit it once
    bp = p[o_bp : o_bp + m]
    sig = p[o_sig : o_sig + m + 1]
    sb = p[o_sb : o_sb + m]
    u_guess = s[S_U]
    u = u_guess
    has_net = p[P_HAS_NET] > 0.5
    iters = int(p[P_ITERS]) if has_net else 1
    for _ in range(max(iters, 1)):
        target = base
        if has_net:
            target -= _network(p, u_guess, F)
        h = deadzone_inverse(bp, sig, sb, target)
        u = p[P_U0] + _pi_inverse(p, s, h)
        if not has_net or abs(u - u_guess) <= p[P_TOL]:
            break
        u_guess = u
    hh = _h1_step(p, s, u)  # commit the forward H1 with the u found
    _commit_rates(p, s, u, F, dt)
    s[S_H1] = hh
    s[S_Z] = z
    s[S_U] = u
    return u


@kernel
def crpi_inverse_batch(
    p: FloatArray, s: FloatArray, t: FloatArray, z: FloatArray, F: FloatArray, out: FloatArray
) -> None:
    """``crpi_inverse_step`` over whole signals into ``out`` (V)."""
    N = z.shape[0]
    for i in range(N):
        dt = t[i] - t[i - 1] if i > 0 else 0.0
        out[i] = crpi_inverse_step(p, s, z[i], F[i], dt)


# ----------------------------------------------------------------------------------------- RDPI alone
@kernel
def rdpi_batch(
    r: FloatArray,
    b: FloatArray,
    k: FloatArray,
    q: FloatArray,
    center: float,
    tau: float,
    rate_lo: float,
    rate_hi: float,
    y: FloatArray,
    t: FloatArray,
    x: FloatArray,
    out: FloatArray,
) -> float:
    """Rate-dependent PI (4) over a whole signal: Σ (b_i + k_i·ẋ + q_i·|ẋ|)·F_{r_i}[x − center] into ``out``;
    ``y`` is the operator state (updated); returns the final filtered rate."""
    n = r.shape[0]
    xdot = 0.0
    for t_i in range(x.shape[0]):
        xd = _clamp(xdot, rate_lo, rate_hi)
        v = x[t_i] - center
        acc = 0.0
        for i in range(n):
            yi = _play(y[i], v, r[i])
            y[i] = yi
            acc += (b[i] + k[i] * xd + q[i] * abs(xd)) * yi
        out[t_i] = acc
        if t_i > 0:
            xdot = rate_update(x[t_i], x[t_i - 1], xdot, t[t_i] - t[t_i - 1], tau)
    return xdot


# ----------------------------------------------------------------------------------------- design rows
@kernel
def cumulative_design(
    r: FloatArray,
    v: FloatArray,
    rows: NDArray[np.int64],
    basis: FloatArray,
    out: FloatArray,
    col0: int,
    y0: FloatArray,
) -> None:
    """Regressors of H1 in cumulative-weight form, written for the selected rows only.

    The play operators (1) run over the whole signal v from the state ``y0`` (zeros: virgin; else the
    memory of an earlier drive, :func:`play_memory`); at each row in ``rows``
    (increasing sample indices) D_i = y_i − y_{i+1} (y_n ≡ 0) is formed, so that Σ w_i y_i = Σ W_i D_i, and
    D_i·basis[k, j] is written to column col0 + j·n + i: with basis functions of the rate (hat functions
    at the knots of the rate range) the unknowns are the cumulative weights W at those knots.
    """
    n = r.shape[0]
    nb = basis.shape[1]
    y = y0.copy()
    k = 0
    nrows = rows.shape[0]
    for t in range(v.shape[0]):
        if k >= nrows:
            break
        vt = v[t]
        for i in range(n):
            y[i] = _play(y[i], vt, r[i])
        if t == rows[k]:
            for i in range(n):
                d = y[i] - y[i + 1] if i + 1 < n else y[i]
                for j in range(nb):
                    out[k, col0 + j * n + i] = d * basis[k, j]
            k += 1


@kernel
def product_design(
    r: FloatArray, v: FloatArray, rows: NDArray[np.int64], mult: FloatArray, out: FloatArray, col0: int
) -> None:
    """Regressors of a rate-dependent PI in plain form for the selected rows: y_i, then y_i·mult[k, j]
    for each column j of ``mult`` (one row per selected row)."""
    n = r.shape[0]
    nm = mult.shape[1]
    y = np.zeros(n)
    k = 0
    nrows = rows.shape[0]
    for t in range(v.shape[0]):
        if k >= nrows:
            break
        vt = v[t]
        for i in range(n):
            y[i] = _play(y[i], vt, r[i])
        if t == rows[k]:
            for i in range(n):
                out[k, col0 + i] = y[i]
                for j in range(nm):
                    out[k, col0 + (j + 1) * n + i] = y[i] * mult[k, j]
            k += 1
