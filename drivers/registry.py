"""Registry from a rig file's ``driver.kind`` to a Driver class, imported lazily.

Built-in kinds map to ``(module, class)`` pairs and are imported only when asked for, as python-can maps
interface names to bus classes, so a rig that uses the simulated backend never imports libcomedi's
binding or cantools. Third-party packages add kinds through the entry point group ``rtloop.drivers``::

    [project.entry-points."rtloop.drivers"]
    mystage = "mypkg.driver:MyStageDriver"
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from drivers.base import Driver

ENTRY_POINT_GROUP = "rtloop.drivers"

BUILTIN: dict[str, tuple[str, str]] = {
    "sim": ("drivers.sim", "SimDriver"),
    "pci1716": ("drivers.pci1716", "Pci1716Driver"),
    "gcs": ("drivers.gcs", "GcsDriver"),
    "can": ("drivers.can_controller", "CanDriver"),
}


class UnknownDriverKind(LookupError):
    """No built-in or installed driver has this kind."""


def available_kinds() -> list[str]:
    """All kinds a rig file may name: the built-in ones and those installed through entry points."""
    kinds = set(BUILTIN)
    kinds.update(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))
    return sorted(kinds)


def driver_class(kind: str) -> type[Driver]:
    """The Driver class for ``kind``, importing its module on first use."""
    if kind in BUILTIN:
        module_name, class_name = BUILTIN[kind]
        cls = getattr(importlib.import_module(module_name), class_name)
    else:
        matches = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == kind]
        if not matches:
            raise UnknownDriverKind(f"unknown driver kind {kind!r}; expected one of {available_kinds()}")
        cls = matches[0].load()
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise UnknownDriverKind(f"driver kind {kind!r} does not name a Driver subclass")
    return cls
