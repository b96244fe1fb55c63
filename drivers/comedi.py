"""Linux comedi for the DAQ driver: libcomedi (``libcomedi.so.0``, Debian package ``libcomedi0``) bound with
ctypes, and comedi's code ↔ physical-unit conversion reproduced exactly in Python.

:class:`ComediBackend` is the set of libcomedi calls the DAQ driver makes, one method per C function with
the ``comedi_t *`` handle held by the object: :class:`Libcomedi` makes the real calls, and the card
emulator in ``sim_backends.virtual.daq`` answers the same calls for ``backend = "emulated"``. Everything
else (range lookup, scaling, clamping, error handling) is the driver's and runs unchanged on both.

Return conventions follow the C library: ``-1`` on failure with the reason in :meth:`errno` /
:meth:`strerror`; :meth:`data_read` returns the sample code (``lsampl_t``) instead of writing through a
pointer.

:func:`to_phys` and :func:`from_phys` are ``comedi_to_phys`` and ``comedi_from_phys`` (comedilib
``lib/range.c``), operation for operation so they agree to the last bit: codes ``0`` and ``maxdata`` are
the ends of the range and mean "possibly clipped"; with the NaN out-of-range behaviour (libcomedi's
default) ``to_phys`` returns nan for them. ``from_phys`` rounds half up and clips to ``[0, maxdata]``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
from dataclasses import dataclass
from typing import Protocol

from drivers.base import TransportError

# comedi.h: subdevice types
COMEDI_SUBD_AI = 1
COMEDI_SUBD_AO = 2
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

LIBRARY_NAME = "libcomedi.so.0"


@dataclass(frozen=True, slots=True)
class ComediRange:
    """One ``comedi_range``: ``[min, max]`` in ``unit`` (``UNIT_VOLT``: V)."""

    min: float
    max: float
    unit: int = UNIT_VOLT


class _CRange(ctypes.Structure):
    """``typedef struct { double min; double max; unsigned int unit; } comedi_range;``"""

    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


def to_phys(code: int, rng: ComediRange, maxdata: int, oor_nan: bool = False) -> float:
    """Physical value of sample ``code`` on range ``rng`` (``comedi_to_phys``).

    ``oor_nan``: libcomedi's ``COMEDI_OOR_NAN`` behaviour, nan for the end codes ``0`` and ``maxdata``.
    """
    if maxdata == 0:
        return math.nan
    if oor_nan and (code == 0 or code == maxdata):
        return math.nan
    # the same operations in the same order as lib/range.c, so the result is bit-identical
    x = float(code)
    x /= float(maxdata)
    x *= rng.max - rng.min
    x += rng.min
    return x


def from_phys(value: float, rng: ComediRange, maxdata: int) -> int:
    """Sample code for physical ``value`` on range ``rng`` (``comedi_from_phys``): nearest code, clipped
    to ``[0, maxdata]``; nan gives code 0 as in C (every comparison with nan is false)."""
    if maxdata == 0:
        return 0
    s = (value - rng.min) / (rng.max - rng.min) * float(maxdata)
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


def load_library(name: str = LIBRARY_NAME) -> ctypes.CDLL:
    """libcomedi with the argument and result types of every function used here declared."""
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        found = ctypes.util.find_library("comedi")
        if found is None:
            raise TransportError(
                f"{name} not found: install libcomedi (Debian/Ubuntu: apt-get install libcomedi0)"
            ) from None
        try:
            lib = ctypes.CDLL(found)
        except OSError as exc:
            raise TransportError(f"cannot load {found}: {exc}") from None
    vp, ui, i, d = ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_double
    signatures: dict[str, tuple[list[object], object]] = {
        "comedi_open": ([ctypes.c_char_p], vp),
        "comedi_close": ([vp], i),
        "comedi_get_board_name": ([vp], ctypes.c_char_p),
        "comedi_get_driver_name": ([vp], ctypes.c_char_p),
        "comedi_find_subdevice_by_type": ([vp, i, ui], i),
        "comedi_get_n_channels": ([vp, ui], i),
        "comedi_get_maxdata": ([vp, ui, ui], ui),
        "comedi_get_n_ranges": ([vp, ui, ui], i),
        "comedi_get_range": ([vp, ui, ui, ui], ctypes.POINTER(_CRange)),
        "comedi_find_range": ([vp, ui, ui, ui, d, d], i),
        "comedi_data_read": ([vp, ui, ui, ui, ui, ctypes.POINTER(ui)], i),
        "comedi_data_write": ([vp, ui, ui, ui, ui, ui], i),
        "comedi_errno": ([], i),
        "comedi_strerror": ([i], ctypes.c_char_p),
        "comedi_to_phys": ([ui, ctypes.POINTER(_CRange), ui], d),
        "comedi_from_phys": ([d, ctypes.POINTER(_CRange), ui], ui),
        "comedi_set_global_oor_behavior": ([i], i),
    }
    for fname, (argtypes, restype) in signatures.items():
        try:
            fn = getattr(lib, fname)
        except AttributeError:
            raise TransportError(f"{name} has no {fname}: comedilib too old (need 0.8 or later)") from None
        fn.argtypes = argtypes
        fn.restype = restype
    return lib


class Libcomedi:
    """:class:`ComediBackend` through the real library. Not thread-safe (neither is a comedi handle)."""

    def __init__(self, library: ctypes.CDLL | None = None) -> None:
        self.lib = library if library is not None else load_library()
        self._dev: int | None = None
        # preallocated out-argument of comedi_data_read, so a read allocates no ctypes object
        self._sample = ctypes.c_uint(0)
        self._sample_ref = ctypes.byref(self._sample)

    def open(self, filename: str) -> bool:
        dev = self.lib.comedi_open(filename.encode())
        if not dev:
            return False
        self._dev = dev
        return True

    def close(self) -> int:
        if self._dev is None:
            return 0
        dev, self._dev = self._dev, None
        return int(self.lib.comedi_close(dev))

    def get_board_name(self) -> str:
        name = self.lib.comedi_get_board_name(self._dev)
        return name.decode(errors="replace") if name else ""

    def get_driver_name(self) -> str:
        name = self.lib.comedi_get_driver_name(self._dev)
        return name.decode(errors="replace") if name else ""

    def find_subdevice_by_type(self, subdevice_type: int, start_subdevice: int) -> int:
        return int(self.lib.comedi_find_subdevice_by_type(self._dev, subdevice_type, start_subdevice))

    def get_n_channels(self, subdevice: int) -> int:
        return int(self.lib.comedi_get_n_channels(self._dev, subdevice))

    def get_maxdata(self, subdevice: int, channel: int) -> int:
        return int(self.lib.comedi_get_maxdata(self._dev, subdevice, channel))

    def get_n_ranges(self, subdevice: int, channel: int) -> int:
        return int(self.lib.comedi_get_n_ranges(self._dev, subdevice, channel))

    def get_range(self, subdevice: int, channel: int, range_index: int) -> ComediRange | None:
        p = self.lib.comedi_get_range(self._dev, subdevice, channel, range_index)
        if not p:
            return None
        r = p.contents
        return ComediRange(float(r.min), float(r.max), int(r.unit))

    def find_range(self, subdevice: int, channel: int, unit: int, min_v: float, max_v: float) -> int:
        return int(self.lib.comedi_find_range(self._dev, subdevice, channel, unit, min_v, max_v))

    def data_read(self, subdevice: int, channel: int, range_index: int, aref: int) -> int:
        if self.lib.comedi_data_read(self._dev, subdevice, channel, range_index, aref, self._sample_ref) < 0:
            return -1
        return self._sample.value

    def data_write(self, subdevice: int, channel: int, range_index: int, aref: int, code: int) -> int:
        return int(self.lib.comedi_data_write(self._dev, subdevice, channel, range_index, aref, code))

    def errno(self) -> int:
        return int(self.lib.comedi_errno())

    def strerror(self, errnum: int) -> str:
        msg = self.lib.comedi_strerror(errnum)
        return msg.decode(errors="replace") if msg else f"comedi error {errnum}"


def library_to_phys(lib: ctypes.CDLL, code: int, rng: ComediRange, maxdata: int, oor_nan: bool) -> float:
    """libcomedi's own ``comedi_to_phys`` on ``rng`` (sets the library's global out-of-range behaviour
    for the call and restores it)."""
    c = _CRange(rng.min, rng.max, rng.unit)
    previous = lib.comedi_set_global_oor_behavior(COMEDI_OOR_NAN if oor_nan else COMEDI_OOR_NUMBER)
    try:
        return float(lib.comedi_to_phys(code, ctypes.byref(c), maxdata))
    finally:
        lib.comedi_set_global_oor_behavior(previous)


def library_from_phys(lib: ctypes.CDLL, value: float, rng: ComediRange, maxdata: int) -> int:
    """libcomedi's own ``comedi_from_phys`` on ``rng``."""
    c = _CRange(rng.min, rng.max, rng.unit)
    return int(lib.comedi_from_phys(value, ctypes.byref(c), maxdata))
