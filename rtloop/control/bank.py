"""A run's controllers as one compiled object: the bank a live setting switches within.

The control plane (``rtloop.runtime.control``) lets a running loop switch between the rig's controllers
with a bumpless transfer and retune their gains. For the compiled tick (``rtloop.runtime.compiled``) that
has to happen without Python, so the controllers are packed here into a *bank*: a tuple of
:data:`N_BANK` slots, each a tuple of :data:`N_SLOT` float64 arrays (what the controller's
``bank_arrays()`` returns, padded with empty arrays), the slots' kinds (``KIND_*``), and the live
controller's own state array ``lc`` (``LC_*``: which slot runs, whether a switch is blending in, since
when, over how long). Every operation is one numba kernel on these arrays, and the Python loop calls the
very same kernels (through ``LiveController``), so both loops compute the same numbers to the bit:

- :func:`bank_step`: the active controller's step; during a switch, on its first tick the new one takes
  over from the old (``take_over``: the MRAC family copies the reference model and the inverse's memory,
  the PID sets its integrator to hold the present output), then both run and the new one's output is faded
  in with :func:`smoothstep5` over ``LC_BLEND_S``;
- :func:`bank_retune`: new gains and lead for every controller, the active one bumplessly;
- :func:`bank_switch`: make another slot the active one from this tick on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rtloop.control.kernels import X_E, X_XM, mrac_retune, mrac_step, mrac_take_over
from rtloop.control.pid import PS_E, PS_XM, pid_retune, pid_step, pid_take_over
from rtloop.jitcache import kernel

KIND_NONE, KIND_MRAC, KIND_PID = -1, 0, 1
N_BANK = 3  # mrac, feedforward and pid: the most a rig has (rtloop.app.wiring.build_controllers)
N_SLOT = 6
LC_ACTIVE, LC_OLD, LC_BLENDING, LC_T0, LC_TAKE_OVER, LC_BLEND_S = range(6)
N_LC = 6

Bank = tuple[tuple[Any, ...], ...]


@kernel
def smoothstep5(s: float) -> float:
    """The quintic blend weight 6s⁵ − 15s⁴ + 10s³ on [0, 1]: its first and second derivatives vanish at
    both ends."""
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def bank_kind(controller: object) -> int:
    """The slot kind of ``controller`` (``KIND_NONE``: it has no compiled form)."""
    from rtloop.control.mrac import MracController
    from rtloop.control.pid import PidController

    if isinstance(controller, MracController):
        return KIND_MRAC
    if isinstance(controller, PidController):
        return KIND_PID
    return KIND_NONE


def pack_bank(controllers: list[Any]) -> tuple[Bank, Any] | None:
    """The bank of ``controllers`` (at most :data:`N_BANK`) and their kinds, or None when one of them has
    no compiled form. The arrays are the controllers' own: the bank and the objects share one state."""
    if not 1 <= len(controllers) <= N_BANK:
        return None
    kinds = np.full(N_BANK, KIND_NONE, dtype=np.int64)
    empty = np.zeros(0, dtype=np.float64)
    slots: list[tuple[Any, ...]] = []
    for i, c in enumerate(controllers):
        kind = bank_kind(c)
        if kind == KIND_NONE:
            return None
        arrays = tuple(np.ascontiguousarray(a, dtype=np.float64) for a in c.bank_arrays())
        if any(a is not b for a, b in zip(arrays, c.bank_arrays(), strict=True)):
            return None  # not float64 and contiguous: a copy would not be the controller's state
        kinds[i] = kind
        slots.append(arrays + (empty,) * (N_SLOT - len(arrays)))
    while len(slots) < N_BANK:
        slots.append((empty,) * N_SLOT)
    return tuple(slots), kinds


def scratch_bank(bank: Bank) -> Bank:
    """Copies of every array of ``bank`` (to compile kernels on without touching the controllers)."""
    return tuple(tuple(a.copy() for a in slot) for slot in bank)


def new_lc(active: int, blend_s: float) -> Any:
    """A live controller's state: slot ``active`` runs, no switch blending."""
    lc = np.zeros(N_LC, dtype=np.float64)
    lc[LC_ACTIVE] = lc[LC_OLD] = active
    lc[LC_BLEND_S] = blend_s
    return lc


