"""The safety supervisor: stands between the controller and the driver on every tick.

What reaches the driver is always inside [u_min_v, u_max_v] and never changes faster than
``slew_v_per_s`` (over the time that really elapsed since the previous output, at most one period), for
any controller output: nan, ±inf and 1e308 included. On top of that it watches the sample:

==================== =======================================================================
fault kind           when
==================== =======================================================================
sensor_nonfinite     x_um is nan or ±inf
device_error         the driver flagged ``STATUS_DEVICE_ERROR`` on the sample
sensor_saturated     the driver flagged ``STATUS_SATURATED`` (the sensor is at its range end)
envelope             x_um outside [x_min_um, x_max_um]
stale_sensor         ``stale_ticks`` samples in a row flagged ``STATUS_STALE``
stuck_sensor         x_um bit-identical for ``stuck_ticks`` ticks while u moved ≥ ``stuck_min_du_v``
controller_nonfinite the controller returned nan or ±inf
driver_timeout       ``max_driver_timeouts`` reads in a row timed out
driver_error         the driver raised (transport, device reply, device fault)      (from the loop)
controller_error     the controller raised                                         (from the loop)
overrun              ``max_consecutive_overruns`` ticks in a row ended past the next deadline (loop)
recorder             the recording could not keep up or could not be written       (from the loop)
==================== =======================================================================

A fault latches: the output ramps from where it is to ``safe_v`` at |u − safe_v| / ``ramp_s`` (never
faster than the slew limit, so with ``ramp_s = 0`` at the slew limit) and the run ends once it is there.
A stop (end of the run, SIGINT/SIGTERM) ramps the same way.

State machine, explicit and logged (off the tick, by the daemon)::

    idle ─arm─► armed ─first tick─► running ─stop─► stopping ─at safe_v─► stopped
                                       └──fault──► fault ────at safe_v─► stopped   (fault stays latched)

The per-tick work is one numba call on two preallocated float64 arrays (state and parameters).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.base import STATUS_DEVICE_ERROR, STATUS_SATURATED, STATUS_STALE, HardwareLimits
from rtloop.config import SafetyConfig
from rtloop.jitcache import kernel

# ------------------------------------------------------------------------------------------ states
IDLE, ARMED, RUNNING, STOPPING, FAULT, STOPPED = 0, 1, 2, 3, 4, 5
STATE_NAMES = ("idle", "armed", "running", "stopping", "fault", "stopped")

# ------------------------------------------------------------------------------------------ faults
FAULT_KINDS = (
    "",
    "sensor_nonfinite",
    "device_error",
    "sensor_saturated",
    "envelope",
    "stale_sensor",
    "stuck_sensor",
    "controller_nonfinite",
    "driver_timeout",
    "driver_error",
    "controller_error",
    "overrun",
    "recorder",
)
_F = {name: i for i, name in enumerate(FAULT_KINDS)}
F_SENSOR_NONFINITE = _F["sensor_nonfinite"]
F_DEVICE_ERROR = _F["device_error"]
F_SATURATED = _F["sensor_saturated"]
F_ENVELOPE = _F["envelope"]
F_STALE = _F["stale_sensor"]
F_STUCK = _F["stuck_sensor"]
F_CONTROLLER_NONFINITE = _F["controller_nonfinite"]
F_DRIVER_TIMEOUT = _F["driver_timeout"]

# ------------------------------------------------------------------------------------------ tick flags
FLAG_CLAMPED = 1  # the controller asked for a voltage outside [u_min_v, u_max_v]
FLAG_SLEW = 2  # the slew limit cut the step
FLAG_HOLD = 4  # no fresh sample this tick (driver timeout): the output was held
FLAG_STOPPING = 8  # ramping to safe_v for a stop
FLAG_FAULT = 16  # a fault is latched
FLAG_TRANSITION = 32  # the supervisor changed state on this tick

# ------------------------------------------------------------------------------------------ layout
# state array
S_STATE, S_U, S_T, S_FAULT, S_FAULT_T, S_FAULT_VALUE, S_FLAGS = 0, 1, 2, 3, 4, 5, 6
S_STALE_N, S_STUCK_N, S_X_LAST, S_U_LO, S_U_HI, S_RATE, S_TIMEOUTS, S_FAULT_AUX = range(7, 15)
N_STATE = 15
# parameter array
P_U_MIN, P_U_MAX, P_SLEW, P_SAFE, P_RAMP_S, P_X_MIN, P_X_MAX = 0, 1, 2, 3, 4, 5, 6
P_STALE_TICKS, P_STUCK_TICKS, P_STUCK_DU, P_PERIOD, P_MAX_TIMEOUTS = 7, 8, 9, 10, 11
N_PARAM = 12


@kernel
def _latch(st: Any, prm: Any, code: int, t_s: float, value: float, aux: float) -> None:
    """Latch fault ``code`` (if none is latched yet) and start the ramp to safe_v. Its callers pass the
    code as ``int(np.int64(F_...))`` and ``aux`` as a float: numba compiles one version per literal constant
    otherwise (nine of this function, a second of a cold start)."""
    state = st[S_STATE]
    if st[S_FAULT] == 0.0 and (state in (RUNNING, STOPPING)):
        st[S_FAULT] = code
        st[S_FAULT_T] = t_s
        st[S_FAULT_VALUE] = value
        st[S_FAULT_AUX] = aux
        st[S_STATE] = FAULT
        _start_ramp(st, prm)
        st[S_FLAGS] = float(int(st[S_FLAGS]) | FLAG_TRANSITION)


@kernel
def _start_ramp(st: Any, prm: Any) -> None:
    du = abs(st[S_U] - prm[P_SAFE])
    rate = prm[P_SLEW]
    if prm[P_RAMP_S] > 0.0 and du > 0.0:
        rate = min(rate, du / prm[P_RAMP_S])
    st[S_RATE] = rate


@kernel
def _filter(st: Any, prm: Any, u_raw: float, x_um: float, status: int, t_s: float, sample_ok: int) -> float:
    """One tick: the voltage for the driver (V) given the controller's ``u_raw`` (V) and the sample."""
    flags = 0
    state = st[S_STATE]
    if state == ARMED:
        st[S_STATE] = RUNNING
        state = RUNNING
        flags |= FLAG_TRANSITION
    st[S_FLAGS] = flags
    watching = state in (RUNNING, STOPPING)
    # ---- the sample
    if watching:
        if sample_ok:
            st[S_TIMEOUTS] = 0.0
            if not math.isfinite(x_um):
                _latch(st, prm, int(np.int64(F_SENSOR_NONFINITE)), t_s, x_um, 0.0)
            elif status & STATUS_DEVICE_ERROR:
                _latch(st, prm, int(np.int64(F_DEVICE_ERROR)), t_s, x_um, float(status))
            elif status & STATUS_SATURATED:
                _latch(st, prm, int(np.int64(F_SATURATED)), t_s, x_um, float(status))
            elif x_um < prm[P_X_MIN] or x_um > prm[P_X_MAX]:
                _latch(st, prm, int(np.int64(F_ENVELOPE)), t_s, x_um, 0.0)
            else:
                if status & STATUS_STALE:
                    st[S_STALE_N] += 1.0
                    if prm[P_STALE_TICKS] > 0 and st[S_STALE_N] >= prm[P_STALE_TICKS]:
                        _latch(st, prm, int(np.int64(F_STALE)), t_s, x_um, st[S_STALE_N])
                else:
                    st[S_STALE_N] = 0.0
                # stuck: bit-identical x while the output moves (a disconnected or frozen sensor)
                if x_um == st[S_X_LAST]:
                    st[S_STUCK_N] += 1.0
                else:
                    st[S_STUCK_N] = 0.0
                    st[S_X_LAST] = x_um
                    st[S_U_LO] = st[S_U]
                    st[S_U_HI] = st[S_U]
                if (
                    prm[P_STUCK_TICKS] > 0
                    and st[S_STUCK_N] >= prm[P_STUCK_TICKS]
                    and st[S_U_HI] - st[S_U_LO] >= prm[P_STUCK_DU]
                ):
                    _latch(st, prm, int(np.int64(F_STUCK)), t_s, x_um, st[S_U_HI] - st[S_U_LO])
        else:
            st[S_TIMEOUTS] += 1.0
            if st[S_TIMEOUTS] >= prm[P_MAX_TIMEOUTS]:
                _latch(st, prm, int(np.int64(F_DRIVER_TIMEOUT)), t_s, st[S_TIMEOUTS], 0.0)
    state = st[S_STATE]
    if state == RUNNING and sample_ok and not math.isfinite(u_raw):
        _latch(st, prm, int(np.int64(F_CONTROLLER_NONFINITE)), t_s, u_raw, 0.0)
        state = st[S_STATE]
    flags = int(st[S_FLAGS])
    # ---- the output
    u_prev = st[S_U]
    dt = prm[P_PERIOD]
    if st[S_T] == st[S_T]:  # not nan: there was a previous output
        dt = t_s - st[S_T]
        if dt > prm[P_PERIOD]:
            dt = prm[P_PERIOD]
        if dt < 0.0:
            dt = 0.0
    if state == RUNNING:
        if not sample_ok:
            target = u_prev
            flags |= FLAG_HOLD
        else:
            target = u_raw
            if target > prm[P_U_MAX]:
                target = prm[P_U_MAX]
                flags |= FLAG_CLAMPED
            elif target < prm[P_U_MIN]:
                target = prm[P_U_MIN]
                flags |= FLAG_CLAMPED
        max_step = prm[P_SLEW] * dt
    else:  # stopping, fault, and anything else: towards the safe voltage
        target = prm[P_SAFE]
        max_step = st[S_RATE] * dt
        if state == STOPPING:
            flags |= FLAG_STOPPING
        elif state == FAULT:
            flags |= FLAG_FAULT
    step = target - u_prev
    if step > max_step:
        u = u_prev + max_step
        flags |= FLAG_SLEW if state == RUNNING else 0
    elif step < -max_step:
        u = u_prev - max_step
        flags |= FLAG_SLEW if state == RUNNING else 0
    else:
        u = target
    # defence in depth against rounding: the limits hold exactly
    if u > prm[P_U_MAX]:
        u = prm[P_U_MAX]
    if u < prm[P_U_MIN]:
        u = prm[P_U_MIN]
    if (state in (STOPPING, FAULT)) and u == prm[P_SAFE]:
        st[S_STATE] = STOPPED
        flags |= FLAG_TRANSITION
    if u < st[S_U_LO]:
        st[S_U_LO] = u
    if u > st[S_U_HI]:
        st[S_U_HI] = u
    st[S_U] = u
    st[S_T] = t_s
    st[S_FLAGS] = flags
    return u


