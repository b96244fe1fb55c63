"""The in-process simulated backend (``kind = "sim"``): the ``[plant]`` of the rig file behind the Driver
interface. The plant advances by the time that really elapsed between reads, so loop jitter reaches it."""

from __future__ import annotations

from drivers.base import Driver, DriverSettings, HardwareLimits, Measurement


class SimSettings(DriverSettings):
    """``[driver]`` of a simulated rig: nothing beyond the timeout; the plant is in ``[plant]``."""


class SimDriver(Driver):
    """Driver for the simulated plant (being built: see issue 3)."""

    kind = "sim"
    Settings = SimSettings

    @property
    def limits(self) -> HardwareLimits:
        return HardwareLimits(-1e9, 1e9)

    def open(self) -> None:
        raise NotImplementedError("the simulated plant is being built (issue 3)")

    def close(self) -> None:
        self.is_open = False

    def read(self) -> Measurement:
        raise NotImplementedError("the simulated plant is being built (issue 3)")

    def write(self, volts: float) -> None:
        raise NotImplementedError("the simulated plant is being built (issue 3)")
