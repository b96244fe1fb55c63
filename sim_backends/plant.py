"""The simulated plant: amplifier → hysteresis → creep → mechanics → sensor, as one fused numba kernel.

Every block packs its parameters into one flat float64 array P and its state into one flat array S at
fixed offsets; a tick is one call of :func:`plant_advance`, which runs as many internal steps of
``internal_step_s`` as the requested time reaches (the remainder is kept: time is exact on average), each
through the blocks' own njit step functions, with flags in P for what is enabled. Nothing is allocated per
tick: the sensor noise comes from a chunk of standard normals kept at the end of S and refilled between
calls (:class:`sim_backends.sensor.NoiseBuffer`), so streaming equals batch bit for bit for one seed.

Sample convention (the sampled-data loop of a real rig): the reading at t[k] is taken before the command
u[k] acts; u[k] is held from t[k] to t[k+1]. ``simulate`` and a ``step`` loop agree exactly.

The load actuator's command is its waveform at the plant's time at the start of each step, held over it;
``step(..., load_n=F)`` and ``simulate(..., load_n=F)`` replay a load instead (the diagnosis replays a
recorded one).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from sim_backends import amplifier as amp
from sim_backends import creep as crp
from sim_backends import hysteresis as hys
from sim_backends import mechanics as mec
from sim_backends import sensor as sen
from sim_backends.config import PlantConfig
from sim_backends.discrete import FloatArray, check_signal, kernel, steps_reached

# ------------------------------------------------------------------------------------------ layout of P
P_H = 0  # internal step h (s)
P_INV_H = 1  # 1/h
P_NOISE_OFF = 2  # where the noise chunk starts in S
P_NOISE_LEN = 3  # its length
P_CP_OFF, P_CP_LEN = 4, 5  # a CRPI model's packed parameters in P (empty for Bouc–Wen)
P_CS_OFF, P_CS_LEN = 6, 7  # and its packed state in S, followed by as long a scratch copy
P_AMP = 8
P_HYS = P_AMP + amp.NP
P_CRP = P_HYS + hys.NP
P_MEC = P_CRP + crp.NP
P_SEN = P_MEC + mec.NP
P_END = P_SEN + sen.NP
# ------------------------------------------------------------------------------------------ layout of S
S_T = 0  # time requested since reset (s)
S_DONE = 1  # internal steps run
S_NOISE_IDX = 2  # next unused normal in the chunk
S_PENDING = 3  # batch: the current sample's dt is accounted, its steps not all run
S_AMP = 8
S_HYS = S_AMP + amp.NS
S_CRP = S_HYS + hys.NS
S_MEC = S_CRP + crp.NS
S_SEN = S_MEC + mec.NS

# output columns of the batch kernel
O_X, O_F, O_U, O_Z, O_XTRUE = range(5)

MODE_NONE, MODE_ACTUATOR, MODE_REPLAY = 0, 1, 2


@kernel(internal=True)
def _crpi_arrays(p: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Views of the CRPI model's packed parameters and state (empty for Bouc–Wen); no allocation."""
    a, n = int(p[P_CP_OFF]), int(p[P_CP_LEN])
    b, m = int(p[P_CS_OFF]), int(p[P_CS_LEN])
    return p[a : a + n], s[b : b + m]


@kernel(internal=True)
def _run_substeps(p: FloatArray, s: FloatArray, u_v: float, q_n: float) -> bool:
    """Run the internal steps the requested time has reached; False when the noise chunk runs out first
    (the state is consistent: call again after a refill)."""
    target = steps_reached(s[S_T], p[P_INV_H])
    done = int(s[S_DONE])
    k = int(s[S_NOISE_IDX])
    noff = int(p[P_NOISE_OFF])
    nlen = int(p[P_NOISE_LEN])
    cp, cs = _crpi_arrays(p, s)
    ok = True
    while done < target:
        if k + sen.NOISE_PER_STEP > nlen:
            ok = False
            break
        us = amp.amp_substep(p, P_AMP, s, S_AMP, u_v)
        z = hys.hyst_substep(p, P_HYS, s, S_HYS, cp, cs, us, s[S_MEC + 2])
        zc = crp.creep_substep(p, P_CRP, s, S_CRP, z)
        x = mec.mech_substep(p, P_MEC, s, S_MEC, zc, q_n)
        sen.sensor_substep(p, P_SEN, s, S_SEN, x, s[S_MEC + 2], s[noff + k], s[noff + k + 1])
        k += sen.NOISE_PER_STEP
        done += 1
    s[S_DONE] = done
    s[S_NOISE_IDX] = k
    return ok


@kernel
def plant_advance(p: FloatArray, s: FloatArray, u_v: float, q_n: float, dt_s: float) -> bool:
    """The streaming tick: account ``dt_s`` and run the internal steps with the stack command ``u_v`` (V)
    and the x-independent load ``q_n`` (N) held. False: the noise ran out, refill and call again with
    dt 0."""
    s[S_T] += dt_s
    return _run_substeps(p, s, u_v, q_n)