_DETAILS: dict[str, Callable[[float, float, SafetyConfig], str]] = {
    "sensor_nonfinite": lambda v, aux, c: f"x_um = {v}",
    "device_error": lambda v, aux, c: (
        f"the driver flagged a device error on the sample (status 0x{int(aux):x})"
    ),
    "sensor_saturated": lambda v, aux, c: (
        f"the sensor is at the end of its range (x_um = {v:g}, status 0x{int(aux):x})"
    ),
    "envelope": lambda v, aux, c: f"x_um = {v:g} outside [{c.x_min_um:g}, {c.x_max_um:g}]",
    "stale_sensor": lambda v, aux, c: f"{int(v)} samples in a row flagged stale",
    "stuck_sensor": lambda v, aux, c: (
        f"x_um frozen at {v:g} for {c.stuck_ticks} ticks while u moved {aux:.3g} V"
    ),
    "controller_nonfinite": lambda v, aux, c: f"controller output = {v} V",
    "driver_timeout": lambda v, aux, c: f"{int(v)} reads in a row timed out",
}
"""The explanation of each fault the kernel latches, from the value that tripped it."""


@dataclass(frozen=True)
class Fault:
    """A latched fault: when (s on the loop clock), what kind (see the module table), why."""

    t_s: float
    kind: str
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "kind": self.kind, "detail": self.detail}