@kernel(internal=True)
def slot_step(bank: Any, kinds: Any, i: int, ref: float, x: float, f: float, t: float) -> float:
    """One step of the controller in slot ``i``."""
    b = bank[i]
    if kinds[i] == KIND_PID:
        return pid_step(b[0], b[1], ref, x, t)
    return mrac_step(b[0], b[1], b[2], b[3], b[4], ref, x, f, t)


@kernel(internal=True)
def bank_x_m(bank: Any, kinds: Any, lc: Any) -> float:
    """x_m (µm) of the active controller's last step."""
    i = int(lc[LC_ACTIVE])
    b = bank[i]
    if kinds[i] == KIND_PID:
        return b[1][PS_XM]
    return b[1][X_XM]


@kernel(internal=True)
def bank_e(bank: Any, kinds: Any, lc: Any) -> float:
    """e = x − x_m (µm) of the active controller's last step."""
    i = int(lc[LC_ACTIVE])
    b = bank[i]
    if kinds[i] == KIND_PID:
        return b[1][PS_E]
    return b[1][X_E]


@kernel(internal=True)
def _take_over(bank: Any, kinds: Any, i: int, j: int, u_prev: float, ref: float, x: float, t: float) -> None:
    b = bank[i]
    o = bank[j]
    if kinds[i] == KIND_PID:
        pid_take_over(b[0], b[1], u_prev, ref, x, t)
    else:
        mrac_take_over(b[0], b[1], b[3], b[4], b[5], o[0], o[1], o[3], o[4], kinds[j] == KIND_MRAC, ref)


@kernel
def bank_step(
    bank: Any, kinds: Any, lc: Any, u_prev: float, ref: float, x: float, f: float, t: float
) -> float:
    """The raw voltage (V) of this tick: the active controller's, or during a switch the new one's faded
    in over the old one's (``u_prev``: the output the driver has, for the takeover)."""
    a = int(lc[LC_ACTIVE])
    if lc[LC_BLENDING] == 0.0:
        return slot_step(bank, kinds, a, ref, x, f, t)
    old = int(lc[LC_OLD])
    if lc[LC_TAKE_OVER] != 0.0:
        lc[LC_TAKE_OVER] = 0.0
        _take_over(bank, kinds, a, old, u_prev, ref, x, t)
    u_new = slot_step(bank, kinds, a, ref, x, f, t)
    u_old = slot_step(bank, kinds, old, ref, x, f, t)
    w = smoothstep5((t - lc[LC_T0]) / lc[LC_BLEND_S])
    if w >= 1.0:
        lc[LC_BLENDING] = 0.0
        return u_new
    return w * u_new + (1.0 - w) * u_old


@kernel
def bank_switch(lc: Any, kinds: Any, index: int, t_s: float) -> None:
    """Make slot ``index`` the active one from this tick on (its takeover and blend in :func:`bank_step`);
    nothing when it is the active one or not a controller."""
    if index == int(lc[LC_ACTIVE]) or index < 0 or index >= kinds.shape[0] or kinds[index] == KIND_NONE:
        return
    lc[LC_OLD] = lc[LC_ACTIVE]
    lc[LC_ACTIVE] = index
    lc[LC_T0] = t_s
    lc[LC_BLENDING] = 1.0
    lc[LC_TAKE_OVER] = 1.0


@kernel(internal=True)
def bank_retune(
    bank: Any,
    kinds: Any,
    lc: Any,
    k: float,
    s: float,
    lag_s: float,
    lead: bool,
    kp: float,
    ki: float,
    kd: float,
) -> None:
    """New gains and lead for every controller of the bank; the active one keeps its output."""
    a = int(lc[LC_ACTIVE])
    for i in range(kinds.shape[0]):
        b = bank[i]
        if kinds[i] == KIND_PID:
            pid_retune(b[0], b[1], kp, ki, kd, i == a)
        elif kinds[i] == KIND_MRAC:
            mrac_retune(b[0], b[1], b[5], k, s, lag_s, lead, i == a)
