"""The sensor block: what the converter reads of the displacement x (µm) and of the load F (N).

x channel, in the order a strain-gauge channel has them:

    y = (1 + gain_error)·x + offset          (``sensor_gain_offset``)
    y ← first-order low-pass of y            (``[plant.sensor] bandwidth_hz``; exact zero-order hold)
    y ← y delayed by delay_s                 (``sensor_delay``; a ring of internal steps, exact at
                                              multiples of h, linear between)
    x_read = clip(q·round((y + σ·n)/q))      (white noise σ per internal step, ADC step q, range clip)

Load cell: F_read = q_F·round((F + σ_F·n_F)/q_F), nan when no load cell is mounted.

Noise: standard normals drawn by ``numpy.random.Generator`` in chunks into a preallocated buffer
(:class:`NoiseBuffer`), two per internal step (x and F, drawn whether or not σ is 0, so the same seed gives
the same noise whatever else changes), so a tick never allocates and the stream is the same however it is
chunked: streaming equals batch bit for bit.

Parameters P (``NP`` from ``p0``): 1 + gain error, offset, low-pass on, low-pass factor, delay on, whole
steps of delay, fraction, ring length, σ_x, q_x, x_min, x_max, load cell, σ_F, q_F.
State S (``NS`` + ring length from ``s0``): low-pass state, ring index, x_read, F_read, saturated, ring.
"""

from __future__ import annotations

import math

import numpy as np

from sim_backends.config import PlantConfig, SensorDelayParams, SensorGainOffsetParams, SensorParams
from sim_backends.discrete import (
    Block,
    FloatArray,
    IntArray,
    check_signal,
    kernel,
    split_steps,
)

NP = 16
NS = 5
NOISE_PER_STEP = 2


@kernel(internal=True)
def quantize(v: float, q: float) -> float:
    """``v`` rounded to the nearest multiple of the step ``q`` (no rounding for q = 0)."""
    if q > 0.0:
        return q * math.floor(v / q + 0.5)
    return v


@kernel(internal=True)
def _read_x(p: FloatArray, p0: int, s: FloatArray, s0: int, y: float) -> float:
    v = quantize(y, p[p0 + 9])
    sat = 0.0
    if v > p[p0 + 11]:
        v = p[p0 + 11]
        sat = 1.0
    elif v < p[p0 + 10]:
        v = p[p0 + 10]
        sat = 1.0
    s[s0 + 2] = v
    s[s0 + 4] = sat
    return v


@kernel(internal=True)
def _read_f(p: FloatArray, p0: int, s: FloatArray, s0: int, f: float) -> None:
    s[s0 + 3] = quantize(f, p[p0 + 14]) if p[p0 + 12] != 0.0 else math.nan


@kernel
def sensor_reset(p: FloatArray, p0: int, s: FloatArray, s0: int, x_um: float, f_n: float) -> float:
    """At rest reading ``x_um`` and ``f_n`` for ever (no noise on this first reading); returns x_read."""
    y = p[p0] * x_um + p[p0 + 1]
    s[s0] = y
    s[s0 + 1] = 0.0
    for i in range(int(p[p0 + 7])):
        s[s0 + NS + i] = y
    _read_f(p, p0, s, s0, f_n)
    return _read_x(p, p0, s, s0, y)


