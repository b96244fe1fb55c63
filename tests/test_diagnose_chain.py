"""The chaining rule of a diagnosis (:func:`rtloop.diagnose.chain.chain`), on scripted fits: which effects
are named, in which order, and that an effect failing the significance rule once its joint fit is
completed is not named. The fits and scores are stand-ins; the rule under test is the real one."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import rtloop.diagnose.chain as chain_mod
from rtloop.diagnose.chain import MIN_CLOSED_PCT, chain
from rtloop.diagnose.fit import CandidateFit, Scored, Warm

FLOOR2 = 1.0  # floor² (µm²)
N_CHUNKS = 40


def scored(mse: float, seed: int = 0) -> Scored:
    """A score of held-out MSE ``mse`` (µm²) spread over chunks with a little scatter (for the Wilcoxon
    test: a lower MSE is lower in every chunk)."""
    jitter = np.random.default_rng(seed).uniform(-0.01, 0.01, N_CHUNKS)
    return Scored([], [], mse, mse * (1.0 + jitter), np.full(N_CHUNKS, 100.0))


class Script:
    """Round by round, the (effect, held-out MSE) of each candidate; the joint refit at the start of a
    round gives the twin ``refit:<effects>`` the MSE ``refit_mse`` maps it to (sse 0: always better)."""

    def __init__(self, rounds: list[dict[str, float]], refit_mse: dict[str, float]) -> None:
        self.rounds = rounds
        self.refit_mse = refit_mse
        self.calls = 0
        self.refits: list[list[str]] = []
        self.warms: list[dict[str, Any]] = []

    def candidate_round(
        self,
        pool: list[str],
        base: Any,
        data: Any,
        workers: Any,
        bar: Any,
        recipe: Any,
        refit: list[str],
        warm: Any,
    ) -> list[tuple[CandidateFit, Scored]]:
        table = self.rounds[self.calls]
        self.calls += 1
        self.warms.append(dict(warm))
        out = []
        for i, name in enumerate(pool):
            if name in table:
                fit = CandidateFit(name, f"twin:{name}", {"p": float(self.calls)}, 1, sse=10.0)  # type: ignore[arg-type]
                out.append((fit, scored(table[name], seed=i)))
        return out

    def refit_effects(self, base: Any, effects: list[str], data: Any) -> tuple[str, float]:
        self.refits.append(list(effects))
        return "refit:" + "+".join(effects), 0.0

    def score(self, twin: str, data: Any) -> Scored:
        return scored(self.refit_mse[twin.removeprefix("refit:")], seed=99)


def run(script: Script, monkeypatch: pytest.MonkeyPatch, pool: list[str]) -> list[str]:
    monkeypatch.setattr(chain_mod, "candidate_round", script.candidate_round)
    monkeypatch.setattr(chain_mod, "refit_effects", script.refit_effects)
    monkeypatch.setattr(chain_mod, "score", script.score)
    monkeypatch.setattr(chain_mod, "derived_of", lambda name, twin: {})
    bar = SimpleNamespace(total=0)
    chosen, _ = chain(pool, "cal", scored(101.0), None, FLOOR2, True, 3, None, bar, None)  # type: ignore[arg-type]
    return [c.fit.effect for c in chosen]


def test_a_second_effect_is_named_when_it_closes_a_significant_share_of_what_remains(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # gap 100 µm² above the floor: a closes 90; b closes 8 of the remaining 10 (80 %); then nothing
    script = Script(
        [{"a": 11.0, "b": 60.0}, {"b": 3.0}, {}],
        refit_mse={"a": 11.0, "a+b": 3.0},
    )
    assert run(script, monkeypatch, ["a", "b", "c"]) == ["a", "b"]
    assert script.refits == [["a"], ["a", "b"]]  # each round first completes the joint fit


def test_an_effect_that_fails_the_rule_once_its_joint_fit_is_completed_is_not_named(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # b passes in round 2 (closes 80 % of what a left), but fitted to the end jointly with a its held-out
    # MSE is no better than a's alone: b is dropped, and round 3 goes on from a and names c instead
    script = Script(
        [{"a": 11.0}, {"b": 3.0, "c": 5.0}, {"c": 2.0}],
        refit_mse={"a": 11.0, "a+b": 11.5},
    )
    assert MIN_CLOSED_PCT <= (11.0 - 3.0) / 10.0 * 100.0
    assert run(script, monkeypatch, ["a", "b", "c"]) == ["a", "c"]
    assert script.refits == [["a"], ["a", "b"]]


def test_the_first_effect_is_kept_whatever_its_refit_gives(monkeypatch: pytest.MonkeyPatch) -> None:
    # the first effect's own refit is judged against the calibrated twin, not dropped by the chain rule
    script = Script([{"a": 11.0}, {}], refit_mse={"a": 11.0})
    assert run(script, monkeypatch, ["a", "b"]) == ["a"]


def test_each_round_starts_its_candidates_where_the_round_before_left_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    script = Script(
        [{"a": 11.0, "b": 60.0, "c": 100.0}, {"b": 3.0, "c": 11.0}, {"c": 3.0}], {"a": 11.0, "a+b": 3.0}
    )
    assert run(script, monkeypatch, ["a", "b", "c"]) == ["a", "b"]
    assert script.warms[0] == {}  # the first round searches the grid
    assert script.warms[1] == {n: Warm({"p": 1.0}, True) for n in "abc"}  # the fits of round 1
    assert script.warms[2]["c"] == Warm({"p": 2.0}, True)
