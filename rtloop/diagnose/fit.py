"""Fitting the twin to the fitting part of the data: its own parameters (calibration) and a candidate
effect's parameters, by variable projection.

Every evaluation of a parameter set runs the design kernel (:mod:`rtloop.diagnose.design`) once and solves
the parameters the reading is linear in — the hysteresis weights (Bouc–Wen d, d₂, α·d; CRPI cumulative
weights W ≥ ε, as ``rtloop identify`` keeps them for the inverse), the effect's linear parameter if it has
one, the zero — by bounded least squares (:func:`rtloop.identify.lsq.bounded_lsq`) on decimated fitting
rows. Only the effect's other parameters (one to three, bounded, in the unit space of its
``sim_backends.effects.FitParam``) are searched: a coarse grid, then a bounded local search (Brent in one
dimension, Nelder–Mead in more), first on the fitting rows of the first ``SEARCH_SHARE`` of each recording
(the kernel stops after its last row, so this halves the cost) and on the twin stepping ``SEARCH_COARSE``
times its internal step (half the cost again; the rows' reading shifted by what that twin misses of the
fine one at the base, so the discretisation is nobody's to absorb), then polished on all of them on the
fine twin. The effects of ``FINE_SEARCH`` are searched on the fine twin, and so is every candidate beside
one of ``FINE_BESIDE``. From a chain's second round on, a candidate's search is one local search from where
its fit of the round before ended (:class:`Warm`), not the grid's.

A Bouc–Wen twin's loop shape β, γ is refitted by Gauss–Newton (shape columns ∂h/∂β, ∂h/∂γ in the design,
:func:`converge_shape`) in calibration, and to first order inside every candidate evaluation (the shape
columns are in its least squares), converged again for the candidate's final fit: so an effect that
calibration alone partly absorbed by bending the loop gets the loop back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from rtloop.diagnose.dataset import SEARCH_COARSE, Dataset
from rtloop.diagnose.derived import derived_of
from rtloop.diagnose.design import Layout, TwinDesign, config_of, linear_bounds, model_of
from rtloop.diagnose.memo import SOLVED
from rtloop.diagnose.search import Residual, polish, search_unit, sse_of
from rtloop.diagnose.twin import Twin
from rtloop.identify.lsq import bounded_lsq
from sim_backends.config import BoucWenParams, PlantConfig
from sim_backends.effects import EFFECTS, Effect, FitParam, with_effect

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SHAPE_EDGE = 0.95
SHAPE_SETTLED = 1e-5


# ===================================================================================== solving
@dataclass
class Solution:
    """θ of one evaluation, its fitting-row residual (µm) and error (sum of squares, µm²), the layout."""

    theta: FloatArray
    sse: float
    n_rows: int
    layout: Layout
    residual: FloatArray

    def copy(self) -> Solution:
        """The same solution in arrays of its own."""
        return Solution(self.theta.copy(), self.sse, self.n_rows, self.layout, self.residual.copy())


def _eps(data: Dataset) -> float:
    """The smallest cumulative CRPI weight (µm/V), as ``rtloop identify`` bounds it."""
    u = np.concatenate([tr.u_v for tr in data.traces])
    x = np.concatenate([tr.x_um for tr in data.traces])
    return 1e-4 * (float(np.ptp(x)) or 1.0) / (float(np.ptp(u)) or 1.0)


def solve(
    data: Dataset,
    config: PlantConfig,
    model: Any,
    linear_effects: Sequence[str] = (),
    search: bool = False,
    shape: bool = False,
    coarse: bool = False,
    shift: FloatArray | None = None,
) -> Solution:
    """The least-squares θ of ``config`` (hysteresis reference ``model``) on the fitting rows (the search
    rows with ``search``); ``shape``: with the Bouc–Wen shape columns (a first-order re-fit of β, γ);
    ``coarse``: the twin stepping ``SEARCH_COARSE`` times its internal step (:meth:`Dataset.coarse`);
    ``shift``: added to the recorded reading of the rows, in their order (µm). With a recorded load and no
    load branch in the hysteresis, the stack's compliance 1/k_s is solved too."""
    root = data
    if coarse:
        data = root.coarse(config.internal_step_s)
        # not validated: a resonance's rule of steps per period is the fine twin's; its own search stays
        # fine (FINE_SEARCH), and beside one the shift takes up what the coarse mode misses (FINE_BESIDE)
        config = config.model_copy(update={"internal_step_s": SEARCH_COARSE * config.internal_step_s})
    load_path = data.has_load and (model is None or model.h2 is None)
    td = TwinDesign(config, model, linear_effects, shape, load_path)
    key: tuple[Any, ...] = (
        search,
        shape,
        load_path,
        tuple(linear_effects),
        td.bank_key,
        td.post.packed.tobytes(),
    )
    key += (config.model_dump_json(), None if shift is None else shift.tobytes())
    sol: Solution | None = SOLVED.get(root, key)
    if sol is None:
        sol = _solve(data, td, search, shift)
        SOLVED.put(root, key, sol)
    return sol


