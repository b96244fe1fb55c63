"""What a diagnosis keeps between evaluations of its twin in one process, none of which changes an
answer: the recent solutions (:func:`rtloop.diagnose.fit.solve` keyed by everything that decides them)
and the design kernel's banks (its amplifier and hysteresis part, :func:`rtloop.diagnose.kernels.design_run`
with ``BANK_FILL`` and ``BANK_USE``). :func:`forget` drops both when a diagnosis starts or ends.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose import kernels as DK
from rtloop.diagnose.replay import Replay

FloatArray = NDArray[np.float64]


class Solved:
    """The last ``SIZE`` solutions of this process, by everything that decides them: a fit evaluates the
    same parameters more than once (a polish's start, its best point compared at the end; every candidate
    of a round solving the twin it starts from). Each hit is a copy of the solution computed from the same
    inputs, so an answer does not depend on it."""

    SIZE = 32

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._data: object = None
        self._kept: OrderedDict[tuple[Any, ...], Any] = OrderedDict()

    def get(self, data: object, key: tuple[Any, ...]) -> Any:
        """A copy of the solution kept for ``data`` and ``key`` (None when there is none)."""
        with self._lock:
            sol = self._kept.get(key) if data is self._data else None
            if sol is None:
                return None
            self._kept.move_to_end(key)
            return sol.copy()

    def put(self, data: object, key: tuple[Any, ...], sol: Any) -> None:
        """Keep a copy of ``sol`` (anything with ``copy()``), the oldest going first."""
        with self._lock:
            if data is not self._data:
                self._data = data
                self._kept.clear()
            self._kept[key] = sol.copy()
            while len(self._kept) > self.SIZE:
                self._kept.popitem(last=False)

    def clear(self) -> None:
        """Forget every solution."""
        with self._lock:
            self._data = None
            self._kept.clear()


SOLVED = Solved()
"""This process's recent solutions."""


class Banks:
    """The amplifier and hysteresis part of the design kernel's pass, kept per replay for the
    configuration asked for twice in a row (a fit that searches a post-chain effect — creep, resonance,
    drift, a delay — asks for the same one at every evaluation; one that moves the amplifier or the
    hysteresis never does, and pays nothing). Each bank is the kernel's own numbers, so an answer does not
    depend on whether it was used; at most ``MAX_VALUES`` floats are kept in all."""

    MAX_VALUES = 16_000_000
    EMPTY = np.zeros((0, 0))

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._kept: dict[int, tuple[Replay, bytes, FloatArray]] = {}
        self._seen: dict[int, tuple[Replay, bytes]] = {}

    def lookup(self, rep: Replay, key: bytes, n_sig: int) -> tuple[int, FloatArray]:
        """The kernel's mode for ``rep`` and a configuration ``key``, and the bank it uses or fills."""
        size = (int(rep.counts.sum()) + 1) * n_sig
        with self._lock:
            kept = self._kept.get(id(rep))
            if kept is not None and kept[0] is rep and kept[1] == key:
                return DK.BANK_USE, kept[2]
            seen = self._seen.get(id(rep))
            self._seen[id(rep)] = (rep, key)
            if seen is None or seen[0] is not rep or seen[1] != key or size > self.MAX_VALUES:
                return DK.BANK_OFF, self.EMPTY
        return DK.BANK_FILL, np.empty((int(rep.counts.sum()) + 1, n_sig))

    def keep(self, rep: Replay, key: bytes, bank: FloatArray) -> None:
        """Keep ``bank``, filled by the kernel for ``rep`` and ``key`` (the oldest go first)."""
        with self._lock:
            self._kept.pop(id(rep), None)
            while self._kept and sum(v[2].size for v in self._kept.values()) + bank.size > self.MAX_VALUES:
                self._kept.pop(next(iter(self._kept)))
            self._kept[id(rep)] = (rep, key, bank)

    @property
    def values_kept(self) -> int:
        """How many floats the banks hold."""
        with self._lock:
            return sum(v[2].size for v in self._kept.values())

    def clear(self) -> None:
        """Forget every bank (a new diagnosis: the replays of the last are not needed)."""
        with self._lock:
            self._kept.clear()
            self._seen.clear()


BANKS = Banks()
"""This process's banks."""


def forget() -> None:
    """Drop this process's recent solutions and design banks."""
    SOLVED.clear()
    BANKS.clear()
