"""Hysteresis models of the paper's section II: play operator (1), PI (2), rate-dependent PI (3)–(4),
load branch (8), coupling network (9), CRPI (10), and the inverse (27)–(29). Pure numerics: depends on
nothing else of rtloop."""

from rtloop.hysteresis.coupling import CouplingNetwork
from rtloop.hysteresis.errors import HysteresisError, NotInvertibleError
from rtloop.hysteresis.model import MODEL_KINDS, HysteresisModel, InverseHysteresis, ModelKind
from rtloop.hysteresis.output import DeadZoneOutput
from rtloop.hysteresis.pi import RateDependentPI, inverse_parameters
from rtloop.hysteresis.play import PlayOperatorBank

__all__ = [
    "MODEL_KINDS",
    "CouplingNetwork",
    "DeadZoneOutput",
    "HysteresisError",
    "HysteresisModel",
    "InverseHysteresis",
    "ModelKind",
    "NotInvertibleError",
    "PlayOperatorBank",
    "RateDependentPI",
    "inverse_parameters",
]