@kernel
def sensor_substep(
    p: FloatArray, p0: int, s: FloatArray, s0: int, x_um: float, f_n: float, n_x: float, n_f: float
) -> float:
    """One internal step reading ``x_um`` and ``f_n`` with the standard normals ``n_x``, ``n_f``;
    returns x_read (µm); F_read is left in s[s0 + 3]."""
    y = p[p0] * x_um + p[p0 + 1]
    if p[p0 + 2] != 0.0:
        e = p[p0 + 3]
        y = e * s[s0] + (1.0 - e) * y
        s[s0] = y
    if p[p0 + 4] != 0.0:
        n = int(p[p0 + 7])
        i = int(s[s0 + 1]) + 1
        if i >= n:
            i = 0
        s[s0 + 1] = i
        s[s0 + NS + i] = y
        j = i - int(p[p0 + 5])
        if j < 0:
            j += n
        a = p[p0 + 6]
        y = s[s0 + NS + j]
        if a != 0.0:
            j2 = j - 1 if j > 0 else n - 1
            y = (1.0 - a) * y + a * s[s0 + NS + j2]
    _read_f(p, p0, s, s0, f_n + p[p0 + 13] * n_f)
    return _read_x(p, p0, s, s0, y + p[p0 + 8] * n_x)


class NoiseBuffer:
    """Standard normals from a seeded generator, drawn in chunks into ``buf[off : off + n]``.

    The consumer takes them in order from an index it keeps; :meth:`refill` moves the unused tail to the
    front and draws the rest, so the sequence consumed is one contiguous stream of the generator whatever
    the chunking (``Generator.standard_normal(out=...)`` draws the same values in pieces as in one go).
    """

    def __init__(self, seed: int, n: int = 1 << 15) -> None:
        self.seed = int(seed)
        self.n = int(n)
        self.rng = np.random.default_rng(self.seed)

    def reset(self, buf: FloatArray, off: int) -> None:
        """Restart the stream from the seed and fill the buffer."""
        self.rng = np.random.default_rng(self.seed)
        self.rng.standard_normal(out=buf[off : off + self.n])

    def refill(self, buf: FloatArray, off: int, used: int) -> None:
        """The first ``used`` values are consumed: keep the rest at the front, draw new ones behind."""
        rest = self.n - used
        buf[off : off + rest] = buf[off + used : off + self.n]
        self.rng.standard_normal(out=buf[off + rest : off + self.n])


@kernel
def _sensor_run(
    p: FloatArray,
    s: FloatArray,
    noise: FloatArray,
    k: int,
    x: FloatArray,
    f: FloatArray,
    counts: IntArray,
    j0: int,
    done: int,
    x_out: FloatArray,
    f_out: FloatArray,
) -> tuple[int, int, int]:
    """Batch from sample ``j0`` (``done`` internal steps of its interval already run); stops when the noise
    runs out. Returns (sample reached, steps of its interval done, noise index)."""
    n = noise.shape[0]
    for j in range(j0, x.shape[0]):
        if j > 0:
            while done < counts[j - 1]:
                if k + NOISE_PER_STEP > n:
                    return j, done, k
                sensor_substep(p, 0, s, 0, x[j - 1], f[j - 1], noise[k], noise[k + 1])
                k += NOISE_PER_STEP
                done += 1
        done = 0
        x_out[j] = s[2]
        f_out[j] = s[3]
    return x.shape[0], 0, k


