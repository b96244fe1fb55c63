"""Rig drivers behind one interface (:class:`drivers.base.Driver`) and a lazy registry of kinds."""

from drivers.base import (
    STATUS_DEVICE_ERROR,
    STATUS_NO_LOAD,
    STATUS_OK,
    STATUS_SATURATED,
    STATUS_STALE,
    DeviceFault,
    DeviceReplyError,
    Driver,
    DriverContext,
    DriverError,
    DriverSettings,
    DriverTimeout,
    HardwareLimits,
    Measurement,
    OutputRangeSettings,
    TransportError,
)
from drivers.registry import available_kinds, driver_class

__all__ = [
    "STATUS_DEVICE_ERROR",
    "STATUS_NO_LOAD",
    "STATUS_OK",
    "STATUS_SATURATED",
    "STATUS_STALE",
    "DeviceFault",
    "DeviceReplyError",
    "Driver",
    "DriverContext",
    "DriverError",
    "DriverSettings",
    "DriverTimeout",
    "HardwareLimits",
    "Measurement",
    "OutputRangeSettings",
    "TransportError",
    "available_kinds",
    "driver_class",
]
