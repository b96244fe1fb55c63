"""libcomedi (``libcomedi.so.0``, Debian package ``libcomedi0``) bound with ctypes: :class:`Libcomedi`, the
DAQ driver's built-in ``comedi`` back-end, which makes the real calls of
:class:`drivers.protocols.comedi.ComediBackend` on a real card.

comedi's constants, ranges and the code ↔ physical-unit conversion live in ``drivers.protocols.comedi``
(shared with the card emulator); :func:`library_to_phys` and :func:`library_from_phys` call the library's
own conversion, so tests can check ours against it bit for bit.
"""

from __future__ import annotations

import ctypes
import ctypes.util

from drivers.base import TransportError
from drivers.protocols.comedi import COMEDI_OOR_NAN, COMEDI_OOR_NUMBER, ComediRange

LIBRARY_NAME = "libcomedi.so.0"


class _CRange(ctypes.Structure):
    """``typedef struct { double min; double max; unsigned int unit; } comedi_range;``"""

    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


def load_library(name: str | None = None) -> ctypes.CDLL:
    """libcomedi (``name``, else :data:`LIBRARY_NAME`) with the argument and result types of every function
    used here declared."""
    name = name or LIBRARY_NAME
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
    """:class:`~drivers.protocols.comedi.ComediBackend` through the real library. Not thread-safe (neither is
    a comedi handle)."""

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

    def compiled_calls(self) -> tuple[int, int, int]:
        """The open ``comedi_t *`` and the C addresses of ``comedi_data_read`` and ``comedi_data_write``,
        for the compiled tick (``rtloop.runtime.daq_io``), which calls them without ctypes."""
        if self._dev is None:
            raise TransportError("compiled_calls() before comedi_open")
        addr = [
            ctypes.cast(fn, ctypes.c_void_p).value
            for fn in (self.lib.comedi_data_read, self.lib.comedi_data_write)
        ]
        if not all(addr):
            raise TransportError("libcomedi gave no address for comedi_data_read or comedi_data_write")
        return int(self._dev), int(addr[0] or 0), int(addr[1] or 0)

    def strerror(self, errnum: int) -> str:
        msg = self.lib.comedi_strerror(errnum)
        return msg.decode(errors="replace") if msg else f"comedi error {errnum}"


def libcomedi_backend(settings: object, context: object) -> Libcomedi:
    """The factory of the DAQ driver's built-in back-end ``comedi``: the real library (it needs neither the
    driver's settings nor its context; the device file is opened by the driver)."""
    return Libcomedi()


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