def _solve(data: Dataset, td: TwinDesign, search: bool, shift: FloatArray | None = None) -> Solution:
    """:func:`solve` of the design ``td``, computed."""
    lay = td.layout
    blocks, targets = [], []
    rows_all = data.search_rows if search else data.fit_rows
    for tr, rep, rows in zip(data.traces, data.replays, rows_all, strict=True):
        if rows.size == 0:
            continue
        sig = td.signals(rep, rows)
        X = np.empty((rows.size, lay.n_theta))
        X[:, :-1] = sig[:, :-1]
        X[:, -1] = 1.0
        blocks.append(X)
        targets.append(tr.x_um[rows] - sig[:, -1])
    A = np.concatenate(blocks)
    b = np.concatenate(targets)
    if shift is not None:
        b = b + shift
    lo, hi = linear_bounds(lay)
    penalty = None
    if lay.family == "crpi":
        assert lay.model is not None
        n1 = lay.model.h1.n
        lo[: lay.knots * n1] = _eps(data)
        # as identify: a tiny penalty on successive differences of W pins operators the data never moves
        rows_p = []
        for blk in range(lay.knots):
            for i in range(1, n1):
                row = np.zeros(lay.n_theta)
                row[blk * n1 + i] = 1.0
                row[blk * n1 + i - 1] = -1.0
                rows_p.append(row)
        if rows_p:
            g1 = A[:, : lay.knots * n1]
            energy = float(np.einsum("ij,ij->", g1, g1)) / (lay.knots * n1)
            penalty = math.sqrt(1e-9 * energy) * np.asarray(rows_p)
    theta = bounded_lsq(A, b, lo, hi, penalty)
    r = A @ theta - b
    return Solution(theta, float(r @ r), int(b.size), lay, r)


def fitted_twin(base: Twin, config: PlantConfig, sol: Solution) -> Twin:
    """``base`` with the hysteresis, linear effect parameters and zero of ``sol`` applied to ``config``."""
    lay = sol.layout
    cfg = config_of(config, lay, sol.theta)
    model = model_of(lay, sol.theta[: lay.n_core]) if lay.model is not None else None
    return base.with_config(cfg, float(sol.theta[-1]), model)


# ===================================================================================== calibration
def calibrate(twin: Twin, data: Dataset) -> tuple[Twin, Solution]:
    """The twin with its own parameters refitted on the fitting part: the hysteresis weights and the zero
    (and, for Bouc–Wen, the loop shape β, γ/β); a CRPI model's output operator is re-linearised about the
    refitted weights until they settle (at most three passes)."""
    cfg = twin.config
    if twin.model is not None:
        ref = twin.model
        sol = solve(data, cfg, ref)
        passes = 1 if ref.output.is_identity else 3
        for _ in range(passes - 1):
            ref = model_of(sol.layout, sol.theta[: sol.layout.n_core])
            sol = solve(data, cfg, ref)
        return fitted_twin(twin, cfg, sol), sol
    c, sol = converge_shape(data, cfg)
    return fitted_twin(twin, c, sol), sol


def is_bouc_wen(config: PlantConfig) -> bool:
    return isinstance(config.hysteresis, BoucWenParams) and config.hysteresis.alpha > 0.0


