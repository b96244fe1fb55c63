"""The design kernel: the simulated plant decomposed into signals that are linear in the twin's own
parameters, on the fine grid of a replay (:mod:`rtloop.diagnose.replay`).

The plant is amplifier → hysteresis → creep → mechanics → sensor (``sim_backends``). With noise,
quantisation and saturation off, everything after the hysteresis block is linear and time-invariant in the
free strain z, the replayed load q and constant inputs, and z itself is linear in the hysteresis weights:

    x_read = Σ_j θ_j · L[b_j] + L[b_fixed, q, 1] + Σ_e c_e · L[b_e]

with b_j the regressors of the hysteresis family (Bouc–Wen: u, u², −h₁ with h₁ the Bouc–Wen variable for
α·d = 1, which it is homogeneous in, and optionally −∂h₁/∂β, −∂h₁/∂γ by forward differences, so least squares
re-fits the loop's shape to first order (Gauss–Newton) with coefficients α·d·δβ, α·d·δγ; CRPI family: the
play operators in cumulative-weight form, at the knots of the rate basis, and the load branch), b_e the
regressors of effect parameters the output is linear in (``FitParam.linear``: the rate-dependence width, the
load-branch compliance, the drift rate) and L the post-hysteresis chain. One pass over the fine grid runs
the amplifier and the hysteresis once (the block kernels of ``sim_backends`` and ``rtloop.hysteresis``, so
the state evolves exactly as in the plant) and pushes every signal through L, given as a sparse state-space
model per internal step (probed from the plant's own block kernels by :mod:`rtloop.diagnose.design`), with
the sensor's delay ring per signal. A fit that moves only the post chain can keep the amplifier and
hysteresis part of a pass in a bank and run each evaluation's post chain alone
(:class:`rtloop.diagnose.memo.Banks`): the same numbers, computed once.

A CRPI model with an output operator S is linearised about its own H1 output h₀ (the reference weights):
S(h) ≈ S(h₀) + σ(h₀)·(h − h₀), exact at the reference; calibration iterates it.

Only the readings at the requested fine indices are written, and readings are formed only where one is
taken or a taken one looks back to it through the delay. Nothing here allocates per step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rtloop.hysteresis import kernels as HK
from rtloop.jitcache import kernel
from sim_backends.amplifier import amp_reset, amp_substep
from sim_backends.hysteresis import bouc_wen_h, bouc_wen_remember

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# ------------------------------------------------------------------------------ core header (floats)
K_FAMILY = 0  # 0: Bouc–Wen, 1: CRPI family
K_BETA, K_GAMMA = 1, 2  # Bouc–Wen β, γ (1/V)
K_KNOTS = 3  # CRPI: blocks of H1 columns, 1 (static weights) or 3 (rate knots −R, 0, R)
K_H2 = 4  # CRPI: the load branch as 3 blocks of columns (y, y·ḟ, y·|ḟ|)
K_RATE, K_RATE_C, K_RATE_R, K_RATE_E = 5, 6, 7, 8  # rate_dependence: on, c (µm/(kV/s)), r (V), e^(−h/τ)
K_LOAD, K_LOAD_G, K_LOAD_C, K_LOAD_R = 9, 10, 11, 12  # load_coupling: on, g (1/N), c (µm/kN), r (N)
K_INV_H = 13  # 1/h
K_COL_RATE, K_COL_LOAD, K_COL_DRIFT = 14, 15, 16  # signal index of those columns (−1: none)
K_NCORE = 17  # number of hysteresis-family columns
K_NSIG = 18  # signals: core columns, effect columns, the fixed signal last
K_H = 19  # internal step h (s)
K_SHAPE, K_DBETA, K_DGAMMA = 20, 21, 22  # Bouc–Wen shape columns ∂h₁/∂β, ∂h₁/∂γ (forward differences)
K_COL_LOADPATH = 23  # signal index of the replayed load's own path (the stack compliance), −1: in the fixed
K_INIT, K_INIT_A, K_INIT_B = 24, 25, 26  # initial_state: on, first and last turning points (V)
K_LEN = 27

# ------------------------------------------------------------------------------ design_run modes
BANK_OFF, BANK_FILL, BANK_USE = 0, 1, 2
HYST_FILL, HYST_USE = 3, 4  # Bouc–Wen: the stack voltage and h₁ (and its shape variants) alone
HYST_WIDTH = 4  # a hysteresis bank's columns: u (V), h₁, h₁(β + δβ), h₁(γ + δγ)

# ------------------------------------------------------------------------------ post-chain header
L_N, L_NNZ, L_DELAY, L_FRAC = 0, 1, 2, 3
L_DZ, L_DQ, L_D1, L_DD = 4, 5, 6, 7  # reading after a step: feedthrough of z, q, 1, drift driver
L_EZ, L_EQ, L_E1 = 8, 9, 10  # the reading at reset, affine in z0, q0, 1
L_HEADER = 16


@kernel
def post_layout(n: int, nnz: int) -> IntArray:
    """Offsets in the packed post chain: the sparse state matrix A as rows, cols, vals (nnz each), then
    the input vectors Bz, Bq, B1, Bd, the reading's state row C, the reset maps Rz, Rq, R1 (n each); the
    total length last. One internal step: s' = A·s + Bz·z + Bq·q + B1 + Bd·drive, and the reading after
    it is C·s + Dz·z + Dq·q + D1 + Dd·drive (from the state before the step)."""
    out = np.empty(12, dtype=np.int64)
    o = L_HEADER
    for i in range(3):
        out[i] = o
        o += nnz
    for i in range(8):
        out[3 + i] = o
        o += n
    out[11] = o
    return out


def needed_intervals(counts: IntArray, rows: IntArray) -> NDArray[np.bool_]:
    """For each fine interval: whether its last internal step gives the reading of some row (the row's
    fine index r is read after the last interval before r that runs a step)."""
    n = counts.shape[0]
    ran = np.where(counts > 0, np.arange(n), -1)
    last = np.maximum.accumulate(ran)
    need = np.zeros(n, dtype=np.bool_)
    r = rows[(rows >= 1) & (rows <= n)] - 1
    j = last[r]
    need[j[j >= 0]] = True
    return need


@kernel(internal=True)
def _slope_at(bp: FloatArray, sig: FloatArray, h: float) -> float:
    """σ of the segment of S holding h (the derivative of the dead-zone superposition there)."""
    j = 0
    m = bp.shape[0]
    while j < m and h >= bp[j]:
        j += 1
    return sig[j]


@kernel(internal=True)
def _crpi_columns(
    mp: FloatArray, cs: FloatArray, ud: float, fd: float, knots: int, mult: float, b: FloatArray
) -> float:
    """The CRPI-family regressors from the model state ``cs`` just after a ``crpi_step`` (operators and
    H1 output committed) with the lagged rates ``ud``, ``fd`` it used, scaled by ``mult`` into
    b[0:ncore]: H1 in cumulative form D_i = y_i − y_{i+1} times σ(h₀) and the rate knots' hat functions,
    then H2 as y, y·ḟ/F̄, y·|ḟ|/F̄ (F̄ the largest |rate| of its range, as identification scales it).
    Returns the part of z with fixed coefficients: S(h₀) − σ(h₀)·h₀ + offset."""
    n1 = int(mp[HK.P_N1])
    m = int(mp[HK.P_M])
    n2 = int(mp[HK.P_N2])
    o_bp, o_sig = int(mp[HK.P_O_BP]), int(mp[HK.P_O_SIG])
    bp = mp[o_bp : o_bp + m]
    sg = mp[o_sig : o_sig + m + 1]
    h0 = cs[HK.S_H1]
    sigma = _slope_at(bp, sg, h0)
    w0, w1, w2 = 1.0, 0.0, 0.0
    if knots == 3:
        lo, hi = mp[HK.P_UD_LO], mp[HK.P_UD_HI]
        R = max(abs(lo), abs(hi))
        x = HK._clamp(ud, lo, hi) / R  # the model clamps to its range; the knots sit at −R, 0, R
        w0 = -x if x < 0.0 else 0.0
        w1 = 1.0 - abs(x)
        w2 = x if x > 0.0 else 0.0
    for i in range(n1):
        y = cs[HK.S_HEADER + i]
        d = y - cs[HK.S_HEADER + i + 1] if i + 1 < n1 else y
        d *= sigma * mult
        if knots == 3:
            b[i] = d * w0
            b[n1 + i] = d * w1
            b[2 * n1 + i] = d * w2
        else:
            b[i] = d
    if n2 > 0:
        at = knots * n1
        lo, hi = mp[HK.P_FD_LO], mp[HK.P_FD_HI]
        scale = max(abs(lo), abs(hi), 1e-12)
        f = HK._clamp(fd, lo, hi) / scale
        base = HK.S_HEADER + n1
        for i in range(n2):
            y = cs[base + i] * mult
            b[at + i] = y
            b[at + n2 + i] = y * f
            b[at + 2 * n2 + i] = y * abs(f)
    return HK.deadzone_eval(bp, sg, h0) - sigma * h0 + mp[HK.P_OFFSET]


@kernel(inline="always", cache=False)
def _design_run(
    counts: IntArray,
    u: FloatArray,
    q: FloatArray,
    amp_p: FloatArray,
    core: FloatArray,
    mp: FloatArray,
    ms0: FloatArray,
    post: FloatArray,
    rows: IntArray,
    need: NDArray[np.bool_],
    out: FloatArray,
    mode: int,
    bank: FloatArray,
) -> None:
    """The signals' readings at the fine indices ``rows`` (increasing) into ``out[len(rows), nsig]``.
    ``need[j]``: the last internal step of fine interval j gives a reading that a row takes (see
    :func:`needed_intervals`); readings are formed only there, and with a delay at the steps those look
    back to.

    ``counts``: internal steps of each fine interval; ``u`` (V), ``q`` (N): the drive and the replayed load
    held over each fine interval; ``amp_p``: the amplifier block's packed parameters; ``core``: header
    (``K_*``); ``mp``, ``ms0``: the packed CRPI model and its virgin state (empty for Bouc–Wen); ``post``:
    the packed post chain (``L_*``, :func:`post_layout`).

    ``mode``, ``bank[1 + steps, nsig]``: the signals before the post chain at the reset (row 0) and after
    each internal step depend on the amplifier and hysteresis alone, not on the post chain: ``BANK_FILL``
    runs as usual and keeps them in ``bank`` (to the last step), ``BANK_USE`` reads them from it instead
    of running the amplifier and hysteresis again (the same numbers: a fit that moves only the post chain
    runs each evaluation's post chain alone). For Bouc–Wen, ``HYST_FILL`` and ``HYST_USE`` do the same
    with ``bank[1 + steps, HYST_WIDTH]``: the stack voltage and h₁ with its shape variants, which the rate
    dependence and the load coupling leave alone (their columns are formed again from them).
    """
    nsig = int(core[K_NSIG])
    fixed = nsig - 1
    col_rate = int(core[K_COL_RATE])
    col_load = int(core[K_COL_LOAD])
    col_drift = int(core[K_COL_DRIFT])
    col_q = int(core[K_COL_LOADPATH])
    q_sig = col_q if col_q >= 0 else fixed  # the signal the replayed load q drives
    family = int(core[K_FAMILY])
    inv_h = core[K_INV_H]
    h_s = core[K_H]
    rate_on = core[K_RATE] != 0.0
    load_on = core[K_LOAD] != 0.0
    c_rate, r_rate, e_rate = core[K_RATE_C], core[K_RATE_R], core[K_RATE_E]
    g_load, c_load, r_load = core[K_LOAD_G], core[K_LOAD_C], core[K_LOAD_R]
    beta, gamma = core[K_BETA], core[K_GAMMA]
    shape = core[K_SHAPE] != 0.0
    dbeta, dgamma = core[K_DBETA], core[K_DGAMMA]
    has_net = family == 1 and mp[HK.P_HAS_NET] > 0.5
    knots = int(core[K_KNOTS])
    remember = core[K_INIT] != 0.0
    turn_a, turn_b = core[K_INIT_A], core[K_INIT_B]

    # post chain
    n = int(post[L_N])
    nnz = int(post[L_NNZ])
    delay = int(post[L_DELAY])
    frac = post[L_FRAC]
    lay = post_layout(n, nnz)
    ar = np.empty(nnz, dtype=np.int64)
    ac = np.empty(nnz, dtype=np.int64)
    for e in range(nnz):
        ar[e] = int(post[lay[0] + e])
        ac[e] = int(post[lay[1] + e])
    av = post[lay[2] : lay[2] + nnz]
    bz = post[lay[3] : lay[3] + n]
    bq = post[lay[4] : lay[4] + n]
    b1 = post[lay[5] : lay[5] + n]
    bd = post[lay[6] : lay[6] + n]
    cc = post[lay[7] : lay[7] + n]
    rz = post[lay[8] : lay[8] + n]
    rq = post[lay[9] : lay[9] + n]
    r1 = post[lay[10] : lay[10] + n]
    dz, dq, d1, dd = post[L_DZ], post[L_DQ], post[L_D1], post[L_DD]
    ez, eq, e1 = post[L_EZ], post[L_EQ], post[L_E1]
    ring_len = delay + 2
    has_delay = delay > 0 or frac != 0.0
    # A is stored row by row (np.nonzero's order): each row's entries are contiguous
    rp = np.zeros(n + 1, dtype=np.int64)
    for e in range(nnz):
        rp[ar[e] + 1] += 1
    for i in range(n):
        rp[i + 1] += rp[i]
    # with a delay, the reading after internal step g is formed from those of steps g − delay (and
    # g − delay − 1): only the steps some taken reading looks back to form theirs (1-based, 0: the reset)
    look = np.zeros(1 if not has_delay else int(np.sum(counts)) + 1, dtype=np.bool_)
    if has_delay:
        g = 0
        for j in range(counts.shape[0]):
            g += counts[j]
            if need[j]:
                if g - delay >= 1:
                    look[g - delay] = True
                if frac != 0.0 and g - delay - 1 >= 1:
                    look[g - delay - 1] = True

    st = np.zeros((n, nsig))  # post-chain state of every signal (signals innermost: contiguous loops)
    tmp = np.zeros((n, nsig))
    yv = np.zeros(nsig)
    ring = np.zeros((nsig, ring_len))
    b = np.zeros(nsig)
    reading = np.zeros(nsig)
    amp_s = np.zeros(3)
    cs = ms0.copy()
    scratch = ms0.copy()

    # ---------------------------------------------------------------- reset (plant_reset, replay mode)
    us = amp_reset(amp_p, 0, amp_s, 0, 0.0)
    q0 = q[0]
    f_prev = q0
    mult = 1.0 + g_load * q0 if load_on else 1.0
    z_fix = 0.0
    bw_h = 0.0
    bw_hb = 0.0
    bw_hg = 0.0
    if family == 0:
        if remember:  # h is homogeneous in α·d: the memory of h₁ (α·d = 1), and of its shape derivatives
            bw_h = bouc_wen_remember(us, turn_a, turn_b, 1.0, beta, gamma)
            if shape:
                bw_hb = bouc_wen_remember(us, turn_a, turn_b, 1.0, beta + dbeta, gamma)
                bw_hg = bouc_wen_remember(us, turn_a, turn_b, 1.0, beta, gamma + dgamma)
        b[0] = us * mult
        b[1] = us * us * mult
        b[2] = -bw_h * mult
        if shape:
            b[3] = -(bw_hb - bw_h) / dbeta * mult
            b[4] = -(bw_hg - bw_h) / dgamma * mult
    else:
        if remember:
            HK.h1_remember(mp, cs, turn_a, turn_b, us)
        for i in range(cs.shape[0]):
            scratch[i] = cs[i]
        ud0 = scratch[HK.S_UDOT]
        fd0 = scratch[HK.S_FDOT]
        HK.crpi_step(mp, scratch, us, q0, 0.0)  # the virgin model's value, not committed
        z_fix = _crpi_columns(mp, scratch, ud0, fd0, knots, mult, b)
        if has_net:
            z_fix += HK._network(mp, us, q0)
    u_prev = us
    y_rate = us
    rho = 0.0
    y_load = q0
    f_reset = q0
    if col_rate >= 0:
        b[col_rate] = 0.0
    if col_load >= 0:
        b[col_load] = 0.0
    if col_drift >= 0:
        b[col_drift] = 0.0
    b[fixed] = z_fix * mult
    if col_q >= 0:
        b[col_q] = 0.0
    if mode == BANK_FILL:
        for k in range(nsig):
            bank[0, k] = b[k]
    for k in range(nsig):
        qk = q0 if k == q_sig else 0.0
        ok = 1.0 if k == fixed else 0.0
        for i in range(n):
            st[i, k] = rz[i] * b[k] + rq[i] * qk + r1[i] * ok
        y = ez * b[k] + eq * qk + e1 * ok
        for i in range(ring_len):
            ring[k, i] = y
        reading[k] = y
    idx = 0
    r_at = 0
    nrows = rows.shape[0]
    while r_at < nrows and rows[r_at] == 0:
        for k in range(nsig):
            out[r_at, k] = reading[k]
        r_at += 1

    # ---------------------------------------------------------------- the fine intervals
    g_all = 0
    filling = mode == BANK_FILL or mode == HYST_FILL  # a bank is filled to the last step
    for j in range(counts.shape[0]):
        if r_at >= nrows and not filling:
            break
        uj = u[j]
        qj = q[j]
        for _sub in range(counts[j]):
            g_all += 1
            if mode == BANK_USE:
                for k in range(nsig):
                    b[k] = bank[g_all, k]
                f_prev = qj
            else:
                us = bank[g_all, 0] if mode == HYST_USE else amp_substep(amp_p, 0, amp_s, 0, uj)
                du = us - u_prev
                u_prev = us
                f_now = f_prev  # the hysteresis sees the load of the previous internal step
                mult = 1.0 + g_load * f_now if load_on else 1.0
                if family == 0:
                    bw_h = bank[g_all, 1] if mode == HYST_USE else bouc_wen_h(bw_h, du, 1.0, beta, gamma)
                    b[0] = us * mult
                    b[1] = us * us * mult
                    b[2] = -bw_h * mult
                    if shape:
                        if mode == HYST_USE:
                            bw_hb = bank[g_all, 2]
                            bw_hg = bank[g_all, 3]
                        else:
                            bw_hb = bouc_wen_h(bw_hb, du, 1.0, beta + dbeta, gamma)
                            bw_hg = bouc_wen_h(bw_hg, du, 1.0, beta, gamma + dgamma)
                        b[3] = -(bw_hb - bw_h) / dbeta * mult
                        b[4] = -(bw_hg - bw_h) / dgamma * mult
                    if mode == HYST_FILL:
                        bank[g_all, 0] = us
                        bank[g_all, 1] = bw_h
                        bank[g_all, 2] = bw_hb
                        bank[g_all, 3] = bw_hg
                    z_fix = 0.0
                else:
                    ud = cs[HK.S_UDOT]
                    fd = cs[HK.S_FDOT]
                    HK.crpi_step(mp, cs, us, f_now, h_s)
                    z_fix = _crpi_columns(mp, cs, ud, fd, knots, mult, b)
                    if has_net:
                        z_fix += HK._network(mp, us, f_now)
                if rate_on:
                    rho = e_rate * rho + (1.0 - e_rate) * abs(du) * inv_h
                    y_rate = HK._play(y_rate, us, r_rate)
                    t_rate = rho * (y_rate - us) / r_rate * 1e-3
                    if col_rate >= 0:
                        b[col_rate] = t_rate * mult
                    else:
                        z_fix += c_rate * t_rate
                zf = z_fix * mult
                if load_on:
                    y_load = HK._play(y_load, f_now, r_load)
                    t_load = -(y_load - f_reset) * 1e-3
                    if col_load >= 0:
                        b[col_load] = t_load
                    else:
                        zf += c_load * t_load
                b[fixed] = zf
                if col_drift >= 0:
                    b[col_drift] = 0.0
                if col_q >= 0:
                    b[col_q] = 0.0
                f_prev = qj
            if mode == BANK_FILL:
                for k in range(nsig):
                    bank[g_all, k] = b[k]
            if filling and r_at >= nrows:
                continue  # only the bank past the last row
            # post chain for every signal: the reading after the step from the state before it (the form
            # probing gives), where a row takes it or a later taken reading looks back to it; then the step
            taken = _sub == counts[j] - 1 and need[j]
            need_y = look[g_all] if has_delay else taken
            if need_y:
                for k in range(nsig):
                    yv[k] = dz * b[k]
                yv[fixed] += d1
                yv[q_sig] += dq * qj
                if col_drift >= 0:
                    yv[col_drift] += dd
                for i in range(n):
                    ci = cc[i]
                    for k in range(nsig):
                        yv[k] += ci * st[i, k]
            # row by row, each element summed in the same order as A's entries come
            for i in range(n):
                bzi = bz[i]
                for k in range(nsig):
                    tmp[i, k] = bzi * b[k]
                tmp[i, fixed] += b1[i]
                tmp[i, q_sig] += bq[i] * qj
                if col_drift >= 0:
                    tmp[i, col_drift] += bd[i]
                for e in range(rp[i], rp[i + 1]):
                    a = av[e]
                    c = ac[e]
                    for k in range(nsig):
                        tmp[i, k] += a * st[c, k]
            st, tmp = tmp, st
            if has_delay:
                idx += 1
                if idx >= ring_len:
                    idx = 0
                if need_y:
                    for k in range(nsig):
                        ring[k, idx] = yv[k]
                if taken:
                    jd = idx - delay
                    if jd < 0:
                        jd += ring_len
                    jd2 = jd - 1 if jd > 0 else ring_len - 1
                    for k in range(nsig):
                        if frac == 0.0:
                            reading[k] = ring[k, jd]
                        else:
                            reading[k] = (1.0 - frac) * ring[k, jd] + frac * ring[k, jd2]
            elif need_y:
                for k in range(nsig):
                    reading[k] = yv[k]
        while r_at < nrows and rows[r_at] == j + 1:
            for k in range(nsig):
                out[r_at, k] = reading[k]
            r_at += 1


@kernel
def design_plain(
    counts: IntArray,
    u: FloatArray,
    q: FloatArray,
    amp_p: FloatArray,
    core: FloatArray,
    mp: FloatArray,
    ms0: FloatArray,
    post: FloatArray,
    rows: IntArray,
    need: NDArray[np.bool_],
    out: FloatArray,
    bank: FloatArray,
) -> None:
    """:func:`_design_run` without a bank (``BANK_OFF`` as a constant: the plain pass compiles without
    the banks' branches)."""
    _design_run(counts, u, q, amp_p, core, mp, ms0, post, rows, need, out, BANK_OFF, bank)


@kernel
def design_banked(
    counts: IntArray,
    u: FloatArray,
    q: FloatArray,
    amp_p: FloatArray,
    core: FloatArray,
    mp: FloatArray,
    ms0: FloatArray,
    post: FloatArray,
    rows: IntArray,
    need: NDArray[np.bool_],
    out: FloatArray,
    mode: int,
    bank: FloatArray,
) -> None:
    """:func:`_design_run` filling or reading ``bank`` (``mode``: ``BANK_FILL`` … ``HYST_USE``)."""
    _design_run(counts, u, q, amp_p, core, mp, ms0, post, rows, need, out, mode, bank)


def design_run(
    counts: IntArray,
    u: FloatArray,
    q: FloatArray,
    amp_p: FloatArray,
    core: FloatArray,
    mp: FloatArray,
    ms0: FloatArray,
    post: FloatArray,
    rows: IntArray,
    need: NDArray[np.bool_],
    out: FloatArray,
    mode: int,
    bank: FloatArray,
) -> None:
    """The design pass (:func:`_design_run`) in ``mode``, through the entry compiled for it."""
    if mode == BANK_OFF:
        design_plain(counts, u, q, amp_p, core, mp, ms0, post, rows, need, out, bank)
    else:
        design_banked(counts, u, q, amp_p, core, mp, ms0, post, rows, need, out, mode, bank)
