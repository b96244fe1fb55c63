"""Discretisation and sub-stepping shared by the plant blocks.

Every block runs at one fixed internal step h (``PlantConfig.internal_step_s``): its linear parts are
discretised once, at configuration, for that h (zero-order hold, :func:`rtloop.lti.zoh`: what
``scipy.signal.cont2discrete`` computes, without importing scipy.signal), never per tick. A caller's dt
is honoured by running as many internal steps as fit into the time requested so far, keeping the
fractional remainder, so the plant's time is exact on average for any sequence of dt.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
from numpy.typing import NDArray

from rtloop import jitcache
from rtloop.lti import zoh as _zoh

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

Fn = TypeVar("Fn", bound=Callable[..., Any])


def kernel(fn: Fn | None = None, /, *, internal: bool = False) -> Any:
    """:func:`rtloop.jitcache.kernel` for the plant's per-step kernels, compiled without NRT reference
    counting (``_nrt=False``).

    Why: numba increments and decrements the reference count of every array passed to a non-inlined
    njit call, atomically; with the blocks' step functions taking the flat P and S arrays that costs
    ~22 ns per call on this machine (a tick runs ~6 calls × 50 internal steps), against ~1 ns without.
    These kernels never allocate, so they need no NRT; functions that allocate (``substep_counts``,
    ``hyst_reset``) keep it, and may be called from here. ``internal``: as for
    :func:`rtloop.jitcache.kernel`.
    """
    return jitcache.kernel(fn, internal=internal, _nrt=False)


_STEP_TOL = 1e-6
"""A requested time within 1e-6 h of a step boundary counts as reaching it (rounding of t/h)."""


def zoh(a: FloatArray, b: FloatArray, h_s: float) -> tuple[FloatArray, FloatArray]:
    """ẋ = A x + B u discretised for a step of ``h_s`` seconds with the input held: (A_d, B_d)."""
    return _zoh(a, b, h_s)


@jitcache.kernel
def steps_reached(t_acc_s: float, inv_h: float) -> int:
    """Internal steps whose end lies at or before ``t_acc_s`` (with a tolerance of 1e-6 step)."""
    return math.floor(t_acc_s * inv_h + _STEP_TOL)


@jitcache.kernel
def substep_counts(dt_s: FloatArray, inv_h: float) -> IntArray:
    """For each dt of a sequence: how many internal steps advancing by it runs (same arithmetic as
    :class:`SubStepClock`, so streaming and batch agree)."""
    out = np.empty(dt_s.shape[0], dtype=np.int64)
    t = 0.0
    done = 0
    for i in range(dt_s.shape[0]):
        t += dt_s[i]
        n = steps_reached(t, inv_h)
        out[i] = n - done
        done = n
    return out


class SubStepClock:
    """Turns each requested dt into a whole number of internal steps, keeping the remainder."""

    def __init__(self, h_s: float) -> None:
        if not h_s > 0.0:
            raise ValueError("the internal step must be > 0")
        self.h_s = float(h_s)
        self.inv_h = 1.0 / self.h_s
        self.t_s = 0.0
        self.n_done = 0

    def reset(self) -> None:
        """Back to time 0."""
        self.t_s = 0.0
        self.n_done = 0

    def advance(self, dt_s: float) -> int:
        """Account ``dt_s`` seconds; the number of internal steps to run now."""
        if dt_s < 0.0 or dt_s != dt_s:
            raise ValueError(f"dt must be a number >= 0, got {dt_s!r}")
        self.t_s += dt_s
        n = steps_reached(self.t_s, self.inv_h)
        k = n - self.n_done
        self.n_done = n
        return k


class Block(ABC):
    """Base of the plant's blocks: parameters packed into a flat array (for the fused kernel, at an
    offset; for the block on its own, in its own arrays at offset 0) and the sub-step clock of its own
    streaming ``step``. A block is made at rest (its ``reset``); ``at_rest=False`` leaves its own state
    unset, for the plant, which packs the parameters and resets the state in its fused kernel (each
    block's reset is a kernel to load: five loads, 35 ms of a warm start)."""

    NP: ClassVar[int]
    NS: ClassVar[int]

    def _start(self, internal_step_s: float, n_state: int | None = None) -> None:
        """Own parameter and state arrays and the clock; call from ``__init__`` once the fields are set."""
        self.h_s = float(internal_step_s)
        self._p = np.zeros(self.NP)
        self.pack(self._p, 0)
        self._s = np.zeros(self.NS if n_state is None else n_state)
        self._clock = SubStepClock(self.h_s)

    @abstractmethod
    def pack(self, p: FloatArray, p0: int) -> None:
        """Write the block's parameters into ``p[p0 : p0 + NP]``."""

    def _counts(self, t_s: FloatArray) -> IntArray:
        """Internal steps of each interval of the sample times ``t_s`` (batch form)."""
        return substep_counts(np.diff(t_s), 1.0 / self.h_s)


def split_steps(duration_s: float, h_s: float) -> tuple[int, float]:
    """``duration_s`` as (whole internal steps, fraction of a step); within 1e-9 of a whole number of
    steps counts as exactly that many."""
    steps = duration_s / h_s
    near = round(steps)
    if abs(steps - near) < 1e-9:
        return int(near), 0.0
    whole = math.floor(steps)
    return whole, steps - whole


def check_signal(t_s: FloatArray, *columns: FloatArray) -> tuple[FloatArray, ...]:
    """``t_s`` and ``columns`` as contiguous float arrays; t strictly increasing, all finite, equal length."""
    t = np.ascontiguousarray(t_s, dtype=float)
    if t.ndim != 1 or t.shape[0] < 1:
        raise ValueError("t_s must be a 1-D array with at least one sample")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0.0):
        raise ValueError("t_s must be finite and strictly increasing")
    out = [t]
    for c in columns:
        a = np.ascontiguousarray(c, dtype=float)
        if a.shape != t.shape:
            raise ValueError(f"every column must have the shape of t_s {t.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("every input column must be finite")
        out.append(a)
    return tuple(out)
