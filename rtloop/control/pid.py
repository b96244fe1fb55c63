"""Baseline: a PID with anti-windup and a derivative filter, straight from error to volts.

u = bias + K_p·e + I + D with e = r − x (µm) and
- I integrates K_i·e (V) with conditional integration: it is frozen while the output is saturated in the
  direction the error pushes, and clamped to the voltage range, so it never winds up against the clamp;
- D = −K_d·ẋ_f: derivative on the measurement (no kick on reference steps) through a one-pole low-pass
  of time constant ``d_filter_s``, exactly discretised for each tick's measured dt.
No hysteresis compensation: this is what a plain feedback loop achieves on the stage.

The settings live in a parameter array and the state in a state array (``PP_*``, ``PS_*``), and each
step, gain change and takeover is one numba kernel on them: the Python loop calls them through the
methods below, the compiled tick (``rtloop.runtime.compiled``, through ``rtloop.control.bank``) calls the
same kernels, so both loops compute the same numbers to the bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.base import Measurement
from rtloop.jitcache import kernel

# parameters (float64 array ``pp``) and state (``ps``)
PP_KP, PP_KI, PP_KD, PP_DF, PP_BIAS, PP_UMIN, PP_UMAX, PP_T = range(8)
N_PP = 8
PS_I, PS_XPREV, PS_TPREV, PS_XDOT, PS_XM, PS_E = range(6)
N_PS = 6


@dataclass
class PidSettings:
    """Gains in V/µm, V/(µm·s) and V·s/µm; derivative filter time constant (s); output limits and bias (V);
    nominal period (s) for the first tick."""

    kp_v_per_um: float = 0.0
    ki_v_per_um_s: float = 0.0
    kd_v_s_per_um: float = 0.0
    d_filter_s: float = 1e-4
    bias_v: float = 0.0
    u_min_v: float = -1e9
    u_max_v: float = 1e9
    period_s: float = 1e-3


@kernel(internal=True)
def _clamp(v: float, lo: float, hi: float) -> float:
    """Python's ``min(max(v, lo), hi)``, with its answer for nan too."""
    if lo > v:
        v = lo
    if hi < v:
        v = hi
    return v


@kernel
def pid_reset(ps: Any) -> None:
    """Integrator empty, derivative filter at rest."""
    ps[PS_I] = 0.0
    ps[PS_XPREV] = math.nan
    ps[PS_TPREV] = math.nan
    ps[PS_XDOT] = 0.0
    ps[PS_XM] = 0.0
    ps[PS_E] = 0.0


@kernel
def pid_step(pp: Any, ps: Any, ref_um: float, x: float, t: float) -> float:
    """The control voltage (V) for reference ``ref_um`` and measured ``x`` (µm) at ``t`` (s)."""
    ps[PS_XM] = ref_um
    if x != x:
        return math.nan
    t_prev = ps[PS_TPREV]
    dt = t - t_prev if t_prev == t_prev else pp[PP_T]
    if not dt > 0.0:
        dt = pp[PP_T]
    # after a stall (a VM pause, held samples) integrate at most ten periods: the gap is not error
    # the loop could have acted on, and integrating all of it overshoots when the loop resumes
    cap = 10.0 * pp[PP_T]
    if cap < dt:
        dt = cap
    x_prev = ps[PS_XPREV]
    if x_prev == x_prev:
        raw = (x - x_prev) / dt
        a = math.exp(-dt / pp[PP_DF]) if pp[PP_DF] > 0.0 else 0.0
        ps[PS_XDOT] = a * ps[PS_XDOT] + (1.0 - a) * raw
    ps[PS_XPREV] = x
    ps[PS_TPREV] = t
    e = ref_um - x
    ps[PS_E] = x - ref_um
    u = pp[PP_BIAS] + pp[PP_KP] * e + ps[PS_I] - pp[PP_KD] * ps[PS_XDOT]
    pushing_up = e > 0.0
    saturated = (u >= pp[PP_UMAX] and pushing_up) or (u <= pp[PP_UMIN] and not pushing_up)
    if not saturated:
        i = ps[PS_I] + pp[PP_KI] * e * dt
        ps[PS_I] = _clamp(i, pp[PP_UMIN] - pp[PP_BIAS], pp[PP_UMAX] - pp[PP_BIAS])
    return u


