"""rtloop: real-time hardware-in-the-loop runtime for piezoelectric actuators.

Layers (DESIGN.md): ``rtloop.hysteresis`` (pure numerics of the paper's section II), ``rtloop.identify``,
``rtloop.control``, ``rtloop.runtime``, ``rtloop.telemetry``, ``rtloop.diagnose``; the command line in
``rtloop.cli`` and rig files in ``rtloop.config``. Hardware lives in the ``drivers`` package, the
simulated plant and virtual devices in ``sim_backends``.
"""

__version__ = "0.1.0"