@kernel
def plant_run(
    p: FloatArray,
    s: FloatArray,
    u_v: FloatArray,
    q_n: FloatArray,
    dt_s: FloatArray,
    j0: int,
    out: FloatArray,
) -> int:
    """The batch form from sample ``j0``: the same steps as a loop of :func:`plant_advance`; returns the
    sample reached (< len when the noise ran out: refill and call again from there)."""
    for j in range(j0, u_v.shape[0]):
        if j > 0:
            if s[S_PENDING] == 0.0:
                s[S_T] += dt_s[j - 1]
                s[S_PENDING] = 1.0
            if not _run_substeps(p, s, u_v[j - 1], q_n[j - 1]):
                return j
            s[S_PENDING] = 0.0
        out[j, O_X] = s[S_SEN + 2]
        out[j, O_F] = s[S_SEN + 3]
        out[j, O_U] = s[S_AMP + 2]
        out[j, O_Z] = s[S_HYS + 7]
        out[j, O_XTRUE] = s[S_MEC]
    return u_v.shape[0]


@kernel
def plant_reset(p: FloatArray, s: FloatArray, q_n: float) -> None:
    """At rest at 0 V commanded with the x-independent load ``q_n``: every block in equilibrium (a CRPI
    model's state in S must be virgin already)."""
    s[S_T] = 0.0
    s[S_DONE] = 0.0
    s[S_NOISE_IDX] = 0.0
    s[S_PENDING] = 0.0
    # offsets as int(np.int64(...)), not literals: the blocks' own resets call these with int64 offsets,
    # and numba would compile a second version of each for literal ones
    us = amp.amp_reset(p, int(np.int64(P_AMP)), s, int(np.int64(S_AMP)), 0.0)
    cp, cs = _crpi_arrays(p, s)
    b, m = int(p[P_CS_OFF]), int(p[P_CS_LEN])
    scratch = s[b + m : b + 2 * m]
    f = q_n
    for _ in range(2):  # the load depends on x, x on z, z (load coupling) on the load: settle twice
        z = hys.hyst_reset(p, int(np.int64(P_HYS)), s, int(np.int64(S_HYS)), cp, cs, scratch, us, f)
        zc = crp.creep_reset(p, int(np.int64(P_CRP)), s, int(np.int64(S_CRP)), z)
        mec.mech_reset(p, int(np.int64(P_MEC)), s, int(np.int64(S_MEC)), zc, q_n)
        f = s[S_MEC + 2]
    sen.sensor_reset(p, int(np.int64(P_SEN)), s, int(np.int64(S_SEN)), s[S_MEC], f)