class Sensor(Block):
    """The sensor block on its own (streaming ``step``, batch ``simulate``, its own noise) and its packing
    into the fused plant kernel."""

    NP = NP
    NS = NS

    def __init__(
        self,
        base: SensorParams,
        delay: SensorDelayParams,
        gain_offset: SensorGainOffsetParams,
        has_load_cell: bool,
        internal_step_s: float,
        seed: int = 0,
        *,
        at_rest: bool = True,
    ) -> None:
        self.base, self.delay, self.gain_offset = base, delay, gain_offset
        self.has_load_cell = bool(has_load_cell)
        self.ring_len = split_steps(delay.delay_s, internal_step_s)[0] + 2 if delay.enabled else 1
        self._start(internal_step_s, NS + self.ring_len)
        self._noise = NoiseBuffer(seed)
        self._buf = np.zeros(self._noise.n)
        self._k = 0
        if at_rest:
            self.reset()

    @classmethod
    def from_config(cls, config: PlantConfig, seed: int | None = None, *, at_rest: bool = True) -> Sensor:
        """The sensors of a ``[plant]`` section (a load cell with the load actuator; ``at_rest``: see
        :class:`~sim_backends.discrete.Block`)."""
        return cls(
            config.sensor,
            config.sensor_delay,
            config.sensor_gain_offset,
            config.has_load_sensor,
            config.internal_step_s,
            config.seed if seed is None else seed,
            at_rest=at_rest,
        )

    @property
    def ns(self) -> int:
        """State floats this block takes, ring included."""
        return NS + self.ring_len

    def pack(self, p: FloatArray, p0: int) -> None:
        """Write the parameters into ``p[p0 : p0 + NP]``."""
        p[p0 : p0 + NP] = 0.0
        b = self.base
        p[p0] = 1.0 + (self.gain_offset.gain_error if self.gain_offset.enabled else 0.0)
        p[p0 + 1] = self.gain_offset.offset_um if self.gain_offset.enabled else 0.0
        if b.bandwidth_hz is not None:
            p[p0 + 2] = 1.0
            p[p0 + 3] = math.exp(-2.0 * math.pi * b.bandwidth_hz * self.h_s)
        if self.delay.enabled:
            whole, frac = split_steps(self.delay.delay_s, self.h_s)
            p[p0 + 4] = 1.0
            p[p0 + 5] = whole
            p[p0 + 6] = frac
        p[p0 + 7] = self.ring_len
        p[p0 + 8] = b.noise_um
        p[p0 + 9] = b.resolution_um
        p[p0 + 10] = b.x_min_um
        p[p0 + 11] = b.x_max_um
        p[p0 + 12] = 1.0 if self.has_load_cell else 0.0
        p[p0 + 13] = b.load_noise_n
        p[p0 + 14] = b.load_resolution_n

    def reset(self, x_um: float = 0.0, f_n: float = 0.0) -> None:
        """At rest reading ``x_um`` and ``f_n``; time 0; the noise stream restarts from the seed."""
        sensor_reset(self._p, 0, self._s, 0, float(x_um), float(f_n))
        self._noise.reset(self._buf, 0)
        self._k = 0
        self._clock.reset()

    @property
    def x_um(self) -> float:
        """The latest displacement reading (µm)."""
        return float(self._s[2])

    @property
    def f_n(self) -> float:
        """The latest load reading (N; nan without a load cell)."""
        return float(self._s[3])

    @property
    def saturated(self) -> bool:
        """The latest displacement reading is at the end of the converter's range."""
        return bool(self._s[4] != 0.0)

    def step(self, x_um: float, dt_s: float, f_n: float = 0.0) -> float:
        """Advance ``dt_s`` reading ``x_um`` and ``f_n`` held; x_read at the end (µm)."""
        for _ in range(self._clock.advance(dt_s)):
            if self._k + NOISE_PER_STEP > self._noise.n:
                self._noise.refill(self._buf, 0, self._k)
                self._k = 0
            k = self._k
            sensor_substep(self._p, 0, self._s, 0, float(x_um), float(f_n), self._buf[k], self._buf[k + 1])
            self._k = k + NOISE_PER_STEP
        return self.x_um

    def simulate(
        self, t_s: FloatArray, x_um: FloatArray, f_n: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """(x_read (µm), F_read (N)) at each t from rest at the first inputs (inputs held from t[k] to
        t[k+1])."""
        t, x = check_signal(t_s, x_um)
        f = np.zeros_like(t) if f_n is None else check_signal(t, f_n)[1]
        self.reset(float(x[0]), float(f[0]))
        counts = self._counts(t)
        x_out = np.empty_like(t)
        f_out = np.empty_like(t)
        j, done = 0, 0
        while True:
            j, done, self._k = _sensor_run(
                self._p, self._s, self._buf, self._k, x, f, counts, j, done, x_out, f_out
            )
            if j >= t.shape[0]:
                return x_out, f_out
            self._noise.refill(self._buf, 0, self._k)
            self._k = 0
