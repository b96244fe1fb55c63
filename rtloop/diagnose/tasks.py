"""The candidate fits of a diagnosis round as tasks (:mod:`rtloop.diagnose.run`): each carries what it
needs — the twin it starts from, the effects it is fitted jointly with and the recipe of the data — so the
answer is the same on whichever executor runs it (a local pool or Dask, :mod:`rtloop.app.executors`)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass
from typing import Any

from rtloop.diagnose.dataset import Dataset, make_dataset
from rtloop.diagnose.fit import CandidateFit, Scored, Warm, fit_effect, score
from rtloop.diagnose.memo import forget
from rtloop.diagnose.replay import Hold
from rtloop.diagnose.twin import Twin
from rtloop.telemetry.tables import Trace

COST_RANK = (
    "creep",
    "amplifier_lowpass",
    "rate_dependence",
    "amplifier_slew",
    "resonance",
    "load_coupling",
    "sensor_delay",
    "thermal_drift",
    "initial_state",
)
"""Fits that take longest on a 20 s recording, first, as measured on the self-test's pairs (issue 14's
creep + sensor delay, seed 3000, round 1: 13.3 s for the amplifier low-pass down to 1.4 s for the initial
state; in round 2 creep's joint fit is the longest, 27 s). Fits that move only the post chain (creep,
resonance, drift, delay) are cheaper than their design suggests: their amplifier and hysteresis part is
banked (:class:`rtloop.diagnose.memo.Banks`)."""


@dataclass(frozen=True)
class DataRecipe:
    """What a candidate task needs to rebuild the :class:`Dataset` where it runs: the recordings, the
    twin's internal step and the replay. Far smaller than the dataset itself (the replays on the fine
    grid: about 12× the recordings), and the dataset is a pure function of it."""

    traces: tuple[Trace, ...]
    step_s: float
    hold: Hold

    @property
    def key(self) -> str:
        return "|".join([*(tr.digest() for tr in self.traces), repr(self.step_s), self.hold])


_DATASETS: dict[str, Dataset] = {}
"""The dataset of the diagnosis a worker process is helping with (one entry: a cache of a pure
function of the task's own inputs, never state that changes an answer)."""


def dataset_of(recipe: DataRecipe) -> Dataset:
    """The dataset of ``recipe``, built once per process and diagnosis."""
    key = recipe.key
    data = _DATASETS.get(key)
    if data is None:
        data = make_dataset(list(recipe.traces), recipe.step_s, recipe.hold)
        _DATASETS.clear()
        forget()
        _DATASETS[key] = data
    return data


def _fit_and_score(
    name: str, base: Twin, data: Dataset | DataRecipe, refit: Sequence[str] = (), warm: Warm | None = None
) -> tuple[CandidateFit, Scored]:
    """One candidate fitted on ``base`` jointly with the effects ``refit`` chosen before (its search started
    at ``warm``, its fit of the round before), and scored (a task: it carries everything it needs — the
    data itself, or the recipe to rebuild it)."""
    t0 = time.perf_counter()
    ds = dataset_of(data) if isinstance(data, DataRecipe) else data
    cf = fit_effect(name, base, ds, refit, warm)
    scored = score(cf.twin, ds)
    cf.seconds = time.perf_counter() - t0
    return cf, scored


def dispatch_order(names: Sequence[str], warm: dict[str, Warm]) -> list[str]:
    """``names`` with the costliest fits first, so that the workers finish together: by how long each
    task took the round before (``warm``; why: a resonance searched beside creep took 25 s of a round's
    27, the others 2–5 s, whatever ``COST_RANK`` says of the first round), then by ``COST_RANK``; a
    candidate not timed before goes first."""
    ranked = sorted(names, key=lambda n: COST_RANK.index(n) if n in COST_RANK else len(COST_RANK))
    return sorted(ranked, key=lambda n: -warm[n].seconds if n in warm and warm[n].seconds > 0 else -math.inf)


def candidate_round(
    names: list[str],
    base: Twin,
    data: Dataset,
    pool: Executor | None,
    bar: Any,
    recipe: DataRecipe,
    refit: list[str],
    warm: dict[str, Warm] | None = None,
) -> list[tuple[CandidateFit, Scored]]:
    """Every candidate of a round fitted on ``base`` jointly with the effects ``refit`` chosen before, and
    scored, on ``pool`` when there is one (the tasks carry ``recipe``, the data's recipe); the results in
    the order of ``names``. ``warm``: each candidate's fit of the round before, where its search starts."""
    warm = warm or {}
    if pool is None:
        out = []
        for n in names:
            out.append(_fit_and_score(n, base, data, refit, warm.get(n)))
            bar.update(1)
        return out
    order = dispatch_order(names, warm)
    futures = {n: pool.submit(_fit_and_score, n, base, recipe, refit, warm.get(n)) for n in order}
    for fut in as_completed(futures.values()):
        fut.result()
        bar.update(1)
    return [futures[n].result() for n in names]
