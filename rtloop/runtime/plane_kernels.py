"""The control plane's tick side as numba kernels (layouts and roles: :mod:`rtloop.runtime.control`).

Both loops call these same kernels: the Python loop through ``ControlPlane.apply``, ``LiveReference`` and
``LiveController``, the compiled tick (``rtloop.runtime.compiled``) inline, without the GIL. So a change
applied on either path is applied by the same code, at the same tick, to the same bits:

- the handover: :func:`plane_take` (the seqlock's read side: copy ``pay`` into ``work`` when a change is
  staged and the sequence did not move meanwhile), :func:`plane_apply_changes` (safety limits, gains,
  controller switch, reference), :func:`plane_apply_command` (start, hold, stop: ``APPLY_ARM`` and
  ``APPLY_STOP`` ask the caller for what only Python does, the supervisor's ``arm`` and the stop request),
  :func:`plane_ack` (acknowledge, with the tick index and the loop time), :func:`plane_slide` (a voltage
  limit tightened below the output moves to its target no faster than the slew limit);
- the live reference: :func:`live_ref_value` (the active slot, or the rig's own waveform packed by
  ``rtloop.signals.compiled`` as slot −1, faded in from the previous one while a blend lasts) and the
  changes :func:`ref_change`, :func:`ref_hold`, :func:`ref_resume`, :func:`ref_restart`;
- the stream ring: :func:`push_tick`.
"""

from __future__ import annotations

import math
from typing import Any

from rtloop.control.bank import bank_retune, bank_switch, smoothstep5
from rtloop.jitcache import kernel
from rtloop.runtime.safety import (
    ARMED,
    IDLE,
    P_PERIOD,
    P_SLEW,
    P_U_MAX,
    P_U_MIN,
    P_X_MAX,
    P_X_MIN,
    RUNNING,
    S_T,
    S_U,
)
from rtloop.signals.compiled import wave_value

# ------------------------------------------------------------------------------------------ handover
H_SEQ, H_APPLIED, H_APPLIED_TICK, H_APPLIED_T_NS = 0, 1, 2, 3
N_HDR = 4

F_MASK, F_CMD = 0, 1
F_REF_KIND, F_REF_AMP, F_REF_FREQ, F_REF_OFF = 2, 3, 4, 5
F_CTRL, F_K, F_S, F_LAG, F_LEAD, F_KP, F_KI, F_KD = 6, 7, 8, 9, 10, 11, 12, 13
F_U_MIN, F_U_MAX, F_SLEW, F_X_MIN, F_X_MAX = 14, 15, 16, 17, 18
N_PAY = 19

M_REF, M_CTRL_KIND, M_GAINS, M_SAFETY, M_CMD = 1, 2, 4, 8, 16
CMD_NONE, CMD_START, CMD_HOLD, CMD_STOP = 0, 1, 2, 3
APPLY_ARM, APPLY_STOP = 1, 2  # what plane_apply_command leaves to the caller

# the plane's own state (float64 array ``pst``): a voltage limit still moving, and the limits' targets
PST_BUSY, PST_U_MIN_T, PST_U_MAX_T = 0, 1, 2
N_PST = 3

# ------------------------------------------------------------------------------------------ reference
REF_CONSTANT, REF_SINE, REF_TRIANGLE = 0, 1, 2
R_KIND, R_AMP, R_FREQ, R_OFF, R_PHASE, R_T0, R_RAMP = 0, 1, 2, 3, 4, 5, 6
N_R = 7
S_ACTIVE, S_FROM, S_BLEND_T0, S_BLEND_S, S_BLENDING, S_BASE_T0, S_HOLDING, S_SAVED = range(8)
N_RS = 8


@kernel(internal=True)
def _pymax(a: float, b: float) -> float:
    """Python's ``max(a, b)`` (the first unless the second is larger)."""
    return b if b > a else a


@kernel(internal=True)
def _pymin(a: float, b: float) -> float:
    """Python's ``min(a, b)``."""
    return b if b < a else a


# ------------------------------------------------------------------------------------------ reference
@kernel
def slot_value(rp: Any, i: int, t: float) -> float:
    """The parametric reference of slot ``i`` at loop time ``t`` (s)."""
    kind = rp[i, R_KIND]
    off = rp[i, R_OFF]
    if kind == REF_CONSTANT:
        return off
    tau = t - rp[i, R_T0]
    g = 1.0
    ramp = rp[i, R_RAMP]
    if ramp > 0.0 and tau < ramp:
        g = 0.0 if tau <= 0.0 else 0.5 - 0.5 * math.cos(math.pi * tau / ramp)
    if kind == REF_SINE:
        return off + g * rp[i, R_AMP] * math.sin(2.0 * math.pi * rp[i, R_FREQ] * tau + rp[i, R_PHASE])
    ph = (rp[i, R_FREQ] * tau + rp[i, R_PHASE] + 0.25) % 1.0
    tri = 4.0 * ph - 1.0 if ph < 0.5 else 3.0 - 4.0 * ph
    return off + g * rp[i, R_AMP] * tri


