"""What a diagnosis keeps between evaluations of its twin in one process, none of which changes an
answer: the recent solutions (:func:`rtloop.diagnose.fit.solve` keyed by everything that decides them)
and the design kernel's banks (:func:`rtloop.diagnose.kernels.design_run`'s amplifier and hysteresis
part, ``BANK_*``, or a Bouc–Wen twin's stack voltage and h₁, ``HYST_*``). :func:`forget` drops both when
a diagnosis starts or ends.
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
    """Parts of the design kernel's pass kept per replay, for a configuration asked for twice in a row:

    - the whole amplifier and hysteresis part (``BANK_*``, the signals before the post chain), keyed by
      everything they depend on: a fit that searches a post-chain effect (creep, resonance, drift, a
      delay) asks for the same one at every evaluation;
    - failing that, for Bouc–Wen, the stack voltage and h₁ (``HYST_*``), keyed by the amplifier and the
      loop alone: a rate-dependence or load-coupling fit moves neither.

    A fit that moves the amplifier or the loop asks for neither twice and pays nothing. Each bank holds the
    kernel's own numbers, so no answer depends on whether one was used; at most ``MAX_VALUES`` floats are
    kept in all, the oldest going first."""

    MAX_VALUES = 16_000_000
    EMPTY = np.zeros((0, 0))

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._kept: dict[tuple[int, str], tuple[Replay, bytes, FloatArray]] = {}
        self._seen: dict[int, tuple[Replay, bytes, bytes | None]] = {}
        self.uses = 0
        """How many passes read a bank (since the last :meth:`clear`)."""

    def _match(self, rep: Replay, kind: str, key: bytes | None) -> FloatArray | None:
        kept = self._kept.get((id(rep), kind))
        return kept[2] if key is not None and kept is not None and kept[0] is rep and kept[1] == key else None

    def lookup(
        self, rep: Replay, key: bytes, n_sig: int, hyst_key: bytes | None = None
    ) -> tuple[int, FloatArray]:
        """The kernel's mode for ``rep``, a configuration's ``key`` (and its Bouc–Wen ``hyst_key``), and
        the bank it uses or fills."""
        rows = int(rep.counts.sum()) + 1
        with self._lock:
            full = self._match(rep, "full", key)
            if full is not None:
                self.uses += 1
                return DK.BANK_USE, full
            seen = self._seen.get(id(rep))
            self._seen[id(rep)] = (rep, key, hyst_key)
            again = seen is not None and seen[0] is rep
            if again and seen is not None and seen[1] == key and rows * n_sig <= self.MAX_VALUES:
                return DK.BANK_FILL, np.empty((rows, n_sig))
            hyst = self._match(rep, "hyst", hyst_key)
            if hyst is not None:
                self.uses += 1
                return DK.HYST_USE, hyst
            if again and seen is not None and hyst_key is not None and seen[2] == hyst_key:
                return DK.HYST_FILL, np.empty((rows, DK.HYST_WIDTH))
        return DK.BANK_OFF, self.EMPTY

    def keep(self, rep: Replay, mode: int, key: bytes, bank: FloatArray) -> None:
        """Keep ``bank``, filled by the kernel in ``mode`` for ``rep`` and ``key`` (the whole part's key for
        ``BANK_FILL``, the loop's for ``HYST_FILL``)."""
        slot = (id(rep), "full" if mode == DK.BANK_FILL else "hyst")
        with self._lock:
            self._kept.pop(slot, None)
            while self._kept and sum(v[2].size for v in self._kept.values()) + bank.size > self.MAX_VALUES:
                self._kept.pop(next(iter(self._kept)))
            self._kept[slot] = (rep, key, bank)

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
            self.uses = 0


BANKS = Banks()
"""This process's banks."""


def forget() -> None:
    """Drop this process's recent solutions and design banks."""
    SOLVED.clear()
    BANKS.clear()