@kernel
def pid_retune(pp: Any, ps: Any, kp: float, ki: float, kd: float, active: bool) -> None:
    """New gains; when ``active`` the integrator absorbs the change of K_p·e − K_d·ẋ (bumpless)."""
    if active and ps[PS_TPREV] == ps[PS_TPREV]:
        e = -ps[PS_E]
        i = ps[PS_I] + (pp[PP_KP] - kp) * e - (pp[PP_KD] - kd) * ps[PS_XDOT]
        ps[PS_I] = _clamp(i, pp[PP_UMIN] - pp[PP_BIAS], pp[PP_UMAX] - pp[PP_BIAS])
    pp[PP_KP] = kp
    pp[PP_KI] = ki
    pp[PP_KD] = kd


@kernel
def pid_take_over(pp: Any, ps: Any, u_prev_v: float, ref_um: float, x: float, t: float) -> None:
    """Become the running controller: this tick's output equals ``u_prev_v`` (see
    :meth:`PidController.take_over`)."""
    ps[PS_XDOT] = 0.0
    ps[PS_XPREV] = x
    ps[PS_TPREV] = t - pp[PP_T]
    i = u_prev_v - pp[PP_BIAS] - pp[PP_KP] * (ref_um - x)
    ps[PS_I] = _clamp(i, pp[PP_UMIN] - pp[PP_BIAS], pp[PP_UMAX] - pp[PP_BIAS])


class PidController:
    """PID behind the Controller seam; x_m is the reference itself."""

    def __init__(self, settings: PidSettings) -> None:
        if settings.u_max_v <= settings.u_min_v:
            raise ValueError("u_max_v must exceed u_min_v")
        self.settings = settings
        st = settings
        self._pp = np.array(
            [
                st.kp_v_per_um,
                st.ki_v_per_um_s,
                st.kd_v_s_per_um,
                st.d_filter_s,
                st.bias_v,
                st.u_min_v,
                st.u_max_v,
                st.period_s,
            ],
            dtype=np.float64,
        )
        self._ps = np.zeros(N_PS, dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        """Integrator empty, derivative filter at rest (in place: the arrays stay the same objects)."""
        pid_reset(self._ps)

    @property
    def _i(self) -> float:
        """The integrator (V)."""
        return float(self._ps[PS_I])

    @property
    def x_m_um(self) -> float:
        """The reference of the last step (µm): the PID follows it directly."""
        return float(self._ps[PS_XM])

    @property
    def e_um(self) -> float:
        """x − ref (µm) of the last step."""
        return float(self._ps[PS_E])

    def bank_arrays(self) -> tuple[Any, ...]:
        """Its arrays for ``rtloop.control.bank``: parameters and state."""
        return (self._pp, self._ps)

    def retune(
        self,
        k: float,
        s: float,
        lag_s: float,
        lead: bool,
        kp: float,
        ki: float,
        kd: float,
        active: bool,
    ) -> None:
        """New gains (V/µm, V/(µm·s), V·s/µm) at a tick boundary. When ``active`` the integrator absorbs
        the change of K_p·e − K_d·ẋ, so the output does not step (a bumpless change of gains). The MRAC's
        k, s and lead are not this controller's."""
        pid_retune(self._pp, self._ps, float(kp), float(ki), float(kd), bool(active))
        self._sync_settings()

    def _sync_settings(self) -> None:
        st, pp = self.settings, self._pp
        st.kp_v_per_um, st.ki_v_per_um_s, st.kd_v_s_per_um = (
            float(pp[PP_KP]),
            float(pp[PP_KI]),
            float(pp[PP_KD]),
        )

    def take_over(self, other: object, u_prev_v: float, ref_um: float, measurement: Measurement) -> None:
        """Become the running controller at a tick boundary: the integrator is set so that this tick's
        output equals ``u_prev_v``, the output the driver has (the classic bumpless transfer), and the
        derivative filter starts at rest at the present x."""
        pid_take_over(self._pp, self._ps, float(u_prev_v), float(ref_um), measurement.x_um, measurement.t_s)

    def step(self, ref_um: float, measurement: Measurement) -> float:
        """The control voltage (V) for this tick."""
        return float(pid_step(self._pp, self._ps, ref_um, measurement.x_um, measurement.t_s))
