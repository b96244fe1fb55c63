"""The data a diagnosis fits and scores on: the recordings with their fine-grid replays
(:mod:`rtloop.diagnose.replay`), their splits into fitting and held-out blocks
(:mod:`rtloop.diagnose.split`), and the decimated fitting rows (the first ``SEARCH_SHARE`` of each
recording's for a search) that :func:`rtloop.diagnose.fit.solve` solves on. A search runs on the same
rows replayed for a twin stepping ``SEARCH_COARSE`` times the internal step (:meth:`Dataset.coarse`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.replay import Hold, Replay, replay
from rtloop.diagnose.split import TraceSplit, decimated, split_trace
from rtloop.telemetry.tables import Trace

IntArray = NDArray[np.int64]

MAX_FIT_ROWS = 24_000
SEARCH_SHARE = 0.5
MAX_SEARCH_ROWS = 12_000
SEARCH_COARSE = 2


@dataclass
class Dataset:
    """The recordings with their fine-grid replays, splits and the rows fits solve on."""

    traces: list[Trace]
    replays: list[Replay]
    splits: list[TraceSplit]
    fit_rows: list[IntArray]
    search_rows: list[IntArray]
    hold: Hold
    floor_mse: float = 0.0
    """The noise floor² (µm²) once known: the part of a fit's error no parameter can take."""
    _coarse: Dataset | None = field(default=None, repr=False)
    _coarse_step: float = field(default=0.0, repr=False)

    def coarse(self, internal_step_s: float) -> Dataset:
        """The same recordings, splits and rows, replayed for a twin stepping ``SEARCH_COARSE`` ·
        ``internal_step_s`` (s): half the kernel's steps for a search (built on first use, and again for
        another step)."""
        step = SEARCH_COARSE * internal_step_s
        if self._coarse is None or self._coarse_step != step:  # another twin's step: replayed anew
            reps = [replay(tr, step, self.hold) for tr in self.traces]
            self._coarse = Dataset(self.traces, reps, self.splits, self.fit_rows, self.search_rows, self.hold)
            self._coarse_step = step
        self._coarse.floor_mse = self.floor_mse
        return self._coarse

    @property
    def columns(self) -> list[str]:
        """The data's columns (``f_n`` when some recording carries a load)."""
        cols = ["t_s", "u_v", "x_um"]
        if any(tr.has_load for tr in self.traces):
            cols.append("f_n")
        return cols

    @property
    def has_load(self) -> bool:
        """Some recording carries a load."""
        return any(tr.has_load for tr in self.traces)

    @property
    def drive_range_v(self) -> tuple[float, float]:
        """The lowest and highest recorded drive (V)."""
        u = np.concatenate([tr.u_v for tr in self.traces])
        return float(np.min(u)), float(np.max(u))

    @property
    def fit_masks(self) -> list[NDArray[np.bool_]]:
        """The fitting samples of each recording."""
        return [s.fit for s in self.splits]


def make_dataset(traces: list[Trace], internal_step_s: float, hold: Hold) -> Dataset:
    """Split and replay ``traces`` for a twin stepping ``internal_step_s``."""
    splits = [split_trace(tr) for tr in traces]
    total = sum(int(s.fit.sum()) for s in splits)
    fit_rows, search_rows = [], []
    for tr, s in zip(traces, splits, strict=True):
        share = int(s.fit.sum()) / max(1, total)
        rows = decimated(s.fit, max(50, int(MAX_FIT_ROWS * share)))
        fit_rows.append(rows)
        early = s.fit & (np.arange(len(tr)) < SEARCH_SHARE * len(tr))
        search_rows.append(decimated(early, max(50, int(MAX_SEARCH_ROWS * share))))
    replays = [replay(tr, internal_step_s, hold) for tr in traces]
    return Dataset(traces, replays, splits, fit_rows, search_rows, hold)
