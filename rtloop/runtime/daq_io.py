"""The DAQ card's read and write as numba kernels, for the compiled tick (``compiled_tick``).

:meth:`drivers.pci1716.Pci1716Driver.compiled_io` hands the tick a :class:`~drivers.pci1716_io.DaqIO`: the
open ``comedi_t *``, the C addresses of libcomedi's ``comedi_data_read`` and ``comedi_data_write`` (from
ctypes, :meth:`drivers.comedi.Libcomedi.compiled_calls`), and the resolved channels, ranges and scalings.
:func:`daq_read` and :func:`daq_write` do what ``Pci1716Driver.read`` and ``Pci1716Driver.write`` do, to the
bit: the same libcomedi calls with the same arguments, and the driver's own conversion functions
(``drivers.protocols.comedi.code_to_phys``, ``phys_to_code``, ``drivers.pci1716_io.ao_code``), which numba
compiles here as they are (``register_jitable``: the drivers stay free of numba and of rtloop). The calls
go through the addresses, not ctypes, so a tick needs neither the GIL nor a Python object.

A call that fails (``-1``) is not raised here: the kernel records which (``CI_FAILED``) and the tick returns
to Python, where the loop trips the supervisor with the driver's own error, as the Python loop does.
"""

from __future__ import annotations

import math
from typing import Any

from llvmlite import ir
from numba import types
from numba.extending import intrinsic, register_jitable

from drivers.base import STATUS_NO_LOAD, STATUS_OK, STATUS_SATURATED
from drivers.pci1716_io import (
    CF_AF,
    CF_AO,
    CF_AX,
    CF_F_OFF,
    CF_F_SCALE,
    CF_GAIN,
    CF_U_HI,
    CF_U_LO,
    CF_U_WRITTEN,
    CF_X_OFF,
    CF_X_SCALE,
    CI_AF,
    CI_AO,
    CI_AREF,
    CI_AX,
    CI_DEV,
    CI_DRY,
    CI_FAILED,
    CI_HAS_F,
    CI_READ_FN,
    CI_WRITE_FN,
    FAILED_READ_F,
    FAILED_READ_X,
    FAILED_WRITE,
    ao_code,
)
from drivers.protocols.comedi import code_to_phys, phys_to_code
from rtloop.jitcache import kernel

# the driver's own conversions, callable from the kernels below (numba compiles them into their callers)
for _f in (code_to_phys, phys_to_code, ao_code):
    register_jitable(_f)

_I32 = ir.IntType(32)
_VOIDP = ir.IntType(8).as_pointer()


def _data_read_call(
    typingctx: Any, fn: Any, dev: Any, subd: Any, chan: Any, rng: Any, aref: Any, out: Any
) -> Any:
    """``comedi_data_read(dev, subd, chan, rng, aref, &out[0])`` at address ``fn`` (int64s; ``out`` a
    uint32 array): its int result."""
    i8 = types.int64
    sig = types.int32(i8, i8, i8, i8, i8, i8, out)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        fnty = ir.FunctionType(_I32, [_VOIDP, _I32, _I32, _I32, _I32, _I32.as_pointer()])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        data = context.make_array(signature.args[6])(context, builder, args[6]).data
        ints = [builder.trunc(a, _I32) for a in args[2:6]]
        return builder.call(
            f, [builder.inttoptr(args[1], _VOIDP), *ints, builder.bitcast(data, _I32.as_pointer())]
        )

    return sig, codegen


_data_read: Any = intrinsic(_data_read_call)


def _data_write_call(
    typingctx: Any, fn: Any, dev: Any, subd: Any, chan: Any, rng: Any, aref: Any, code: Any
) -> Any:
    """``comedi_data_write(dev, subd, chan, rng, aref, code)`` at address ``fn`` (int64s): its int result."""
    i8 = types.int64
    sig = types.int32(i8, i8, i8, i8, i8, i8, i8)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        fnty = ir.FunctionType(_I32, [_VOIDP, _I32, _I32, _I32, _I32, _I32])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        ints = [builder.trunc(a, _I32) for a in args[2:7]]
        return builder.call(f, [builder.inttoptr(args[1], _VOIDP), *ints])

    return sig, codegen


_data_write: Any = intrinsic(_data_write_call)


@kernel(nogil=True, internal=True)
def _volts(cf: Any, ci: Any, buf: Any, ch: int, rng: int, failed: int) -> tuple[float, int]:
    """One conversion on the channel at ``ci[ch:ch + 4]``, range ``cf[rng:rng + 2]``
    (``Pci1716Driver._sample_v``): (V at the card, ``STATUS_SATURATED`` for an end code), or status -1
    with ``CI_FAILED`` set. Dry: the code in ``buf``, no call."""
    if ci[CI_DRY] == 0:
        rc = _data_read(ci[CI_READ_FN], ci[CI_DEV], ci[ch], ci[ch + 1], ci[ch + 2], ci[CI_AREF], buf)
        if rc < 0:
            ci[CI_FAILED] = failed
            return math.nan, -1
    code = int(buf[0])
    maxdata = ci[ch + 3]
    status = STATUS_SATURATED if code == 0 or code == maxdata else STATUS_OK
    return code_to_phys(code, cf[rng], cf[rng + 1], maxdata, False), status


@kernel(nogil=True, internal=True)
def daq_read(cf: Any, ci: Any, buf: Any) -> tuple[float, float, int]:
    """``Pci1716Driver.read``: (x_um in µm, f_n in N, status bits), or status -1 when a call failed."""
    v, status = _volts(cf, ci, buf, CI_AX, CF_AX, FAILED_READ_X)
    if status < 0:
        return math.nan, math.nan, -1
    x = cf[CF_X_SCALE] * v + cf[CF_X_OFF]
    if ci[CI_HAS_F] == 0:
        return x, math.nan, status | STATUS_NO_LOAD
    v, status_f = _volts(cf, ci, buf, CI_AF, CF_AF, FAILED_READ_F)
    if status_f < 0:
        return math.nan, math.nan, -1
    return x, cf[CF_F_SCALE] * v + cf[CF_F_OFF], status | status_f


@kernel(nogil=True, internal=True)
def daq_write(cf: Any, ci: Any, u: float) -> int:
    """``Pci1716Driver.write`` of stack voltage ``u`` (V): 0, or -1 with ``CI_FAILED`` set."""
    maxdata = ci[CI_AO + 3]
    gain = cf[CF_GAIN]
    code = ao_code(u, cf[CF_U_LO], cf[CF_U_HI], gain, cf[CF_AO], cf[CF_AO + 1], maxdata)
    if ci[CI_DRY] == 0:
        rc = _data_write(ci[CI_WRITE_FN], ci[CI_DEV], ci[CI_AO], ci[CI_AO + 1], ci[CI_AO + 2], 0, code)
        if rc < 0:
            ci[CI_FAILED] = FAILED_WRITE
            return -1
    cf[CF_U_WRITTEN] = code_to_phys(code, cf[CF_AO], cf[CF_AO + 1], maxdata, False) * gain
    return 0
