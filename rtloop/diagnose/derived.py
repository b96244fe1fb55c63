"""What the data identify of an effect where its parameters are not it, for the verdict and for the
self-test's interval scores: the slew rate I_max / C, how far creep goes in the first second after a step,
the remanence an initial state leaves at rest."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rtloop.diagnose.twin import Twin

FloatArray = NDArray[np.float64]


CREEP_AFTER_S = 1.0


def creep_after_pct(
    gamma: FloatArray | float,
    tau_min_s: FloatArray | float,
    tau_max_s: FloatArray | float,
    n: int,
    t_s: float = CREEP_AFTER_S,
) -> FloatArray:
    """How much a step's free strain has crept ``t_s`` after it (%): 100·a·Σ(1 − e^(−t/τ_i)) with the
    modes of ``[plant.creep]`` (τ_i log-spaced, a = γ·log₁₀(τ_max/τ_min)/(n − 1)); vectorised over γ,
    τ_min and τ_max."""
    g = np.atleast_1d(np.asarray(gamma, dtype=float))
    tmin = np.atleast_1d(np.asarray(tau_min_s, dtype=float))
    tmax = np.atleast_1d(np.asarray(tau_max_s, dtype=float))
    k = np.arange(n) / (n - 1)
    taus = np.exp(np.log(tmin)[:, None] + k[None, :] * (np.log(tmax) - np.log(tmin))[:, None])
    a = g * np.log10(tmax / tmin) / (n - 1)
    return np.asarray(100.0 * a * np.sum(1.0 - np.exp(-t_s / taus), axis=1), dtype=float)


def derived_of(name: str, twin: Twin) -> dict[str, float]:
    """The identifiable quantity behind an effect's parameters, where they are not one: the slew rate
    I_max / C (only it shows), the remanence of an initial state (the memory, whichever path left it),
    how far creep goes in the first ``CREEP_AFTER_S`` after a step (the split into γ and the time
    constants trades off against the longest, which the fit holds)."""
    section = getattr(twin.config, name)
    if name == "amplifier_slew":
        return {"slew_v_per_s": float(section.slew_v_per_s)}
    if name == "creep":
        c = section
        return {
            "creep_1s_pct": float(creep_after_pct(c.gamma_per_decade, c.tau_min_s, c.tau_max_s, c.n_modes)[0])
        }
    if name == "initial_state":
        return {"remanence_um": remanence_um(twin)}
    return {}


def remanence_um(twin: Twin) -> float:
    """The displacement the ``initial_state`` memory leaves at rest, against the virgin stack (µm): the
    identifiable part of the memory (Bouc–Wen remembers one number, whatever the path)."""
    from sim_backends.effects import without_effects
    from sim_backends.plant import Plant

    t = np.array([0.0, twin.config.internal_step_s])
    u = np.zeros(2)
    on = Plant(twin.config, twin.base_dir).simulate(t, u)["x_um"][0]
    off = Plant(without_effects(twin.config, ["initial_state"]), twin.base_dir).simulate(t, u)["x_um"][0]
    return float(on - off)
