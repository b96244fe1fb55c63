"""Linux comedi as the DAQ driver and any back-end answering its calls see it: comedi's constants, a
range, the code ↔ physical-unit conversion, and :class:`ComediBackend`, the set of libcomedi calls the
driver makes.

:class:`ComediBackend` has one method per C function, with the ``comedi_t *`` handle held by the object:
``drivers.comedi.Libcomedi`` makes the real calls through ctypes, and the card emulator of
``sim_backends.virtual.daq`` answers the same calls for ``backend = "emulated"``. Return conventions
follow the C library: ``-1`` on failure with the reason in :meth:`~ComediBackend.errno` /
:meth:`~ComediBackend.strerror`; :meth:`~ComediBackend.data_read` returns the sample code (``lsampl_t``)
instead of writing through a pointer.

:func:`to_phys` and :func:`from_phys` are ``comedi_to_phys`` and ``comedi_from_phys`` (comedilib
``lib/range.c``), operation for operation so they agree to the last bit: codes ``0`` and ``maxdata`` are
the ends of the range and mean "possibly clipped"; with the NaN out-of-range behaviour (libcomedi's
default) ``to_phys`` returns nan for them. ``from_phys`` rounds half up and clips to ``[0, maxdata]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

# comedi.h: subdevice types
COMEDI_SUBD_AI = 1
COMEDI_SUBD_AO = 2
COMEDI_SUBD_DI = 3
COMEDI_SUBD_DO = 4
# comedi.h: analog references
AREF_GROUND = 0
AREF_COMMON = 1
AREF_DIFF = 2
AREF_OTHER = 3
AREFS = {"ground": AREF_GROUND, "common": AREF_COMMON, "diff": AREF_DIFF, "other": AREF_OTHER}
# comedi.h: range units
UNIT_VOLT = 0
UNIT_MA = 1
UNIT_NONE = 2
# comedilib.h: enum comedi_oor_behavior
COMEDI_OOR_NUMBER = 0
COMEDI_OOR_NAN = 1


@dataclass(frozen=True, slots=True)
class ComediRange:
    """One ``comedi_range``: ``[min, max]`` in ``unit`` (``UNIT_VOLT``: V)."""

    min: float
    max: float
    unit: int = UNIT_VOLT


def to_phys(code: int, rng: ComediRange, maxdata: int, oor_nan: bool = False) -> float:
    """Physical value of sample ``code`` on range ``rng`` (``comedi_to_phys``).

    ``oor_nan``: libcomedi's ``COMEDI_OOR_NAN`` behaviour, nan for the end codes ``0`` and ``maxdata``.
    """
    return code_to_phys(code, rng.min, rng.max, maxdata, oor_nan)


def from_phys(value: float, rng: ComediRange, maxdata: int) -> int:
    """Sample code for physical ``value`` on range ``rng`` (``comedi_from_phys``): nearest code, clipped
    to ``[0, maxdata]``; nan gives code 0 as in C (every comparison with nan is false)."""
    return phys_to_code(value, rng.min, rng.max, maxdata)


def code_to_phys(code: int, rmin: float, rmax: float, maxdata: int, oor_nan: bool) -> float:
    """:func:`to_phys` on the range ``[rmin, rmax]``, in scalars only, so that the compiled tick's read
    (``rtloop.runtime.daq_io``) compiles this very function."""
    if maxdata == 0:
        return math.nan
    if oor_nan and (code == 0 or code == maxdata):
        return math.nan
    # the same operations in the same order as lib/range.c, so the result is bit-identical
    x = float(code)
    x /= float(maxdata)
    x *= rmax - rmin
    x += rmin
    return x


def phys_to_code(value: float, rmin: float, rmax: float, maxdata: int) -> int:
    """:func:`from_phys` on the range ``[rmin, rmax]``, in scalars only (see :func:`code_to_phys`)."""
    if maxdata == 0:
        return 0
    s = (value - rmin) / (rmax - rmin) * float(maxdata)
    if s < 0.0:
        return 0
    if s > float(maxdata):
        return maxdata
    if s != s:  # nan: C converts floor(nan) to an unspecified integer; 0 is the safe end
        return 0
    return math.floor(s + 0.5)


class ComediBackend(Protocol):
    """The libcomedi calls the DAQ driver makes (one comedi device per object)."""

    def open(self, filename: str) -> bool:
        """``comedi_open``; False when it returns NULL (reason in ``errno``)."""
        ...

    def close(self) -> int:
        """``comedi_close``."""
        ...

    def get_board_name(self) -> str:
        """``comedi_get_board_name``."""
        ...

    def get_driver_name(self) -> str:
        """``comedi_get_driver_name``."""
        ...

    def find_subdevice_by_type(self, subdevice_type: int, start_subdevice: int) -> int:
        """``comedi_find_subdevice_by_type``: index of the first subdevice of that type, or -1."""
        ...

    def get_n_channels(self, subdevice: int) -> int:
        """``comedi_get_n_channels``."""
        ...

    def get_maxdata(self, subdevice: int, channel: int) -> int:
        """``comedi_get_maxdata``: the largest code; 0 on failure."""
        ...

    def get_n_ranges(self, subdevice: int, channel: int) -> int:
        """``comedi_get_n_ranges``."""
        ...

    def get_range(self, subdevice: int, channel: int, range_index: int) -> ComediRange | None:
        """``comedi_get_range`` (copied out of the library); None when it returns NULL."""
        ...

    def find_range(self, subdevice: int, channel: int, unit: int, min_v: float, max_v: float) -> int:
        """``comedi_find_range``: the narrowest range containing ``[min_v, max_v]``, or -1."""
        ...

    def data_read(self, subdevice: int, channel: int, range_index: int, aref: int) -> int:
        """``comedi_data_read``: the sample code, or -1."""
        ...

    def data_write(self, subdevice: int, channel: int, range_index: int, aref: int, code: int) -> int:
        """``comedi_data_write``: 1 on success, -1 on failure."""
        ...

    def errno(self) -> int:
        """``comedi_errno``: the error of the last failed call."""
        ...

    def strerror(self, errnum: int) -> str:
        """``comedi_strerror``."""
        ...
