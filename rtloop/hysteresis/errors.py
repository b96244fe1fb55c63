"""Typed errors of the hysteresis models."""

from __future__ import annotations


class HysteresisError(ValueError):
    """A model's parameters are not what the model needs (shapes, ordering, finiteness)."""


class NotInvertibleError(HysteresisError):
    """The inverse (27)–(29) does not exist: a cumulative weight or an output slope is not positive."""
