"""The DAQ card (``drivers.pci1716``) as the compiled tick sees it: :func:`ao_code`, the write's conversion
in scalars (the Python driver and the compiled write, ``rtloop.runtime.daq_io``, both run it), the layout of
the card's two arrays and :class:`DaqIO`, which fills them from an open driver. Light on purpose: the
compiled tick imports this module on every run, the driver's settings model only on a card's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers.base import TransportError
from drivers.protocols.comedi import code_to_phys, phys_to_code


def ao_code(
    volts: float, u_lo: float, u_hi: float, gain: float, rmin: float, rmax: float, maxdata: int
) -> int:
    """The AO code for stack voltage ``volts`` (V): clamped into ``[u_lo, u_hi]`` (nan as 0 V, as
    ``HardwareLimits.clamp``), divided by the amplifier's ``gain``, the nearest code of the card range
    ``[rmin, rmax]``. Scalars only: the compiled tick's write compiles this very function."""
    v = min(max(0.0, u_lo), u_hi) if volts != volts else min(max(volts, u_lo), u_hi)
    code = phys_to_code(v / gain, rmin, rmax, maxdata)
    # rounding to the nearest code may step half an LSB past a limit that is not a code boundary
    out_v = code_to_phys(code, rmin, rmax, maxdata, False) * gain
    if out_v > u_hi and code > 0:
        code -= 1
    elif out_v < u_lo and code < maxdata:
        code += 1
    return code


# The card as the compiled tick sees it (``rtloop.runtime.daq_io``, from :meth:`Pci1716Driver.compiled_io`).
# int64 array ``ci``: the comedi handle, the addresses of comedi_data_read and comedi_data_write, "dry"
# (a scratch copy that compiles the kernels and calls nothing), the AI reference, whether there is a load
# cell; per channel (AO, AI x, AI F) subdevice, channel, range index, maxdata; which call failed.
(CI_DEV, CI_READ_FN, CI_WRITE_FN, CI_DRY, CI_AREF, CI_HAS_F) = range(6)
CI_AO, CI_AX, CI_AF = 6, 10, 14  # + 0 subdevice, + 1 channel, + 2 range index, + 3 maxdata
CI_FAILED = 18
N_CI = 19
# float64 array ``cf``: per channel the range [min, max] (V at the card), the amplifier's gain, the stack
# voltage limits, the sensors' scalings and offsets, the stack voltage the last code stands for
CF_AO, CF_AX, CF_AF = 0, 2, 4  # + 0 min, + 1 max
CF_GAIN, CF_U_LO, CF_U_HI, CF_X_SCALE, CF_X_OFF, CF_F_SCALE, CF_F_OFF, CF_U_WRITTEN = range(6, 14)
N_CF = 14
FAILED_READ_X, FAILED_READ_F, FAILED_WRITE = 1, 2, 3


class DaqIO:
    """What the compiled tick needs of an open :class:`Pci1716Driver` on the real library (see the layout
    above); :meth:`args` are the driver's five arguments of ``run_ticks`` (``p`` None: the card's
    branch), :meth:`finish` hands the state back, :meth:`error` says which call failed."""

    def __init__(self, driver: Any, calls: tuple[int, int, int], scratch: bool = False) -> None:
        self.driver = driver
        self.scratch = scratch
        s, lim = driver.s, driver.limits
        ci = np.zeros(N_CI, dtype=np.int64)
        cf = np.zeros(N_CF, dtype=np.float64)
        ci[CI_DEV], ci[CI_READ_FN], ci[CI_WRITE_FN] = calls
        ci[CI_DRY] = 1 if scratch else 0
        ci[CI_AREF] = driver._aref
        for base, fbase, ch in (
            (CI_AO, CF_AO, driver._ao),
            (CI_AX, CF_AX, driver._ax),
            (CI_AF, CF_AF, driver._af),
        ):
            if ch is not None:
                ci[base : base + 4] = (ch.subdevice, ch.channel, ch.range_index, ch.maxdata)
                cf[fbase], cf[fbase + 1] = ch.range.min, ch.range.max
        ci[CI_HAS_F] = 1 if driver._af is not None else 0
        cf[CF_GAIN], cf[CF_U_LO], cf[CF_U_HI] = s.amp_gain_v_per_v, lim.u_min_v, lim.u_max_v
        cf[CF_X_SCALE], cf[CF_X_OFF] = s.x_um_per_v, s.x_offset_um
        cf[CF_F_SCALE], cf[CF_F_OFF] = s.f_n_per_v, s.f_offset_n
        cf[CF_U_WRITTEN] = driver.u_written_v
        self.ci, self.cf = ci, cf
        self.sample = np.zeros(1, dtype=np.uint32)  # comedi_data_read's out-argument

    def args(self) -> tuple[Any, ...]:
        """``io, p, s, load_wave, rng`` of ``run_ticks``: the floats, None, the ints, the sample, None."""
        return self.cf, None, self.ci, self.sample, None

    def finish(self, now_s: float, x_um: float, f_n: float, status: int) -> None:
        """Back to the Python driver: the voltage the last code stands for and the last sample."""
        if self.scratch:
            return
        d = self.driver
        d.u_written_v = float(self.cf[CF_U_WRITTEN])
        m = d.measurement
        m.t_s, m.x_um, m.f_n, m.status = now_s, x_um, f_n, status

    def error(self) -> tuple[str, TransportError]:
        """``("read" | "write", the error the Python driver raises)`` for the call that failed, with
        comedi's errno as the library reports it now."""
        d, ci = self.driver, self.ci
        failed = int(ci[CI_FAILED])
        if failed == FAILED_WRITE:
            call = f"comedi_data_write(subdevice {ci[CI_AO]}, channel {ci[CI_AO + 1]})"
            return "write", d._error(call)
        base = CI_AF if failed == FAILED_READ_F else CI_AX
        return "read", d._error(f"comedi_data_read(subdevice {ci[base]}, channel {ci[base + 1]})")
