"""Step 4 of a diagnosis (:mod:`rtloop.diagnose.run`, whose ``DEFINITIONS`` say each rule in words): the
candidates of a round scored against the twin before them, and the chain of rounds that picks the
effects. Shares are of mean squared errors (µm²) above the noise floor."""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import wilcoxon

from rtloop.diagnose.dataset import Dataset
from rtloop.diagnose.derived import derived_of
from rtloop.diagnose.fit import CandidateFit, Scored, Warm, refit_effects, score
from rtloop.diagnose.tasks import DataRecipe, candidate_round
from rtloop.diagnose.twin import Twin
from sim_backends.effects import EFFECTS

MIN_EXCESS = 0.2
MIN_CLOSED_PCT = 20.0
P_MAX = 1e-3
PENALTY_PCT = 2.0
MAX_EFFECTS = 3


@dataclass
class Candidate:
    """A fitted and scored candidate."""

    fit: CandidateFit
    scored: Scored
    gap_closed_pct: float
    p_value: float
    round: int

    @property
    def penalised_pct(self) -> float:
        """Gap closed minus the parameter penalty."""
        return self.gap_closed_pct - PENALTY_PCT * self.fit.n_params

    @property
    def significant(self) -> bool:
        """See :data:`rtloop.diagnose.run.DEFINITIONS`."""
        return self.gap_closed_pct >= MIN_CLOSED_PCT and self.p_value < P_MAX

    def as_dict(self) -> dict[str, Any]:
        """The JSON form (``params`` in the units their names carry)."""
        return {
            "effect": self.fit.effect,
            "heldout_rmse_um": self.scored.heldout_rmse_um,
            "gap_closed_pct": self.gap_closed_pct,
            "params": self.fit.params,
            "units": {k: unit_of(self.fit.effect, k) for k in self.fit.params},
            "derived": self.fit.derived,
            "n_params": self.fit.n_params,
            "penalised_pct": self.penalised_pct,
            "p_value": self.p_value,
            "significant": self.significant,
            "round": self.round,
            "against": self.fit.basis,
        }


def unit_of(effect_name: str, field_name: str) -> str:
    """The unit of an effect parameter, from its description's last parenthesis ('' when unitless)."""
    desc = EFFECTS[effect_name].params.model_fields[field_name].description or ""
    if desc.endswith(")") and "(" in desc:
        depth, i = 0, len(desc) - 1
        while i >= 0:
            depth += desc[i] == ")"
            depth -= desc[i] == "("
            if depth == 0:
                return desc[i + 1 : -1]
            i -= 1
    return ""


def gap_above_floor(before: float, floor_mse: float) -> float:
    """The gap above the noise floor the shares are of (µm²): at least ``MIN_EXCESS``·floor²."""
    return max(before - floor_mse, MIN_EXCESS * floor_mse, 1e-300)


def gap_closed(before: float, after: float, floor_mse: float) -> float:
    """(before − after) / (before − floor²) · 100, MSEs in µm²; the gap is taken as at least
    ``MIN_EXCESS``·floor² (the significance margin), so a twin already at its floor gives finite shares."""
    return 100.0 * (before - after) / gap_above_floor(before, floor_mse)


def paired_p(before: Scored, after: Scored) -> float:
    """One-sided Wilcoxon signed-rank p-value that ``after`` has lower held-out chunk MSEs."""
    d = before.chunk_mse - after.chunk_mse
    if d.size < 5 or not np.any(d != 0):
        return 1.0
    return float(wilcoxon(d, alternative="greater").pvalue)


def chain(
    pool: list[str],
    cal: Twin,
    s1: Scored,
    data: Dataset,
    f2: float,
    structural_gap: bool,
    max_effects: int,
    workers: Executor | None,
    bar: Any,
    recipe: DataRecipe,
) -> tuple[list[Candidate], list[Candidate]]:
    """Step 4's chaining (:data:`DEFINITIONS`): from the calibrated twin ``cal`` (scored ``s1``), round by
    round, the significant candidate of ``pool`` that ranks first, fitted jointly with those chosen before
    it; ``f2`` is floor² (µm²). The chosen effects in order, and every candidate tried."""
    candidates: list[Candidate] = []
    chosen: list[Candidate] = []
    base, base_score = cal, s1
    pool = list(pool)
    warm: dict[str, Warm] = {}
    for rnd in range(1, max(1, max_effects) + 1):
        if not pool:
            break
        if rnd > 1 and not base_score.heldout_mse > (1.0 + MIN_EXCESS) * f2:
            break
        if rnd > 1:
            bar.total = (bar.total or 0) + len(pool)
            # complete the chosen effects' joint fit first: a candidate must not be credited with it
            last = chosen[-1]
            tw, sse = refit_effects(base, [c.fit.effect for c in chosen], data)
            if sse < last.fit.sse:
                prev = chosen[-2].scored if len(chosen) > 1 else s1
                last.fit.twin, last.fit.sse = tw, sse
                last.fit.derived = derived_of(last.fit.effect, tw)
                last.scored = score(tw, data)
                last.gap_closed_pct = gap_closed(prev.heldout_mse, last.scored.heldout_mse, f2)
                last.p_value = paired_p(prev, last.scored)
                base, base_score = tw, last.scored
                if len(chosen) > 1 and not last.significant:
                    # fitted to the end jointly, it no longer passes the rule it was accepted by (its
                    # share of what remained was the unfinished fit's): not named, the round goes on
                    # from the effects before it
                    chosen.pop()
                    base, base_score = chosen[-1].fit.twin, chosen[-1].scored
                if not base_score.heldout_mse > (1.0 + MIN_EXCESS) * f2:
                    break
        refit = [c.fit.effect for c in chosen]
        round_c = [
            Candidate(
                cf, sc, gap_closed(base_score.heldout_mse, sc.heldout_mse, f2), paired_p(base_score, sc), rnd
            )
            for cf, sc in candidate_round(pool, base, data, workers, bar, recipe, refit, warm)
        ]
        candidates += round_c
        warm = {c.fit.effect: c.fit.warm for c in round_c}
        good = [c for c in round_c if c.significant] if (structural_gap or rnd > 1) else []
        if not good:
            break
        best = max(good, key=lambda c: c.penalised_pct)
        rival = max(good, key=lambda c: c.gap_closed_pct)
        if rival is not best and paired_p(best.scored, rival.scored) < P_MAX:
            best = rival  # the penalty decides only between what the held-out data cannot tell apart
        chosen.append(best)
        base, base_score = best.fit.twin, best.scored
        pool = [n for n in pool if n != best.fit.effect]
    return chosen, candidates
