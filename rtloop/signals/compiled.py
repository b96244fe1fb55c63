"""Waveforms inside compiled code: a waveform packed into one float64 array, and its value in numba.

The compiled tick (``rtloop.runtime.compiled``) and the simulated plant's compiled driver evaluate the
reference and the load actuator's signal without calling Python. :func:`pack` gives the array of a
:class:`~rtloop.signals.waveforms.Sine`, :class:`~rtloop.signals.waveforms.MultiSine`,
:class:`~rtloop.signals.waveforms.Triangle` or :class:`~rtloop.signals.waveforms.Steps` (None for any other
kind: the caller keeps the Python loop), and :func:`wave_value` computes exactly what ``value(t)``
computes, operation for operation, so both loops see the same numbers to the bit.

Layout: ``[kind, offset, amplitude, w or freq, phase, ramp_s, n, ...]`` (see :func:`pack`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rtloop.jitcache import kernel
from rtloop.signals.waveforms import MultiSine, Sine, Steps, Triangle, Waveform

FloatArray = NDArray[np.float64]

W_NONE, W_SINE, W_MULTISINE, W_TRIANGLE, W_STEPS = 0, 1, 2, 3, 4
_HEADER = 7  # kind, offset, amplitude, w (rad/s) or freq (Hz), phase (rad), ramp_s, n


def pack(wave: Waveform | None) -> FloatArray | None:
    """The packed array of ``wave`` (None: no waveform, the array of a constant 0), or None when its kind
    has no compiled form."""
    out = np.zeros(_HEADER)
    if wave is None:
        return out
    if type(wave) is Sine:
        out[:6] = (W_SINE, wave.offset, wave.amplitude, wave._w, wave.phase_rad, wave.ramp_s)
        return out
    if type(wave) is Triangle:
        out[:6] = (W_TRIANGLE, wave.offset, wave.amplitude, wave.freq_hz, 0.0, wave.ramp_s)
        return out
    if type(wave) is MultiSine:
        n = len(wave.w)
        out[:7] = (W_MULTISINE, wave.offset, 0.0, 0.0, 0.0, wave.ramp_s, n)
        return np.concatenate([out, wave.amplitudes, wave.w, wave.phases]).astype(np.float64)
    if type(wave) is Steps:
        n = len(wave.times)
        out[:7] = (W_STEPS, wave.initial, 0.0, 0.0, 0.0, 0.0, n)
        return np.concatenate([out, wave.times, wave.levels]).astype(np.float64)
    return None


@kernel(nogil=True)
def _ramp_gain(t: float, ramp_s: float) -> float:
    if ramp_s <= 0.0 or t >= ramp_s:
        return 1.0
    if t <= 0.0:
        return 0.0
    return 0.5 - 0.5 * math.cos(math.pi * t / ramp_s)


@kernel(nogil=True, internal=True)
def wave_value(wp: FloatArray, t: float) -> float:
    """The packed waveform ``wp`` at time ``t`` (s): what its ``value(t)`` returns."""
    kind = int(wp[0])
    if kind == W_SINE:
        return wp[1] + _ramp_gain(t, wp[5]) * wp[2] * math.sin(wp[3] * t + wp[4])
    if kind == W_TRIANGLE:
        ph = (wp[3] * t + 0.25) % 1.0
        tri = 4.0 * ph - 1.0 if ph < 0.5 else 3.0 - 4.0 * ph
        return wp[1] + _ramp_gain(t, wp[5]) * wp[2] * tri
    if kind == W_MULTISINE:
        n = int(wp[6])
        s = 0.0
        for k in range(n):
            s += wp[_HEADER + k] * math.sin(wp[_HEADER + n + k] * t + wp[_HEADER + 2 * n + k])
        return wp[1] + _ramp_gain(t, wp[5]) * s
    if kind == W_STEPS:
        n = int(wp[6])
        v = wp[1]
        for k in range(n):
            if t >= wp[_HEADER + k]:
                v = wp[_HEADER + n + k]
            else:
                break
        return v
    return 0.0
