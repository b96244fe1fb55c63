"""The simulated driver's read and write as numba functions, for the compiled tick of ``rtloop.runtime``.

:meth:`sim_backends.driver.SimDriver.compiled_io` hands the compiled tick a :class:`SimIO`: the plant's
packed parameters P and state S, the load actuator's signal packed (``rtloop.signals.compiled``), the
sensor noise generator and the driver's own figures (last command, time of the last read, limits).
:func:`sim_read` and :func:`sim_write` then do what ``SimDriver.read`` and ``SimDriver.write`` do, to the
bit: advance the plant by the time elapsed since the last read with the last command held, and return the
sample; clamp and hold the command.

One difference in how, not in what: the Python plant takes its sensor noise from a chunk of 32 768
normals that it refills when it runs out (~0.4 ms on the tick, every 3 277 ticks at 10 kHz: a late tick
each time). Here the chunk's remaining values are used first, then each normal is drawn from the same
generator when the step needs it (numba draws a NumPy ``Generator``'s normals exactly as NumPy does), so
the stream is the same one and no tick pays for a refill. :meth:`SimIO.finish` leaves the chunk marked
used up, so a later Python step refills it from where the generator stands.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.base import STATUS_NO_LOAD, STATUS_OK, STATUS_SATURATED
from rtloop.jitcache import kernel
from rtloop.signals.compiled import pack, wave_value
from sim_backends import amplifier as amp
from sim_backends import creep as crp
from sim_backends import hysteresis as hys
from sim_backends import mechanics as mec
from sim_backends import sensor as sen
from sim_backends.discrete import steps_reached
from sim_backends.plant import (
    P_AMP,
    P_CP_LEN,
    P_CP_OFF,
    P_CRP,
    P_CS_LEN,
    P_CS_OFF,
    P_HYS,
    P_INV_H,
    P_MEC,
    P_NOISE_LEN,
    P_NOISE_OFF,
    P_SEN,
    S_AMP,
    S_CRP,
    S_DONE,
    S_HYS,
    S_MEC,
    S_NOISE_IDX,
    S_SEN,
    S_T,
    Plant,
)

FloatArray = NDArray[np.float64]

# the driver's figures (float64 array ``io``)
IO_U, IO_T_LAST, IO_U_MIN, IO_U_MAX, IO_Q_PER_V, IO_HAS_LOAD, IO_HAS_WAVE = range(7)
N_IO = 7


@kernel(nogil=True, internal=True)
def _normal(p: FloatArray, s: FloatArray, rng: Any, k: int) -> float:
    """The k-th normal of the stream since the chunk was filled: from the chunk while it lasts, then
    straight from the generator (which stands just past the chunk)."""
    if k < int(p[P_NOISE_LEN]):
        return s[int(p[P_NOISE_OFF]) + k]
    return rng.standard_normal()


@kernel(nogil=True)
def plant_advance_drawing(
    p: FloatArray, s: FloatArray, rng: Any, u_v: float, q_n: float, dt_s: float
) -> None:
    """``plant_advance`` with the noise drawn as described in the module docstring."""
    s[S_T] += dt_s
    target = steps_reached(s[S_T], p[P_INV_H])
    done = int(s[S_DONE])
    k = int(s[S_NOISE_IDX])
    # the CRPI views sliced here, not by plant._crpi_arrays: that kernel runs without NRT, and views it
    # returned to this (NRT) function would be released once too often
    a, n = int(p[P_CP_OFF]), int(p[P_CP_LEN])
    b, m = int(p[P_CS_OFF]), int(p[P_CS_LEN])
    cp = p[a : a + n]
    cs = s[b : b + m]
    while done < target:
        n0 = _normal(p, s, rng, k)
        n1 = _normal(p, s, rng, k + 1)
        us = amp.amp_substep(p, P_AMP, s, S_AMP, u_v)
        z = hys.hyst_substep(p, P_HYS, s, S_HYS, cp, cs, us, s[S_MEC + 2])
        zc = crp.creep_substep(p, P_CRP, s, S_CRP, z)
        x = mec.mech_substep(p, P_MEC, s, S_MEC, zc, q_n)
        sen.sensor_substep(p, P_SEN, s, S_SEN, x, s[S_MEC + 2], n0, n1)
        k += sen.NOISE_PER_STEP
        done += 1
    s[S_DONE] = done
    nlen = int(p[P_NOISE_LEN])
    s[S_NOISE_IDX] = k if k < nlen else nlen


@kernel(nogil=True)
def sim_read(
    io: FloatArray, p: FloatArray, s: FloatArray, load_wave: FloatArray, rng: Any, now_s: float
) -> tuple[float, float, int]:
    """``SimDriver.read`` at ``now_s`` (the loop's clock, s): (x_um, f_n, status)."""
    dt = now_s - io[IO_T_LAST]
    if dt > 0.0:
        q = io[IO_Q_PER_V] * wave_value(load_wave, s[S_T]) if io[IO_HAS_WAVE] > 0.5 else 0.0
        plant_advance_drawing(p, s, rng, io[IO_U], q, dt)
        io[IO_T_LAST] = now_s
    status = STATUS_OK
    if io[IO_HAS_LOAD] < 0.5:
        status |= STATUS_NO_LOAD
    if s[S_SEN + 4] != 0.0:
        status |= STATUS_SATURATED
    return s[S_SEN + 2], s[S_SEN + 3], status


@kernel(nogil=True, internal=True)
def sim_write(io: FloatArray, volts: float) -> None:
    """``SimDriver.write``: the command clamped to the amplifier's range (nan: 0 clamped), held."""
    lo, hi = io[IO_U_MIN], io[IO_U_MAX]
    if volts != volts:
        v = 0.0
        v = lo if v < lo else v
        io[IO_U] = hi if v > hi else v
        return
    v = lo if volts < lo else volts
    io[IO_U] = hi if v > hi else v


class SimIO:
    """What the compiled tick needs of a :class:`~sim_backends.driver.SimDriver`'s plant (see the module
    docstring); ``finish`` hands the state back to the Python driver."""

    def __init__(self, driver: Any, plant: Plant, scratch: bool = False) -> None:
        self.driver = driver
        self.plant = plant
        self.scratch = scratch
        if plant._mode != plant._default_mode and not scratch:
            plant._set_mode(plant._default_mode)
        self.p = plant._p.copy() if scratch else plant._p
        self.s = plant._s.copy() if scratch else plant._s
        self.rng = copy.deepcopy(plant._noise.rng) if scratch else plant._noise.rng
        wave = pack(plant._load_wave)
        if wave is None:
            raise ValueError("the load actuator's signal has no compiled form")
        self.load_wave = wave
        lim = driver.limits
        self.io = np.zeros(N_IO)
        self.io[IO_U], self.io[IO_T_LAST] = driver._u_v, driver._t_last
        self.io[IO_U_MIN], self.io[IO_U_MAX] = lim.u_min_v, lim.u_max_v
        self.io[IO_Q_PER_V] = plant._q_per_v
        self.io[IO_HAS_LOAD] = 1.0 if plant.has_load_sensor else 0.0
        self.io[IO_HAS_WAVE] = 1.0 if plant._load_wave is not None else 0.0

    def args(self) -> tuple[Any, ...]:
        """``io, p, s, load_wave, rng`` of ``run_ticks`` (and of :func:`sim_read`)."""
        return self.io, self.p, self.s, self.load_wave, self.rng

    def finish(self, now_s: float, x_um: float, f_n: float, status: int) -> None:
        """Back to the Python driver: its command, the time of its last read and its sample."""
        if self.scratch:
            return
        d = self.driver
        d._u_v = float(self.io[IO_U])
        d._t_last = float(self.io[IO_T_LAST])
        m = d.measurement
        m.t_s, m.x_um, m.f_n, m.status = now_s, x_um, f_n, status