def converge_shape(
    data: Dataset, config: PlantConfig, linear_effects: Sequence[str] = (), max_iter: int = 8
) -> tuple[PlantConfig, Solution]:
    """Gauss–Newton on a Bouc–Wen twin's loop shape β, γ (the other parameters re-solved each time):
    solve with the shape columns, step, halve the step while the error does not fall. Returns the
    configuration and its solution without shape columns (what ``config_of`` applies)."""
    sol = solve(data, config, None, linear_effects)
    if not is_bouc_wen(config):
        return config, sol
    cur = config
    for _ in range(max_iter):
        lin = solve(data, cur, None, linear_effects, shape=True)
        target = config_of(cur, lin.layout, lin.theta).hysteresis
        bw = cur.hysteresis
        assert isinstance(bw, BoucWenParams) and isinstance(target, BoucWenParams)
        db, dg = target.beta_per_v - bw.beta_per_v, target.gamma_per_v - bw.gamma_per_v
        lam = 1.0
        improved = False
        for _half in range(5):
            beta = min(max(bw.beta_per_v + lam * db, 0.2 * bw.beta_per_v), 5.0 * bw.beta_per_v, 10.0)
            # strictly inside |γ| ≤ β: the exact solution divides by β ± γ
            gamma = min(max(bw.gamma_per_v + lam * dg, -SHAPE_EDGE * beta), SHAPE_EDGE * beta)
            trial_bw = BoucWenParams.model_validate(
                {**bw.model_dump(), "beta_per_v": beta, "gamma_per_v": gamma}
            )
            trial = cur.model_copy(update={"hysteresis": trial_bw})
            ts = solve(data, trial, None, linear_effects)
            if ts.sse < sol.sse:
                improved = True
                break
            lam *= 0.5
        if not improved:
            break
        rel = max(abs(beta - bw.beta_per_v), abs(gamma - bw.gamma_per_v)) / bw.beta_per_v
        gain = (sol.sse - ts.sse) / max(sol.sse, 1e-300)
        cur, sol = trial, ts
        if rel < 1e-5 or gain < SHAPE_SETTLED:  # the error no longer moves: a further step buys nothing
            break
    return cur, sol


# ===================================================================================== candidates
@dataclass
class CandidateFit:
    """An effect fitted on top of a base twin: the twin it makes, its fitted effect parameters, how many
    it fitted, and its fitting-row error."""

    effect: str
    twin: Twin
    params: dict[str, float]
    n_params: int
    sse: float
    basis: str = "calibrated"
    derived: dict[str, float] = field(default_factory=dict)
    promising: bool = True
    """Whether its search came down to the polish's gate (see :func:`fit_effect`)."""
    seconds: float = 0.0
    """The wall time of its fit and score as a task (s; 0 when not timed): the next round's order."""

    @property
    def warm(self) -> Warm:
        """Where the next round starts this effect's search, and how long its task took."""
        return Warm(dict(self.params), self.promising, self.seconds)


@dataclass(frozen=True)
class Warm:
    """An effect's fit of the round before (its parameters in their units, whether its search came down to
    the gate): the next round's search of it starts there (:func:`fit_effect`); and its task's wall time
    (s), by which the next round dispatches its tasks (:func:`rtloop.diagnose.tasks.candidate_round`)."""

    params: dict[str, float]
    promising: bool
    seconds: float = 0.0


def fit_params(e: Effect, config: PlantConfig, data: Dataset) -> list[FitParam]:
    """The parameters a fit of ``e`` searches on ``data`` (the linear one is solved; one its twin's
    hysteresis family cannot tell apart is held): a drive-relative voltage bounded by the recorded drive
    (:meth:`FitParam.for_drive`) within the amplifier's rails."""
    lo, hi = data.drive_range_v
    amp = config.amplifier
    rails = sorted((amp.u_min_v, amp.u_max_v))
    kind = config.hysteresis.kind
    out = []
    for f in e.fit:
        if f.linear or (f.families is not None and kind not in f.families):
            continue
        g = f.for_drive(lo, hi)
        if f.drive_relative:
            g = FitParam(g.name, max(g.lo, rails[0]), min(g.hi, rails[1]), g.log, g.linear, False, g.families)
        out.append(g)
    return out


Slot = tuple[str, FitParam]
"""One searched parameter: the effect it belongs to and its (data-bounded) fit parameter."""


def configured(base: PlantConfig, slots: Sequence[Slot], v: FloatArray) -> PlantConfig:
    """``base`` with each slot's effect switched on and its parameter at the unit coordinate ``v``; a
    linear parameter of an effect is a placeholder inside its bounds (its column's coefficient is solved)."""
    cfg = base
    names = list(dict.fromkeys(n for n, _ in slots))
    for name in names:
        values: dict[str, float] = {
            f.name: f.from_unit(float(x)) for (n, f), x in zip(slots, v, strict=True) if n == name
        }
        for f in EFFECTS[name].fit:
            if f.linear:
                values[f.name] = f.lo if f.lo > 0 else 0.5 * (f.lo + f.hi)
        cfg = with_effect(cfg, name, values)
    return cfg


