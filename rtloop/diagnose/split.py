"""Fitting and held-out parts of each recording, by time blocks.

Each recording is cut into blocks of ``block_s`` = min(0.5 s, duration / 16); every fourth block, starting
with the third (blocks 3, 7, 11, … counted from 1), is held out, so a quarter of every recording is never
seen by a fit and the held-out blocks sample every part of the excitation. The twin is still simulated over
the whole recording from its start (it needs the drive's history, which is input, not data); only the
displacement readings inside fitting blocks enter a fit, only those inside held-out blocks a score.
The first ``SETTLE_S`` of each recording are in neither: the plant starts at rest there and the replay of
the first interval is the least certain (see :mod:`rtloop.diagnose.replay`).

Held-out blocks are further cut into chunks of about ``CHUNK_S`` (at least five per block) for the
significance test (a paired test
across chunks of the held-out error before and after adding an effect).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtloop.telemetry.tables import Trace

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

HOLD_EVERY = 4
HOLD_FIRST = 2  # 0-based index of the first held-out block
MAX_BLOCK_S = 0.5
MIN_BLOCKS = 16
SETTLE_S = 1e-3
CHUNK_S = 0.1


@dataclass
class TraceSplit:
    """One recording's split: boolean masks over its samples and the held-out chunk of each sample
    (−1 outside the held-out part)."""

    fit: BoolArray
    held: BoolArray
    chunk: IntArray
    block_s: float
    held_blocks: list[tuple[float, float]]


def split_trace(trace: Trace) -> TraceSplit:
    """The split of one recording (see the module docstring)."""
    t = trace.t_s - trace.t_s[0]
    duration = float(t[-1]) if len(trace) > 1 else 0.0
    block_s = min(MAX_BLOCK_S, duration / MIN_BLOCKS) if duration > 0 else 1.0
    block = np.floor(t / block_s).astype(np.int64) if block_s > 0 else np.zeros(len(trace), dtype=np.int64)
    n_blocks = int(block.max()) + 1 if block.size else 0
    held_ids = [b for b in range(HOLD_FIRST, n_blocks, HOLD_EVERY)]
    held = np.isin(block, held_ids)
    settled = t >= SETTLE_S
    held &= settled
    fit = settled & ~held
    chunk = np.full(len(trace), -1, dtype=np.int64)
    per_block = max(5, round(block_s / CHUNK_S))  # at least 5 per block: a paired test needs chunks
    within = np.floor((t - block * block_s) / (block_s / per_block)).astype(np.int64)
    within = np.clip(within, 0, per_block - 1)
    chunk[held] = (block[held] * per_block + within[held]).astype(np.int64)
    t0 = float(trace.t_s[0])
    spans = [(t0 + b * block_s, t0 + min((b + 1) * block_s, duration)) for b in held_ids]
    return TraceSplit(fit, held, chunk, block_s, spans)


def decimated(mask: BoolArray, most: int) -> IntArray:
    """At most ``most`` of the samples of ``mask``, evenly strided (the rows a fit solves on)."""
    idx = np.flatnonzero(mask).astype(np.int64)
    if idx.size <= most:
        return idx
    step = int(np.ceil(idx.size / most))
    return idx[::step]


def describe(splits: list[TraceSplit], traces: list[Trace]) -> dict[str, Any]:
    """The split as the output states it."""
    n_fit = sum(int(s.fit.sum()) for s in splits)
    n_held = sum(int(s.held.sum()) for s in splits)
    return {
        "method": (
            f"time blocks of min({MAX_BLOCK_S:g} s, duration/{MIN_BLOCKS}); every {HOLD_EVERY}th block from "
            f"the {HOLD_FIRST + 1}rd is held out; the first {SETTLE_S * 1e3:g} ms of each recording is in "
            "neither part"
        ),
        "fit_samples": n_fit,
        "heldout_samples": n_held,
        "heldout_share_pct": 100.0 * n_held / max(1, n_fit + n_held),
        "recordings": [
            {"path": tr.source, "block_s": s.block_s, "heldout_s": [list(b) for b in s.held_blocks]}
            for s, tr in zip(splits, traces, strict=True)
        ],
    }