class Plant:
    """The simulated plant of a ``[plant]`` section (see the module docstring)."""

    def __init__(self, config: PlantConfig, base_dir: Path | None = None, seed: int | None = None) -> None:
        self.config = config
        self.base_dir = Path.cwd() if base_dir is None else Path(base_dir)
        self.seed = config.seed if seed is None else int(seed)
        h = config.internal_step_s
        # parameters only: plant_reset below brings the fused state to rest
        self.amplifier = amp.Amplifier.from_config(config, at_rest=False)
        self.hysteresis = hys.Hysteresis.from_config(config, self.base_dir, at_rest=False)
        self.creep = crp.Creep.from_config(config, at_rest=False)
        self.mechanics = mec.Mechanics.from_config(config, at_rest=False)
        self.sensor = sen.Sensor.from_config(config, self.seed, at_rest=False)
        la = config.load_actuator
        self._load_wave = la.signal.build() if la.enabled else None
        self._q_per_v = la.k_l_n_per_um * la.gain_um_per_v  # q = k_l · x_l = k_l · gain · u_l (N/V)
        self._default_mode = MODE_ACTUATOR if la.enabled else MODE_NONE

        self._noise = sen.NoiseBuffer(self.seed)
        cp = self.hysteresis.crpi_params
        self._crpi_s0 = self.hysteresis.crpi_state()
        p = np.zeros(P_END + cp.size)
        p[P_H] = h
        p[P_INV_H] = 1.0 / h
        self.amplifier.pack(p, P_AMP)
        self.hysteresis.pack(p, P_HYS)
        self.creep.pack(p, P_CRP)
        self.mechanics.pack(p, P_MEC)
        self.sensor.pack(p, P_SEN)
        p[P_END:] = cp
        p[P_CP_OFF], p[P_CP_LEN] = P_END, cp.size
        cs_off = S_SEN + self.sensor.ns
        noise_off = cs_off + 2 * self._crpi_s0.size
        p[P_CS_OFF], p[P_CS_LEN] = cs_off, self._crpi_s0.size
        p[P_NOISE_OFF] = noise_off
        p[P_NOISE_LEN] = self._noise.n
        self._p = p
        self._s = np.zeros(noise_off + self._noise.n)
        self._cs_off = cs_off
        self._noise_off = noise_off
        self._mode = -1
        self.reset()

    # ---------------------------------------------------------------------------------- state
    def _set_mode(self, mode: int) -> None:
        self._p[P_MEC + 2] = 1.0 if mode == MODE_ACTUATOR else 0.0
        self._p[P_SEN + 12] = 1.0 if mode != MODE_NONE else 0.0
        self._mode = mode

    def _load_q(self, t_s: float) -> float:
        wave = self._load_wave
        return self._q_per_v * wave.value(t_s) if wave is not None else 0.0

    def _refill(self) -> None:
        self._noise.refill(self._s, self._noise_off, int(self._s[S_NOISE_IDX]))
        self._s[S_NOISE_IDX] = 0.0

    def reset(self, load_n: float | None = None) -> None:
        """Back to rest at time 0 (0 V commanded, virgin hysteresis, no creep, no drift); the noise restarts
        from the seed. ``load_n``: rest under that replayed load instead of the load actuator's."""
        if load_n is None:
            self._set_mode(self._default_mode)
            q0 = self._load_q(0.0)
        else:
            self._set_mode(MODE_REPLAY)
            q0 = float(load_n)
        self._noise.reset(self._s, self._noise_off)
        self._s[self._cs_off : self._cs_off + self._crpi_s0.size] = self._crpi_s0
        plant_reset(self._p, self._s, q0)

    def step(self, u_v: float, dt_s: float, load_n: float | None = None) -> None:
        """Advance ``dt_s`` (s) with the command ``u_v`` (V) held (zero-order hold); ``load_n``: the load
        (N) to apply over the step instead of the load actuator's."""
        if not dt_s >= 0.0:
            raise ValueError(f"dt_s must be a number >= 0, got {dt_s!r}")
        if load_n is None:
            if self._mode != self._default_mode:
                self._set_mode(self._default_mode)
            q = self._load_q(self._s[S_T]) if self._load_wave is not None else 0.0
        else:
            if self._mode != MODE_REPLAY:
                self._set_mode(MODE_REPLAY)
            q = load_n
        if not plant_advance(self._p, self._s, u_v, q, dt_s):
            self._refill()
            while not plant_advance(self._p, self._s, u_v, q, 0.0):
                self._refill()

    # ---------------------------------------------------------------------------------- outputs
    @property
    def x_um(self) -> float:
        """The latest displacement reading (µm)."""
        return float(self._s[S_SEN + 2])

    @property
    def f_n(self) -> float:
        """The latest load-cell reading (N); nan without a load sensor."""
        return float(self._s[S_SEN + 3])

    @property
    def u_stack_v(self) -> float:
        """The stack voltage the amplifier delivers now (V)."""
        return float(self._s[S_AMP + 2])

    @property
    def z_um(self) -> float:
        """The free hysteretic strain, the hysteresis block's output (µm)."""
        return float(self._s[S_HYS + 7])

    @property
    def x_true_um(self) -> float:
        """The true displacement, before the sensor (µm)."""
        return float(self._s[S_MEC])

    @property
    def t_s(self) -> float:
        """Time since reset (s)."""
        return float(self._s[S_T])

    @property
    def internal_steps(self) -> int:
        """Internal steps run since reset (all that fit into ``t_s``)."""
        return int(self._s[S_DONE])

    @property
    def saturated(self) -> bool:
        """The displacement reading is at the end of the converter's range."""
        return bool(self._s[S_SEN + 4] != 0.0)

    @property
    def has_load_sensor(self) -> bool:
        """The plant has a load cell (the load actuator is mounted)."""
        return self.config.has_load_sensor

    @property
    def u_range_v(self) -> tuple[float, float]:
        """The amplifier's output range (V)."""
        return self.amplifier.range_v

    # ---------------------------------------------------------------------------------- batch
    def simulate(
        self, t_s: FloatArray, u_v: FloatArray, load_n: FloatArray | None = None
    ) -> dict[str, FloatArray]:
        """The plant over a whole signal from reset: u[k] (V) held from t[k] to t[k+1]; readings at each
        t[k] before u[k] acts. ``load_n`` (N): the external load applied instead of the load actuator's
        (held likewise). Keys ``x_um``, ``f_n``, ``u_stack_v``, ``z_um``, ``x_true_um``."""
        t, u = check_signal(t_s, u_v)
        n = t.shape[0]
        dt = np.diff(t)
        if load_n is not None:
            q = check_signal(t, load_n)[1]
            self.reset(load_n=float(q[0]))
        else:
            wave = self._load_wave
            if wave is None:
                q = np.zeros(n)
            else:
                # the plant's time at the start of each interval, summed as a step loop sums it, and the
                # waveform's own per-instant value: bit-identical to streaming
                times = itertools.accumulate(dt.tolist(), initial=0.0)
                q = self._q_per_v * np.fromiter(map(wave.value, times), dtype=float, count=n)
            self.reset()
        out = np.empty((n, 5))
        j = 0
        while True:
            j = plant_run(self._p, self._s, u, q, dt, j, out)
            if j >= n:
                break
            self._refill()
        return {
            "x_um": out[:, O_X].copy(),
            "f_n": out[:, O_F].copy(),
            "u_stack_v": out[:, O_U].copy(),
            "z_um": out[:, O_Z].copy(),
            "x_true_um": out[:, O_XTRUE].copy(),
        }