def unit_coordinates(config: PlantConfig, slots: Sequence[Slot]) -> FloatArray:
    """The unit coordinates of ``config``'s values of ``slots`` (clipped to the box)."""
    return np.array([_unit(f, float(getattr(getattr(config, n), f.name))) for n, f in slots])


def _unit(f: FitParam, value: float) -> float:
    return min(max(f.to_unit(value), 0.0), 1.0)


def linear_effects_of(names: Sequence[str]) -> list[str]:
    return [n for n in names if any(f.linear for f in EFFECTS[n].fit)]


def fit_effect(
    name: str, base: Twin, data: Dataset, refit: Sequence[str] = (), warm: Warm | None = None
) -> CandidateFit:
    """Effect ``name`` added to ``base`` (its own parameters re-solved each time), fitted on the fitting
    part: its nonlinear parameters searched (a ``polish_only`` one held meanwhile), the linear one solved.
    ``refit``: effects already in ``base`` (chosen before) refitted jointly with it: the candidate is
    searched with theirs held, then all of them are polished together and every linear parameter is
    solved. With ``refit`` or a ``polish_only`` parameter, its search's point is polished only jointly,
    not alone first (why: a resonance beside creep spent 20 of its 75 solves, about 6 s of a 25 s round,
    on a polish the joint one then redid).

    A Bouc–Wen twin's loop shape is converged after the search; when that moves β or γ by
    ``SHAPE_MOVED`` of β or more (a calibration that bent the loop to absorb the effect) and the candidate
    lowers the fitting error by at least ``REPOLISH_GAIN`` (one that explains little is not worth it), the
    parameters are polished again on the new shape, which is converged once more. A candidate whose search
    takes less than ``POLISH_GAIN`` of the base's search-row error above the noise is scored as searched,
    unpolished: a polish refines a minimum, it does not find one that explains much more.

    ``warm``: the same effect's fit of the round before. The search is one local search from it instead of
    the grid's, since an effect added beside one more keeps its basin (a resonance beside creep: 1.62 kHz
    alone, 1.61 kHz beside it); only when a fit that came down to the gate before no longer does (its basin
    took up the effect now chosen) is the grid searched afresh."""
    e = EFFECTS[name]
    own_all: list[Slot] = [(name, f) for f in fit_params(e, base.config, data)]
    own = [s for s in own_all if not s[1].polish_only]
    extra = [s for s in own_all if s[1].polish_only]
    held: list[Slot] = [(n, f) for n in refit for f in fit_params(EFFECTS[n], base.config, data)]
    linear = linear_effects_of([*refit, name])
    bouc_wen = is_bouc_wen(base.config)
    shape_of = base.config

    coarse = searched_coarse(name, base.config)
    base_lin = linear_effects_of(refit)
    base_search = solve(data, base.config, base.model, base_lin, search=True, shape=bouc_wen)
    # the search runs on the coarse twin, with the search rows' reading shifted by how far the coarse base
    # reads from the fine one: the discretisation's own error is not the candidate's to absorb (a shift
    # of the residual instead would be taken up by the linear columns the candidate brings, a drift's)
    shift = None
    if coarse:
        rc = solve(data, base.config, base.model, base_lin, search=True, shape=bouc_wen, coarse=True).residual
        shift = rc - base_search.residual  # r = prediction − reading
        base_search = solve(
            data, base.config, base.model, base_lin, search=True, shape=bouc_wen, coarse=True, shift=shift
        )

    def residual(slots: Sequence[Slot], fixed: PlantConfig) -> Residual:
        def fun(v: FloatArray, search: bool) -> FloatArray | None:
            try:
                cfg = configured(fixed.model_copy(update={"hysteresis": shape_of.hysteresis}), slots, v)
            except (ValidationError, ValueError):
                return None
            if search and coarse:
                sol = solve(
                    data, cfg, base.model, linear, search=True, shape=bouc_wen, coarse=True, shift=shift
                )
                return sol.residual
            return solve(data, cfg, base.model, linear, search=search, shape=bouc_wen).residual

        return fun

    gate = base_search.sse - POLISH_GAIN * max(base_search.sse - base_search.n_rows * data.floor_mse, 0.0)
    own_fun = residual(own, base.config)
    # promising: judged where the search ended, not where the polish took it (the polish works on all
    # fitting rows, so a parameter the search rows confound with a held one may move off their minimum)
    axes = [f for _, f in own]
    start = None if warm is None else np.array([_unit(f, warm.params[f.name]) for f in axes])
    joint = bool(held or extra)
    best, promising = search_unit(own_fun, axes, gate=gate, start=start, polish_it=not joint)
    if warm is not None and warm.promising and not promising:
        best, promising = search_unit(own_fun, axes, gate=gate, polish_it=not joint)
    slots = own + extra + held
    x = np.r_[best, unit_coordinates(base.config, extra + held)]
    if joint and promising:
        fun = residual(slots, base.config)
        x = polish(fun, sse_of(fun), x)
    cfg = configured(base.config, slots, x)
    if not promising:  # scored as it is: converging the loop shape for it would buy nothing
        sol = solve(data, cfg, base.model, linear)
    elif bouc_wen:
        cfg, sol = converge_shape(data, cfg, linear)
        base_sse = solve(data, base.config, base.model, linear_effects_of(refit)).sse
        helps = sol.sse < (1.0 - REPOLISH_GAIN) * base_sse  # only a candidate that explains much is worth it
        if helps and config_shift(shape_of.hysteresis, cfg.hysteresis) >= SHAPE_MOVED:
            shape_of = cfg
            fun = residual(slots, base.config)
            x = polish(fun, sse_of(fun), x)
            cfg, sol = converge_shape(data, configured(cfg, slots, x), linear)
    else:
        sol = solve(data, cfg, base.model, linear)
    tw = fitted_twin(base, cfg, sol)
    section = getattr(tw.config, name)
    params = {f.name: float(getattr(section, f.name)) for f in e.fit}
    n_params = len(own_all) + len(linear_effects_of([name]))
    return CandidateFit(
        name, tw, params, n_params, sol.sse, derived=derived_of(name, tw), promising=promising
    )


