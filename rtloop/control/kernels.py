"""The per-tick kernel of the MRAC (18)–(26) with inverse-CRPI compensation, compiled by numba.

One call per tick: reference model, ẋ estimate, the backstepping law, and the CRPI inverse (25) with the
load and coupling branches, on preallocated arrays (no allocation). Layout of the controller's parameter
array ``cp`` (``C_*`` indices) and state array ``cs`` (``X_*`` indices) below; the reference model's
matrices follow the header of ``cp``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from rtloop.hysteresis.kernels import crpi_inverse_step, rate_update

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
C_LAG = 7  # first-order lag of the quasi-static design model (s), compensated by τ·ẋ_m
C_TAUD = 8  # time constant of the ẋ estimate (s)
C_LOADCOMP = 9  # 1: add F/k_s to the commanded strain (a model without a load branch)
C_REFKIND = 10
C_NREF = 11
C_T = 12  # nominal period (s)
C_UMIN, C_UMAX = 13, 14  # output limits (V), for conditional integration (anti-windup)
C_CAB = 15
C_HEADER = 16

# controller state
X_INIT, X_TPREV, X_XPREV, X_XDOT, X_I1, X_I2 = 0, 1, 2, 3, 4, 5
X_RPREV, X_RDOT, X_RDDOT = 6, 7, 8
X_XM, X_XMD, X_XMDD, X_E, X_E1, X_H, X_U = 9, 10, 11, 12, 13, 14, 15
X_HEADER = 16


@numba.njit(cache=True)
def mrac_step(
    cp: FloatArray, cs: FloatArray, hp: FloatArray, hs: FloatArray, r: float, x: float, F: float, t: float
) -> float:
    """One tick: the control voltage u (V) for reference r (µm), measured x (µm), load F (N, nan: none) at
    time t (s). Keeps x_m, e, e1, H in ``cs`` for the recording."""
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
    have_f = F == F
    Fv = F if have_f else 0.0

    # reference model: x_m, ẋ_m, ẍ_m
    if int(cp[C_REFKIND]) == REF_TRAJECTORY:
        xm = r
        if first:
            xmd = 0.0
            xmdd = 0.0
        else:
            xmd_new = rate_update(r, cs[X_RPREV], cs[X_RDOT], dt, cp[C_TAUD])
            xmdd = rate_update(xmd_new, cs[X_RDOT], cs[X_RDDOT], dt, cp[C_TAUD])
            xmd = xmd_new
        cs[X_RPREV] = r
        cs[X_RDOT] = xmd
        cs[X_RDDOT] = xmdd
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
    comp = Fv / cp[C_KS] if (cp[C_LOADCOMP] > 0.5 and have_f) else 0.0
    if preset == PRESET_QUASISTATIC:
        # x = H − F/k_s below the first resonance, dynamically extended: w = d²H/dt², a = −F̈/k_s, b = 1,
        # so H = x_m + τ ẋ_m + F/k_s − (k + s)∫e − (1 + k s)∬e and the error obeys (30) exactly.
        H = xm + cp[C_LAG] * xmd + comp - (k + s) * cs[X_I1] - (1.0 + k * s) * cs[X_I2]
    elif preset == PRESET_STAGE:
        # mass–spring–damper: a = −(k_s x + c ẋ + F)/m, b = k_s/m; (24) generalised
        a = -cp[C_KE] * x - cp[C_CM] * xdot - cp[C_FM] * Fv
        H = (xmdd - a + (k * k - 1.0) * e - (k + s) * e1) / cp[C_KE]
    elif preset == PRESET_PAPER:
        # the paper's (17): a = F/m, b = −K_E, so K_E H = e − k²e + k e1 + s e1 − ẍ_m + F/m (24)
        H = (e - k * k * e + k * e1 + s * e1 - xmdd + cp[C_FM] * Fv) / cp[C_KE]
    else:
        H = xm + cp[C_LAG] * xmd + comp  # open-loop inverse feedforward

    if H != H or abs(H) > 1e12:
        cs[X_XM], cs[X_XMD], cs[X_XMDD], cs[X_E], cs[X_E1], cs[X_H] = xm, xmd, xmdd, e, e1, H
        cs[X_U] = math.nan
        return math.nan
    u = crpi_inverse_step(hp, hs, H, F, dt)  # (25) through the inverse (27)–(29), load and Λ compensated
    if preset == PRESET_QUASISTATIC:
        # integrate after use (explicit Euler); hold the integrators while the output is past the limits
        # (conditional integration) so they do not wind up against the clamp
        saturated = (u >= cp[C_UMAX] and e < 0.0) or (u <= cp[C_UMIN] and e > 0.0)
        if not saturated:
            cs[X_I2] += cs[X_I1] * dt
            cs[X_I1] += e * dt
    cs[X_XM] = xm
    cs[X_XMD] = xmd
    cs[X_XMDD] = xmdd
    cs[X_E] = e
    cs[X_E1] = e1
    cs[X_H] = H
    cs[X_U] = u
    return u