@kernel
def reference_value(rp: Any, rs: Any, t: float) -> float:
    """The live reference at ``t`` when no slot is the rig's own waveform object: the active slot, faded
    in from the previous one while a blend lasts (the blend ends itself)."""
    v = slot_value(rp, int(rs[S_ACTIVE]), t)
    if rs[S_BLENDING] != 0.0:
        w = smoothstep5((t - rs[S_BLEND_T0]) / rs[S_BLEND_S])
        if w >= 1.0:
            rs[S_BLENDING] = 0.0
        else:
            v = w * v + (1.0 - w) * slot_value(rp, int(rs[S_FROM]), t)
    return v


@kernel
def _one(rp: Any, rs: Any, wave: Any, i: int, t: float) -> float:
    if i < 0:
        return wave_value(wave, t - rs[S_BASE_T0])
    return slot_value(rp, i, t)


@kernel
def live_ref_value(rp: Any, rs: Any, wave: Any, t: float) -> float:
    """The live reference at ``t``, slot −1 being the rig's waveform ``wave`` (packed) from its start."""
    v = _one(rp, rs, wave, int(rs[S_ACTIVE]), t)
    if rs[S_BLENDING] != 0.0:
        w = smoothstep5((t - rs[S_BLEND_T0]) / rs[S_BLEND_S])
        if w >= 1.0:
            rs[S_BLENDING] = 0.0
        else:
            v = w * v + (1.0 - w) * _one(rp, rs, wave, int(rs[S_FROM]), t)
    return v


@kernel
def slot_phase(rp: Any, i: int, t: float) -> float:
    """The phase of slot ``i`` at ``t``: radians for a sine, cycles for a triangle."""
    tau = t - rp[i, R_T0]
    if rp[i, R_KIND] == REF_SINE:
        return (2.0 * math.pi * rp[i, R_FREQ] * tau + rp[i, R_PHASE]) % (2.0 * math.pi)
    return (rp[i, R_FREQ] * tau + rp[i, R_PHASE]) % 1.0


@kernel(internal=True)
def _begin(rs: Any, new: int, t_s: float) -> None:
    rs[S_FROM] = rs[S_ACTIVE]
    rs[S_ACTIVE] = new
    rs[S_BLEND_T0] = t_s
    rs[S_BLENDING] = 1.0


@kernel
def ref_change(rp: Any, rs: Any, kind_code: int, amp: float, freq: float, off: float, t_s: float) -> None:
    """A new parametric reference from ``t_s`` on, faded in over the blend; a sine's or triangle's phase
    runs on through a change of frequency."""
    cur = int(rs[S_ACTIVE])
    new = 1 if cur == 0 else 0
    rp[new, R_KIND] = kind_code
    rp[new, R_AMP] = amp
    rp[new, R_FREQ] = freq
    rp[new, R_OFF] = off
    rp[new, R_T0] = t_s
    rp[new, R_RAMP] = 0.0
    rp[new, R_PHASE] = 0.0
    if cur >= 0 and rp[cur, R_KIND] == kind_code and kind_code != REF_CONSTANT:
        rp[new, R_PHASE] = slot_phase(rp, cur, t_s)
    rs[S_HOLDING] = 0.0
    rs[S_SAVED] = -1.0
    _begin(rs, new, t_s)


@kernel
def ref_hold(rp: Any, rs: Any, here: float, t_s: float) -> None:
    """Blend to a constant at ``here`` (the reference's present value); :func:`ref_resume` returns."""
    cur = int(rs[S_ACTIVE])
    new = 1 if cur == 0 else 0
    for j in range(rp.shape[1]):
        rp[new, j] = 0.0
    rp[new, R_KIND] = REF_CONSTANT
    rp[new, R_OFF] = here
    rp[new, R_T0] = t_s
    rs[S_SAVED] = cur
    rs[S_HOLDING] = 1.0
    _begin(rs, new, t_s)


@kernel
def ref_resume(rp: Any, rs: Any, t_s: float) -> None:
    """Blend back from a hold to the reference that played before it."""
    if rs[S_HOLDING] == 0.0:
        return
    rs[S_HOLDING] = 0.0
    _begin(rs, int(rs[S_SAVED]), t_s)


@kernel
def ref_restart(rp: Any, rs: Any, t_s: float) -> None:
    """The run starts now (after waiting for ``start``): the rig's reference plays from its time 0."""
    rs[S_BASE_T0] = t_s
    if rs[S_ACTIVE] >= 0.0:
        rp[int(rs[S_ACTIVE]), R_T0] = t_s


# ------------------------------------------------------------------------------------------ handover
@kernel
def plane_take(hdr: Any, pay: Any, work: Any) -> int:
    """The seqlock's read side: the sequence number of a staged change copied into ``work``, or −1."""
    seq = hdr[H_SEQ]
    if seq != hdr[H_APPLIED] and (seq & 1) == 0:
        for j in range(pay.shape[0]):
            work[j] = pay[j]
        if hdr[H_SEQ] == seq:
            return seq
    return -1