def refit_effects(base: Twin, names: Sequence[str], data: Dataset) -> tuple[Twin, float]:
    """``base`` with its effects ``names`` refitted jointly from where they are (their searched
    parameters polished together, every linear one and the twin's own solved, a Bouc–Wen loop shape
    converged): a chain's effects before the next round, so that a candidate is not credited with what
    completing their fit achieves. Returns the twin and its fitting-row error (µm²).

    For a Bouc–Wen twin the polish and the shape's convergence alternate, up to ``REFIT_PASSES`` times,
    while a pass lowers the error by ``REFIT_GAIN`` or more, the first pass against the error it started
    from: the polish holds the loop shape, and a delay polished on the shape calibration left stops short
    of the one the converged shape wants (amplifier slew + sensor delay: 1.48 ms against 1.54, and a
    resonance then named for the rest). A first pass that lowers it by less finds the effects complete:
    on 22 refits of the pairs' self-test (seeds 5000–5001), none of the 19 second passes after such a
    first pass lowered the error by ``REFIT_GAIN`` (at most 0.17 %), and they took 39 % of the refits'
    time."""
    slots: list[Slot] = [(n, f) for n in names for f in fit_params(EFFECTS[n], base.config, data)]
    linear = linear_effects_of(names)
    bouc_wen = is_bouc_wen(base.config)

    def residual_on(shape: PlantConfig) -> Residual:
        def fun(v: FloatArray, search: bool) -> FloatArray | None:
            try:
                cfg = configured(shape, slots, v)
            except (ValidationError, ValueError):
                return None
            return solve(data, cfg, base.model, linear, search=search, shape=bouc_wen).residual

        return fun

    x = unit_coordinates(base.config, slots) if slots else np.zeros(0)
    cur, best = base.config, None
    before = sse_of(residual_on(cur))(x, False) if slots else math.inf
    for _ in range(REFIT_PASSES if bouc_wen and slots else 1):
        fun = residual_on(cur)
        x = polish(fun, sse_of(fun), x) if slots else x
        cfg = configured(cur, slots, x)
        if bouc_wen:
            cfg, sol = converge_shape(data, cfg, linear)
        else:
            sol = solve(data, cfg, base.model, linear)
        if best is None or sol.sse < best[1].sse:
            best = (cfg, sol)
        if not sol.sse < (1.0 - REFIT_GAIN) * before:
            break
        before, cur = sol.sse, cfg
    assert best is not None
    return fitted_twin(base, best[0], best[1]), best[1].sse


REFIT_PASSES = 4
REFIT_GAIN = 0.01


