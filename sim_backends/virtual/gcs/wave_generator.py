"""The wave generator's commands of the virtual GCS controller: ``WAV`` (``PNT`` points, ``SIN_P`` one
sine period, ``LIN`` a ramp), ``WAV?``, ``WCL``, ``WSL``, ``WGC``, ``WTR``, ``WGO`` and their queries,
``TWG?``. What the generator outputs at each servo cycle is in ``servo.py``
(:meth:`ControllerState._wave_value`)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from drivers.protocols.gcs import (
    E_NO_MEMORY_FOR_WAVE,
    E_NO_WAVE_TABLE_SELECTED,
    E_NOT_ALLOWED_WHILE_WAVE_RUNS,
    E_PARAM_OUT_OF_RANGE,
    E_PARAM_SYNTAX,
    E_WAVE_GENERATOR_INDEX,
    E_WAVE_LENGTH_EXCEEDS_LIMIT,
    E_WAVE_PARAMETER_NUMBER,
    E_WAVE_PARAMETER_OUT_OF_RANGE,
    E_WAVE_TABLE_NOT_DEFINED,
    E_WAVE_TYPE_NOT_SUPPORTED,
    E_WGO_BIT_NOT_SUPPORTED,
    INTERP_LINEAR,
    INTERP_NONE,
    TRIG_DEFAULT,
    WGO_START_IMMEDIATELY,
    multiline,
    parse_number,
)
from sim_backends.virtual.gcs.servo import ControllerState, _int


class WaveGeneratorCommands(ControllerState):
    """The wave generator's command handlers (the controller's command table names them)."""

    def _wav(self, args: list[str]) -> bytes:
        if len(args) < 3:
            self._set_error(E_PARAM_SYNTAX)
            return b""
        table_id, append, kind = _int(args[0]), args[1].upper(), args[2].upper()
        if table_id not in self.wave_tables:
            self._set_error(E_WAVE_TABLE_NOT_DEFINED)
            return b""
        if append not in ("X", "&", "+"):
            self._set_error(E_PARAM_SYNTAX)
            return b""
        if self.generator.running and self.generator.table == table_id:
            self._set_error(E_NOT_ALLOWED_WHILE_WAVE_RUNS)
            return b""
        values = [parse_number(a.encode("ascii")) for a in args[3:]]
        if any(v is None for v in values):
            self._set_error(E_PARAM_SYNTAX)
            return b""
        nums = [float(v) for v in values if v is not None]
        old = self.wave_tables[table_id]
        if kind == "PNT":
            seg = self._wav_pnt(nums, append, len(old))
        elif kind == "SIN_P":
            seg = self._wav_sin_p(nums)
        elif kind == "LIN":
            seg = self._wav_lin(nums)
        else:
            self._set_error(E_WAVE_TYPE_NOT_SUPPORTED)
            return b""
        if seg is None:
            return b""
        if append == "X":
            new = seg
        elif append == "&":
            new = old + seg
        else:  # "+": added point by point to the table's content
            if len(seg) > len(old):
                self._set_error(E_WAVE_PARAMETER_OUT_OF_RANGE)
                return b""
            new = [a + b for a, b in zip(old, seg, strict=False)] + old[len(seg) :]
        if len(new) > self.servo.max_wave_points:
            self._set_error(E_NO_MEMORY_FOR_WAVE)
            return b""
        self.wave_tables[table_id] = new
        return b""

    def _wav_pnt(self, nums: list[float], append: str, length: int) -> list[float] | None:
        """``PNT <StartPoint> <NumberOfPoints> {<Value>}``: StartPoint counts from 1 in the whole table
        (1 for ``X``, the next free point for ``&``)."""
        if len(nums) < 2 or nums[0] != int(nums[0]) or nums[1] != int(nums[1]):
            self._set_error(E_WAVE_PARAMETER_NUMBER)
            return None
        start, n = int(nums[0]), int(nums[1])
        if n < 1 or len(nums) - 2 != n:
            self._set_error(E_WAVE_PARAMETER_NUMBER)
            return None
        want = {"X": 1, "&": length + 1, "+": 1}[append]
        if start != want:
            self._set_error(E_WAVE_PARAMETER_OUT_OF_RANGE)
            return None
        if n > self.servo.max_wave_points:
            self._set_error(E_WAVE_LENGTH_EXCEEDS_LIMIT)
            return None
        return nums[2:]

    def _segment_args(self, nums: list[float]) -> tuple[int, float, float, int, int, int] | None:
        """``<SegLength> <Amp> <Offset> <WaveLength> <StartPoint> <Extra>`` of SIN_P and LIN."""
        if len(nums) != 6:
            self._set_error(E_WAVE_PARAMETER_NUMBER)
            return None
        seg, amp, off, length, start, extra = nums
        ints = (seg, length, start, extra)
        if any(v != int(v) or v < 0 for v in ints):
            self._set_error(E_WAVE_PARAMETER_OUT_OF_RANGE)
            return None
        s, n, st, ex = (int(v) for v in ints)
        if not (1 <= s <= self.servo.max_wave_points and 1 <= n <= s and st < s):
            self._set_error(E_WAVE_PARAMETER_OUT_OF_RANGE)
            return None
        return s, amp, off, n, st, ex

    def _wav_sin_p(self, nums: list[float]) -> list[float] | None:
        """``SIN_P``: one period of an inverted cosine from ``Offset`` up to ``Offset + Amp`` at the curve
        centre point and back, over ``WaveLength`` points from ``StartPoint`` (wrapping in the segment);
        ``Offset`` elsewhere."""
        a = self._segment_args(nums)
        if a is None:
            return None
        seg, amp, off, n, start, centre = a
        if not 1 <= centre < n:
            self._set_error(E_WAVE_PARAMETER_OUT_OF_RANGE)
            return None
        j = (np.arange(seg) - start) % seg
        up = off + amp * 0.5 * (1.0 - np.cos(np.pi * j / centre))
        down = off + amp * 0.5 * (1.0 + np.cos(np.pi * (j - centre) / (n - centre)))
        out = np.where(j <= centre, up, down)
        out = np.where(j < n, out, off)
        return [float(v) for v in out]

    def _wav_lin(self, nums: list[float]) -> list[float] | None:
        """``LIN``: a ramp from ``Offset`` to ``Offset + Amp`` over ``WaveLength`` points from
        ``StartPoint``, its speed rising and falling linearly over ``SpeedUpDown`` points at each end
        (a trapezoidal velocity); ``Offset`` before, ``Offset + Amp`` after."""
        a = self._segment_args(nums)
        if a is None:
            return None
        seg, amp, off, n, start, ramp = a
        if 2 * ramp > n:
            self._set_error(E_WAVE_PARAMETER_OUT_OF_RANGE)
            return None
        i = np.arange(n, dtype=float)
        speed = np.ones(n)
        if ramp:
            speed = np.minimum(np.minimum((i + 0.5) / ramp, (n - i - 0.5) / ramp), 1.0)
        path = np.concatenate(([0.0], np.cumsum(speed)))[:n]
        path = path / path[-1] if n > 1 and path[-1] > 0 else np.zeros(n)
        out = np.full(seg, off + amp)
        out[:start] = off
        out[start : start + n] = off + amp * path[: seg - start]
        return [float(v) for v in out]

    def _wav_q(self, args: list[str]) -> bytes:
        if not args:
            ids = [[t, 1] for t in self.wave_tables]
        else:
            if len(args) % 2:
                self._set_error(E_PARAM_SYNTAX)
                return b""
            ids = []
            for i in range(0, len(args), 2):
                t, p = _int(args[i]), _int(args[i + 1])
                if t not in self.wave_tables or p != 1:
                    self._set_error(E_WAVE_TABLE_NOT_DEFINED if p == 1 else E_PARAM_OUT_OF_RANGE)
                    return b""
                ids.append([t, p])
        return multiline([f"{t} {p}={len(self.wave_tables[t])}" for t, p in ids])

    def _wcl(self, args: list[str]) -> bytes:
        ids = self._ids(args, range(1, self.servo.wave_tables + 1), E_WAVE_TABLE_NOT_DEFINED)
        if not args or ids is None:
            if not args:
                self._set_error(E_PARAM_SYNTAX)
            return b""
        if self.generator.running and self.generator.table in ids:
            self._set_error(E_NOT_ALLOWED_WHILE_WAVE_RUNS)
            return b""
        for t in ids:
            self.wave_tables[t] = []
        return b""

    def _wsl(self, args: list[str]) -> bytes:
        groups = self._int_pairs(args, 2, range(1, 2))
        if groups is None:
            return b""
        if self.generator.running:
            self._set_error(E_NOT_ALLOWED_WHILE_WAVE_RUNS)
            return b""
        for _, table in groups:
            if table != 0 and table not in self.wave_tables:
                self._set_error(E_WAVE_TABLE_NOT_DEFINED)
                return b""
        self.generator.table = groups[-1][1]
        return b""

    def _wgc(self, args: list[str]) -> bytes:
        groups = self._int_pairs(args, 2, range(1, 2))
        if groups is not None:
            self.generator.cycles = groups[-1][1]
        return b""

    def _wtr(self, args: list[str]) -> bytes:
        groups = self._int_pairs(args, 3, range(0, 2))  # generator 0: all generators
        if groups is None:
            return b""
        for _, rate, interp in groups:
            if rate < 1 or interp not in (INTERP_NONE, INTERP_LINEAR):
                self._set_error(E_PARAM_OUT_OF_RANGE)
                return b""
        if self.generator.running:
            self._set_error(E_NOT_ALLOWED_WHILE_WAVE_RUNS)
            return b""
        self.generator.rate, self.generator.interpolation = groups[-1][1], groups[-1][2]
        return b""

    def _wgo(self, args: list[str]) -> bytes:
        groups = self._int_pairs(args, 2, range(1, 2))
        if groups is None:
            return b""
        mode = groups[-1][1]
        g = self.generator
        if mode == 0:
            if g.running:
                g.running = False
                self.sva_v = self.u_out_v  # the output stays where the generator left it
            g.mode = 0
            return b""
        if mode != WGO_START_IMMEDIATELY:
            self._set_error(E_WGO_BIT_NOT_SUPPORTED)
            return b""
        if g.table == 0:
            self._set_error(E_NO_WAVE_TABLE_SELECTED)
            return b""
        if not self.wave_tables[g.table]:
            self._set_error(E_WAVE_TABLE_NOT_DEFINED)
            return b""
        g.mode, g.running, g.start_tick, g.cycles_done = mode, True, self.tick, 0
        if self._wgo_t is None:
            self._wgo_t = self.now()
        self._trigger_recording(TRIG_DEFAULT)
        return b""

    def _gen_query(self, args: list[str], value: Callable[[], str]) -> bytes:
        ids = self._ids(args, range(1, 2), E_WAVE_GENERATOR_INDEX)
        return b"" if ids is None else multiline([f"{i}={value()}" for i in ids])

    def _wsl_q(self, args: list[str]) -> bytes:
        return self._gen_query(args, lambda: str(self.generator.table))

    def _wgc_q(self, args: list[str]) -> bytes:
        return self._gen_query(args, lambda: str(self.generator.cycles))

    def _wtr_q(self, args: list[str]) -> bytes:
        g = self.generator
        return self._gen_query(args, lambda: f"{g.rate} {g.interpolation}")

    def _wgo_q(self, args: list[str]) -> bytes:
        return self._gen_query(args, lambda: str(self.generator.mode if self.generator.running else 0))

    def _wgn_q(self, args: list[str]) -> bytes:
        return self._gen_query(args, lambda: str(self.generator.cycles_done))

    def _twg_q(self, args: list[str]) -> bytes:
        return b"1\n"