@dataclass(frozen=True)
class Transition:
    """A change of the supervisor's state."""

    t_s: float
    old: str
    new: str
    why: str = ""

    def line(self) -> str:
        """One line for the log."""
        why = f": {self.why}" if self.why else ""
        return f"safety: {self.old} → {self.new} at t = {self.t_s:.6f} s{why}"


class Supervisor:
    """The safety supervisor of one run; see the module docstring.

    ``limits`` (the driver's own range) narrow [u_min_v, u_max_v] further where they are tighter.
    ``on_transition`` is called with each :class:`Transition` (the daemon queues it for logging off the
    tick); it runs only on the rare ticks where the state changes.
    """

    def __init__(
        self,
        config: SafetyConfig,
        period_s: float,
        limits: HardwareLimits | None = None,
        on_transition: Callable[[Transition], None] | None = None,
    ) -> None:
        self.config = config
        u_min, u_max = config.u_min_v, config.u_max_v
        if limits is not None:
            u_min, u_max = max(u_min, limits.u_min_v), min(u_max, limits.u_max_v)
            if not u_max > u_min:
                raise ValueError(
                    f"safety range [{config.u_min_v:g}, {config.u_max_v:g}] V and the hardware range "
                    f"[{limits.u_min_v:g}, {limits.u_max_v:g}] V do not overlap"
                )
        self.u_min_v, self.u_max_v = u_min, u_max
        self.safe_v = min(max(config.safe_v, u_min), u_max)
        self.period_s = float(period_s)
        self.prm = np.zeros(N_PARAM, dtype=np.float64)
        p = self.prm
        p[P_U_MIN], p[P_U_MAX], p[P_SLEW], p[P_SAFE] = u_min, u_max, config.slew_v_per_s, self.safe_v
        p[P_RAMP_S], p[P_X_MIN], p[P_X_MAX] = config.ramp_s, config.x_min_um, config.x_max_um
        p[P_STALE_TICKS], p[P_STUCK_TICKS] = config.stale_ticks, config.stuck_ticks
        p[P_STUCK_DU], p[P_PERIOD], p[P_MAX_TIMEOUTS] = (
            config.stuck_min_du_v,
            period_s,
            config.max_driver_timeouts,
        )
        self.st = np.zeros(N_STATE, dtype=np.float64)
        self.faults: list[Fault] = []
        self.transitions: list[Transition] = []
        self.on_transition = on_transition
        self._logged = IDLE  # the last state logged (the kernel moves st[S_STATE] on its own)
        self._reset_state()

    def _reset_state(self) -> None:
        st = self.st
        st[:] = 0.0
        st[S_STATE] = IDLE
        st[S_U] = self.safe_v
        st[S_T] = math.nan
        st[S_X_LAST] = math.nan
        st[S_U_LO] = st[S_U_HI] = self.safe_v

    # ------------------------------------------------------------------------------------ state
    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the tick kernel on scratch state, so the first real tick
        does not pay for it."""
        st = self.st.copy()
        st[S_STATE] = ARMED
        _filter(st, self.prm, 0.0, 0.0, 0, 0.0, True)
        _latch(st, self.prm, F_SENSOR_NONFINITE, 0.0, 0.0, 0.0)
        _start_ramp(st, self.prm)

    @property
    def state(self) -> int:
        """The state code (``IDLE`` … ``STOPPED``)."""
        return int(self.st[S_STATE])

    @property
    def state_name(self) -> str:
        return STATE_NAMES[self.state]

    @property
    def u_v(self) -> float:
        """The last output (V)."""
        return float(self.st[S_U])

    @property
    def faulted(self) -> bool:
        """True once a fault has latched."""
        return bool(self.faults) or self.st[S_FAULT] != 0.0

    @property
    def done(self) -> bool:
        """True when the output has reached safe_v after a stop or a fault."""
        return self.state == STOPPED

    def _move(self, new: int, t_s: float, why: str = "") -> None:
        self.st[S_STATE] = new
        self._log(Transition(t_s, STATE_NAMES[self._logged], STATE_NAMES[new], why))

    def _log(self, tr: Transition) -> None:
        self._logged = STATE_NAMES.index(tr.new)
        self.transitions.append(tr)
        if self.on_transition is not None:
            self.on_transition(tr)

    def arm(self) -> None:
        """idle → armed: the output starts from safe_v; the first ``filter`` call starts running."""
        self._reset_state()
        self.faults.clear()
        self._logged = IDLE
        self._move(ARMED, 0.0)

    # ------------------------------------------------------------------------------------ the tick
    def filter(self, u_raw: float, x_um: float, status: int, t_s: float, sample_ok: bool = True) -> float:
        """The voltage for the driver (V). ``sample_ok`` is False on a tick whose read timed out."""
        u = _filter(self.st, self.prm, u_raw, x_um, status, t_s, sample_ok)
        if self.st[S_FLAGS] >= FLAG_TRANSITION:  # FLAG_TRANSITION is the highest flag bit: cheap test
            self._take_transition(t_s)
        return u

    @property
    def flags(self) -> float:
        """The ``FLAG_*`` bits of the last tick (a float: it goes into the float ring as is)."""
        return float(self.st[S_FLAGS])

    def _take_transition(self, t_s: float) -> None:
        """Log what the kernel did on this tick: armed → running, → fault (latched), → stopped."""
        st = self.st
        new = int(st[S_STATE])
        code = int(st[S_FAULT])
        if self._logged == ARMED and new != ARMED:
            self._log(Transition(t_s, "armed", "running"))
        if code and not any(f.kind == FAULT_KINDS[code] for f in self.faults):
            fault = Fault(float(st[S_FAULT_T]), FAULT_KINDS[code], self._detail(code))
            self.faults.append(fault)
            self._log(
                Transition(fault.t_s, STATE_NAMES[self._logged], "fault", f"{fault.kind} ({fault.detail})")
            )
        if new == STOPPED and self._logged != STOPPED:
            self._log(
                Transition(t_s, STATE_NAMES[self._logged], "stopped", f"output at safe_v = {self.safe_v:g} V")
            )

    def _detail(self, code: int) -> str:
        """Why the kernel latched fault ``code``: the value it saw (v) and its second figure (aux)."""
        v, aux = float(self.st[S_FAULT_VALUE]), float(self.st[S_FAULT_AUX])
        return _DETAILS[FAULT_KINDS[code]](v, aux, self.config)

    def trip(self, kind: str, t_s: float, detail: str) -> None:
        """A fault found outside the kernel (driver error, controller error, overrun, recorder)."""
        if kind not in _F or not kind:
            raise ValueError(f"unknown fault kind {kind!r}")
        if any(f.kind == kind for f in self.faults):
            return
        self.faults.append(Fault(float(t_s), kind, detail))
        if self.state in (ARMED, RUNNING, STOPPING):
            self.st[S_FAULT] = _F[kind]
            self.st[S_FAULT_T] = t_s
            _start_ramp(self.st, self.prm)
            self._move(FAULT, t_s, f"{kind} ({detail})")
        else:  # already faulted or stopped: a second cause, logged and kept in the list
            self._log(Transition(t_s, self.state_name, self.state_name, f"also {kind} ({detail})"))

    def stop(self, t_s: float, why: str) -> None:
        """running → stopping: ramp to safe_v (end of the run, a signal). No effect in other states."""
        if self.state in (ARMED, RUNNING):
            _start_ramp(self.st, self.prm)
            self._move(STOPPING, t_s, why)

    def finish(self, t_s: float) -> None:
        """The run is over (the driver is at its safe state): → stopped, whatever the ramp's progress."""
        if self.state != STOPPED:
            self._move(STOPPED, t_s, "run ended")