SHAPE_MOVED = 0.02
REPOLISH_GAIN = 0.2
POLISH_GAIN = 0.1
FINE_SEARCH = frozenset({"resonance", "load_coupling"})
"""Effects searched on the fine twin. A mode up to 7 kHz has under 4 coarse steps per period, and a lightly
damped one is a basin narrower than the grid's step, which the coarse twin's slightly other landscape
sends the local searches out of (a 1.6 kHz mode of Q 11 missed). The hysteresis sees a replayed load one
internal step late (see ``rtloop.diagnose.kernels``), which the coarse twin doubles and the load
coupling's threshold would take up."""
FINE_BESIDE = frozenset({"load_coupling"})
"""Effects beside which every candidate is searched on the fine twin (its late load is in every row). A
candidate beside a resonance is searched on the coarse twin: the shift takes up what that twin misses of
the mode, and the candidate's own part (a creep, a delay) changes little between the two steps."""


def searched_coarse(name: str, config: PlantConfig) -> bool:
    """Whether candidate ``name`` is searched on the coarse twin beside the effects ``config`` holds."""
    return name not in FINE_SEARCH and not FINE_BESIDE.intersection(config.enabled_effects())


def config_shift(a: object, b: object) -> float:
    """The largest relative change of Bouc–Wen's β or γ (against β) from ``a`` to ``b``; 0 otherwise."""
    if not (isinstance(a, BoucWenParams) and isinstance(b, BoucWenParams)):
        return 0.0
    return max(abs(a.beta_per_v - b.beta_per_v), abs(a.gamma_per_v - b.gamma_per_v)) / a.beta_per_v


def fit_gain_offset(as_configured: Twin, data: Dataset, predictions: list[FloatArray]) -> CandidateFit:
    """``sensor_gain_offset`` on the twin *as configured* (its own parameters held): x = (1 + g)·x_twin + o
    is linear in (1 + g, o), solved within the registry's bounds on the fitting rows."""
    e = EFFECTS["sensor_gain_offset"]
    fg, fo = (next(f for f in e.fit if f.name == n) for n in ("gain_error", "offset_um"))
    A = np.concatenate(
        [np.column_stack([p[r], np.ones(r.size)]) for p, r in zip(predictions, data.fit_rows, strict=True)]
    )
    b = np.concatenate([tr.x_um[r] for tr, r in zip(data.traces, data.fit_rows, strict=True)])
    theta = bounded_lsq(A, b, np.array([1.0 + fg.lo, fo.lo]), np.array([1.0 + fg.hi, fo.hi]))
    g, o = float(theta[0] - 1.0), float(theta[1])
    cfg = with_effect(as_configured.config, "sensor_gain_offset", {"gain_error": g, "offset_um": o})
    # (1 + g)·(x + zero) + o: the sensor takes g and o, the twin's own zero scales with the gain
    tw = as_configured.with_config(cfg, (1.0 + g) * as_configured.zero_um, as_configured.model)
    r = A @ theta - b
    return CandidateFit(
        "sensor_gain_offset", tw, {"gain_error": g, "offset_um": o}, 2, float(r @ r), basis="as_configured"
    )


# ===================================================================================== scoring
@dataclass
class Scored:
    """A twin's residual (prediction − reading, µm) over every sample of every recording, and its
    held-out figures: the MSE (µm²) and per held-out chunk its MSE and its number of samples."""

    residuals: list[FloatArray]
    predictions: list[FloatArray]
    heldout_mse: float
    chunk_mse: FloatArray
    chunk_n: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def heldout_rmse_um(self) -> float:
        """Held-out RMSE (µm)."""
        return math.sqrt(self.heldout_mse)


def score(twin: Twin, data: Dataset) -> Scored:
    """The twin's held-out error through the plant's own simulation (:meth:`Twin.predict`)."""
    preds = [twin.predict(rep) for rep in data.replays]
    res = [p - tr.x_um for p, tr in zip(preds, data.traces, strict=True)]
    return scored(res, preds, data)


def scored(res: list[FloatArray], preds: list[FloatArray], data: Dataset) -> Scored:
    """The held-out figures of residuals ``res`` (µm) with their ``preds``."""
    sq = np.concatenate([r[s.held] ** 2 for r, s in zip(res, data.splits, strict=True)])
    chunks, sizes = [], []
    for r, s in zip(res, data.splits, strict=True):
        ids = s.chunk[s.held]
        e2 = r[s.held] ** 2
        _, inv = np.unique(ids, return_inverse=True)
        sums = np.bincount(inv, weights=e2)
        counts = np.bincount(inv)
        chunks.append(sums / counts)
        sizes.append(counts.astype(float))
    return Scored(
        res,
        preds,
        float(np.mean(sq)) if sq.size else math.nan,
        np.concatenate(chunks),
        np.concatenate(sizes),
    )
