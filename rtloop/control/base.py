"""The Controller seam: a pure step function of its state and inputs.

``step(ref_um, measurement)`` is called once per tick with the reference displacement (µm) and the
latest :class:`drivers.base.Measurement`; it returns the raw voltage (V) that the safety supervisor then
filters. It never sleeps, allocates, logs or does I/O. After each step, ``x_m_um`` holds the reference
model output x_m and ``e_um`` the tracking error e = x − x_m (18), for the recording. The time step is
taken from successive ``measurement.t_s`` values, so the controller sees the jitter that really happened.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from drivers.base import Measurement


@runtime_checkable
class Controller(Protocol):
    """What the loop needs from a controller."""

    @property
    def x_m_um(self) -> float:
        """Reference-model output x_m (µm) of the last step."""
        ...

    @property
    def e_um(self) -> float:
        """Tracking error e = x − x_m (µm) of the last step."""
        ...

    def reset(self) -> None:
        """Back to the initial state (operators virgin, filters at rest)."""

    def step(self, ref_um: float, measurement: Measurement) -> float:
        """Raw control voltage (V) for this tick."""
        ...
