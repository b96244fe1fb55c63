"""Control: the reference model (35), the MRAC law (18)–(26) with inverse-CRPI feedforward, baselines."""

from rtloop.control.base import Controller
from rtloop.control.mrac import FeedforwardController, MracController, MracSettings
from rtloop.control.pid import PidController, PidSettings

__all__ = [
    "Controller",
    "FeedforwardController",
    "MracController",
    "MracSettings",
    "PidController",
    "PidSettings",
]
