"""A virtual piezo controller speaking a subset of PI's GCS 2.0 ASCII protocol, over TCP and a
pseudo-terminal, with a wave generator and a data recorder on its own servo clock.

- ``controller.py``: :class:`GcsController`, the protocol engine: the command list, the reply grammar,
  the error numbers, the command table and its dispatcher, the identification, axis, servo, motion and
  parameter commands, fault injection;
- ``servo.py``: its state (:class:`ServoSettings`, the wave generator's, the data recorder's) and the
  servo clock that samples, outputs and records every cycle;
- ``wave_generator.py``: the wave generator's commands (``WAV``, ``WSL``, ``WGC``, ``WTR``, ``WGO``, ...);
- ``data_recorder.py``: the data recorder's commands (``DRC``, ``DRT``, ``RTR``, ``DRL?``, ``DRR?``, ...);
- ``server.py``: :class:`GcsServer`, TCP and pseudo-terminal transports and the servo ticker thread.
"""

from sim_backends.virtual.gcs.controller import GcsController
from sim_backends.virtual.gcs.server import DEFAULT_PORT, GcsServer
from sim_backends.virtual.gcs.servo import LoadCellInput, ServoSettings

__all__ = ["DEFAULT_PORT", "GcsController", "GcsServer", "LoadCellInput", "ServoSettings"]