@kernel
def plane_apply_changes(
    work: Any, prm: Any, pst: Any, lc: Any, bank: Any, kinds: Any, rp: Any, rs: Any, t_s: float
) -> None:
    """Apply the settings of ``work``: safety limits (the voltage limits through their targets), gains and
    lead, a controller switch, a new reference."""
    w = work
    mask = int(w[F_MASK])
    if mask & M_SAFETY:
        prm[P_SLEW] = w[F_SLEW]
        prm[P_X_MIN] = w[F_X_MIN]
        prm[P_X_MAX] = w[F_X_MAX]
        pst[PST_U_MIN_T] = _pymax(w[F_U_MIN], pst[PST_U_MIN_T])
        pst[PST_U_MAX_T] = _pymin(w[F_U_MAX], pst[PST_U_MAX_T])
        pst[PST_BUSY] = 1.0
    if mask & M_GAINS:
        bank_retune(bank, kinds, lc, w[F_K], w[F_S], w[F_LAG], w[F_LEAD] != 0.0, w[F_KP], w[F_KI], w[F_KD])
    if mask & M_CTRL_KIND:
        bank_switch(lc, kinds, int(w[F_CTRL]), t_s)
    if mask & M_REF:
        ref_change(rp, rs, int(w[F_REF_KIND]), w[F_REF_AMP], w[F_REF_FREQ], w[F_REF_OFF], t_s)


@kernel
def plane_needs_here(work: Any, st: Any) -> bool:
    """Whether :func:`plane_apply_command` will hold, and so needs the reference's present value."""
    state = st[0]
    return (int(work[F_MASK]) & M_CMD) != 0 and int(work[F_CMD]) == CMD_HOLD and state in (ARMED, RUNNING)


@kernel
def plane_apply_command(work: Any, st: Any, rp: Any, rs: Any, here: float, t_s: float) -> int:
    """Apply the command of ``work`` (``here``: the reference's present value, for a hold); the
    ``APPLY_*`` bits of what the caller does in Python: arm the supervisor, request the stop."""
    if (int(work[F_MASK]) & M_CMD) == 0:
        return 0
    cmd = int(work[F_CMD])
    state = st[0]
    if cmd == CMD_START:
        if state == IDLE:
            ref_restart(rp, rs, t_s)
            return APPLY_ARM
        if state in (ARMED, RUNNING):
            ref_resume(rp, rs, t_s)
    elif cmd == CMD_HOLD and state in (ARMED, RUNNING):
        ref_hold(rp, rs, here, t_s)
    elif cmd == CMD_STOP:
        return APPLY_STOP
    return 0


@kernel
def plane_ack(hdr: Any, rcnt: Any, seq: int, t_s: float) -> None:
    """Acknowledge change ``seq``: applied at the tick the stream ring is at, at loop time ``t_s``."""
    hdr[H_APPLIED_TICK] = rcnt[0]
    hdr[H_APPLIED_T_NS] = round(t_s * 1e9)
    hdr[H_APPLIED] = seq


@kernel
def plane_slide(prm: Any, st: Any, pst: Any, t_s: float) -> None:
    """Move the voltage limits to their targets, but never past the present output by more than the slew
    limit allows this tick: the output follows at the slew rate instead of stepping."""
    dt = prm[P_PERIOD]
    if st[S_T] == st[S_T]:
        dt = _pymin(_pymax(t_s - st[S_T], 0.0), dt)
    reach = prm[P_SLEW] * dt * 0.999
    u = st[S_U]
    done = True
    u_max_t, u_min_t = pst[PST_U_MAX_T], pst[PST_U_MIN_T]
    if prm[P_U_MAX] > u_max_t:
        lim = _pymax(u_max_t, u - reach)
        prm[P_U_MAX] = _pymin(lim, prm[P_U_MAX])
        done = done and prm[P_U_MAX] <= u_max_t
    if prm[P_U_MIN] < u_min_t:
        lim = _pymin(u_min_t, u + reach)
        prm[P_U_MIN] = _pymax(lim, prm[P_U_MIN])
        done = done and prm[P_U_MIN] >= u_min_t
    if done:
        pst[PST_BUSY] = 0.0


# ------------------------------------------------------------------------------------------ stream ring
@kernel
def push_tick(
    ring: Any,
    cnt: Any,
    t_s: float,
    ref_um: float,
    xm_um: float,
    x_um: float,
    e_um: float,
    u_v: float,
    f_n: float,
    flags: float,
    latency_us: float,
) -> None:
    """Store one tick's row in the stream ring (the columns of :data:`rtloop.wire.STREAM_COLUMNS`)."""
    n = cnt[0]
    i = n % ring.shape[0]
    ring[i, 0] = t_s
    ring[i, 1] = ref_um
    ring[i, 2] = xm_um
    ring[i, 3] = x_um
    ring[i, 4] = e_um
    ring[i, 5] = u_v
    ring[i, 6] = f_n
    ring[i, 7] = flags
    ring[i, 8] = latency_us
    cnt[0] = n + 1
