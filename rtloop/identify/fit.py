"""Identification of the CRPI family from measured traces: (11), (12), SDBP / L-BFGS for Λ.

Stages:

1. thresholds by (11) (:func:`rtloop.identify.thresholds.thresholds`);
2. the weights by bounded least squares (12). The H1 weights are solved for in cumulative form
   W_i = Σ_{j≤i} w_j, so that "every W_i > 0" — the condition for the inverse (27)–(29) to exist — is a
   simple lower bound. For the rate-dependent weights w = b + k·u̇ + q·|u̇| (3, extended) the unknowns are
   W_i at three knots of the (symmetric) rate range, −R, 0 and R, with hat functions between them (W is
   piecewise linear in the rate with its knot at 0, so positive at the knots means positive on the whole
   range); the load branch H2 (8) and the offset are unbounded;
3. the asymmetric output operator S (:mod:`rtloop.hysteresis.output`) by bounded nonlinear least squares
   (trust-region reflective, analytic Jacobian) jointly with the weights, on a decimated subset of the
   rows, started from stage 2;
4. for the CRPI model, Λ (9) trained on the residual of stage 3 (L-BFGS by default, or SDBP).

Every trace is simulated from its own start (operators virgin at the first sample, or, with
``initial_state = "auto"``, from the memory of an earlier drive searched for each recording:
:func:`rtloop.identify.memory.search_initial_state`) and only the samples inside the window enter the
objective.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rtloop.errors import BadInputError
from rtloop.hysteresis import kernels as K
from rtloop.hysteresis.coupling import CouplingNetwork
from rtloop.hysteresis.model import MODEL_KINDS, HysteresisModel, ModelKind
from rtloop.hysteresis.output import DeadZoneOutput
from rtloop.hysteresis.pi import RateDependentPI
from rtloop.identify.checks import (
    Masks,
    Progress,
    Steps,
    check_excitation,
    check_options,
    resolve_window,
    rows_mask,
)
from rtloop.identify.lsq import bounded_lsq
from rtloop.identify.network import TrainMethod, train_coupling
from rtloop.identify.thresholds import thresholds
from rtloop.metrics import ErrorFigures, error_figures
from rtloop.telemetry.tables import Trace

FloatArray = NDArray[np.float64]
Window = tuple[float, float]


@dataclass
class FitOptions:
    """Identification settings. ``kind`` None chooses the model that serves the data best."""

    kind: ModelKind | None = None
    n_operators: int = 24
    n_load_operators: int = 8
    deadzones: int = 6
    rate_tau_s: float = 5e-4
    hidden: int = 8
    network_method: TrainMethod = "lbfgs"
    network_iterations: int = 400
    seed: int = 0
    input_delay_s: float | None = 0.0  # None: searched (see ``search_delay``)
    max_delay_s: float = 2e-3
    max_refine_rows: int = 10_000
    max_network_rows: int = 8_000
    initial_state: Literal["off", "auto"] = "off"  # auto: each recording's memory searched
    initial_turns_v: Sequence[tuple[float, float] | None] | None = None  # per recording; None: virgin
    # the lower bound of the cumulative weights W_i (each branch's slope after a reversal, µm/V) as a
    # fraction of the record's mean slope ptp(x)/ptp(u): 1e-4 only keeps the inverse (27)–(29) defined;
    # a larger one (commissioning: 0.25) keeps it well conditioned where the record hardly moves an
    # operator (no plateau whose inverse jumps volts for a nanometre). Not in the paper.
    min_slope_fraction: float = 1e-4


@dataclass
class FitResult:
    """The identified model, its in-window fit figures, the data it was fitted on, the model choice."""

    model: HysteresisModel
    metrics: ErrorFigures
    data: list[dict[str, Any]]
    options: FitOptions
    seconds: float
    selection: dict[str, Any] | None = None
    stages: dict[str, float] = field(default_factory=dict)
    window: Window | None = None  # the fit window with open ends resolved to the data's extent (s)

    @property
    def initial_turns_v(self) -> list[tuple[float, float] | None]:
        """Per recording, the memory its stack started from (first, last turning point, V; None: virgin)."""
        turns = self.options.initial_turns_v
        return list(turns) if turns is not None else [None] * len(self.data)


@dataclass
class _Design:
    """One trace's window rows (sample indices), centred inputs and lagged rates."""

    trace: Trace
    rows: NDArray[np.int64]
    v: FloatArray  # u − u0 over the whole trace
    rate_u: FloatArray  # lagged filtered rate at the window rows
    u: FloatArray
    f: FloatArray
    x: FloatArray
    fv: FloatArray | None = None  # F − F0 over the whole trace
    rate_f: FloatArray | None = None
    y0: FloatArray | None = None  # H1's operators at the first sample (None: virgin)


def _lagged(t: FloatArray, x: FloatArray, tau: float) -> FloatArray:
    return K.lagged_rates(np.ascontiguousarray(t), np.ascontiguousarray(x), tau)


def _rate_range(values: list[FloatArray]) -> tuple[float, float]:
    """The symmetric rate range (−R, R) the weights are identified on: 5 % beyond the largest |rate| seen."""
    big = max(float(np.max(np.abs(v))) for v in values)
    R = 1.05 * big if big > 0 else 1.0
    return (-R, R)


def _hat_basis(rate: FloatArray, R: float) -> FloatArray:
    """Hat functions of the rate at the knots −R, 0, R (columns), rate clamped to [−R, R]."""
    x = np.clip(rate, -R, R) / R
    return np.column_stack([np.maximum(-x, 0.0), 1.0 - np.abs(x), np.maximum(x, 0.0)])


def _decimate(n: int, most: int) -> NDArray[np.intp]:
    step = max(1, int(np.ceil(n / most)))
    return np.arange(0, n, step)


class _Problem:
    """The stacked regression of every trace's window rows for one model structure.

    One preallocated design matrix A = [G1 | G2] (rows: every trace's window samples): G1 the H1
    regressors in cumulative-weight form (split at the rate-range ends for rate-dependent kinds), G2 the
    offset column and, for crpi, the H2 regressors. Built by numba kernels without temporaries, since at
    10⁶ samples every copy costs a noticeable fraction of a second.
    """

    def __init__(
        self,
        designs: list[_Design],
        kind: ModelKind,
        r1: FloatArray,
        r2: FloatArray | None,
        ud_range: tuple[float, float],
        fd_range: tuple[float, float],
    ) -> None:
        self.kind = kind
        self.ud_lo, self.ud_hi = ud_range
        self.fd_lo, self.fd_hi = fd_range
        self.fd_scale = max(abs(self.fd_lo), abs(self.fd_hi), 1e-12)
        self.n1 = r1.size
        self.n_knots = 1 if kind == "pi" else 3
        self.p1 = self.n1 * self.n_knots
        n2 = r2.size if (kind == "crpi" and r2 is not None) else 0
        self.p2 = 1 + 3 * n2
        n_rows = sum(d.rows.size for d in designs)
        self.A = np.zeros((n_rows, self.p1 + self.p2))
        at = 0
        for d in designs:
            block = self.A[at : at + d.rows.size]
            basis = np.ones((d.rows.size, 1)) if kind == "pi" else _hat_basis(d.rate_u, self.ud_hi)
            y0 = d.y0 if d.y0 is not None else np.zeros(r1.size)
            K.cumulative_design(r1, d.v, d.rows, basis, block, 0, y0)
            block[:, self.p1] = 1.0
            if n2:
                assert r2 is not None and d.fv is not None and d.rate_f is not None
                fd = np.clip(d.rate_f, self.fd_lo, self.fd_hi) / self.fd_scale
                K.product_design(r2, d.fv, d.rows, np.column_stack([fd, np.abs(fd)]), block, self.p1 + 1)
            at += d.rows.size
        self.G1 = self.A[:, : self.p1]
        self.G2 = self.A[:, self.p1 :]
        self.x = np.concatenate([d.x for d in designs])
        self.u = np.concatenate([d.u for d in designs])
        self.f = np.concatenate([d.f for d in designs])

    def min_slope(self, fraction: float = 1e-4) -> float:
        """The lower bound on the cumulative weights: the smallest slope (µm/V) the inverse divides by,
        ``fraction`` of the record's mean slope (see ``FitOptions.min_slope_fraction``)."""
        return fraction * (float(np.ptp(self.x)) or 1.0) / (float(np.ptp(self.u)) or 1.0)

    def linear(self, eps: float, target: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Stage 2: bounded least squares (12) with S = identity, fitting ``target`` (µm)."""
        A = self.A
        lower = np.r_[np.full(self.p1, eps), np.full(self.p2, -np.inf)]
        upper = np.full(self.p1 + self.p2, np.inf)
        # A tiny penalty on successive differences of W pins the weights of operators the data never
        # moves (their columns are zero) to their neighbours instead of leaving them arbitrary.
        blocks = self.n_knots
        rows = []
        for blk in range(blocks):
            for i in range(1, self.n1):
                row = np.zeros(self.p1 + self.p2)
                row[blk * self.n1 + i] = 1.0
                row[blk * self.n1 + i - 1] = -1.0
                rows.append(row)
        penalty = None
        if rows:
            energy = float(np.einsum("ij,ij->", self.G1, self.G1)) / self.p1  # mean column energy
            penalty = np.sqrt(1e-9 * energy) * np.asarray(rows)
        theta = bounded_lsq(A, target, lower, upper, penalty)
        return theta[: self.p1], theta[self.p1 :]

    def refine(
        self,
        theta1: FloatArray,
        theta2: FloatArray,
        deadzones: int,
        eps: float,
        most_rows: int,
        target: FloatArray,
    ) -> tuple[FloatArray, DeadZoneOutput, FloatArray]:
        """Stage 3: S jointly with the weights by bounded nonlinear least squares."""
        h_all = self.G1 @ theta1
        beta = np.linspace(float(np.min(h_all)), float(np.max(h_all)), deadzones + 2)[1:-1]
        beta = beta[np.abs(beta) > 1e-9 * (np.ptp(h_all) or 1.0)]
        if beta.size == 0:
            return theta1, DeadZoneOutput.identity(), theta2
        M = beta.size
        j0 = int(np.searchsorted(beta, 0.0, side="right"))  # the segment holding 0+: its slope is fixed at 1
        free = np.array([j for j in range(M + 1) if j != j0])
        rows = _decimate(self.x.size, most_rows)
        G1, G2, x = self.G1[rows], self.G2[rows], target[rows]
        p1 = self.p1

        def unpack(th: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
            sig = np.ones(M + 1)
            sig[free] = th[p1 : p1 + M]
            return th[:p1], sig, th[p1 + M :]

        def fun(th: FloatArray) -> FloatArray:
            t1, sig, t2 = unpack(th)
            h = G1 @ t1
            return np.asarray(DeadZoneOutput(beta, sig).basis(h) @ sig + G2 @ t2 - x)

        def jac(th: FloatArray) -> FloatArray:
            t1, sig, _ = unpack(th)
            h = G1 @ t1
            phi = DeadZoneOutput(beta, sig).basis(h)
            slope = sig[np.searchsorted(beta, h, side="right")]
            return np.hstack([slope[:, None] * G1, phi[:, free], G2])

        lower = np.r_[np.full(p1, eps), np.full(M, 0.05), np.full(self.p2, -np.inf)]
        upper = np.r_[np.full(p1, np.inf), np.full(M, 20.0), np.full(self.p2, np.inf)]
        th = np.clip(np.r_[theta1, np.ones(M), theta2], lower, upper)
        cost = float(np.sum(fun(th) ** 2))
        # Projected Gauss–Newton: each step is a bounded linear least-squares problem in the full
        # parameter vector (S is piecewise linear, so the linearisation is exact within a segment);
        # halve the step while it does not lower the cost.
        for _ in range(40):
            J = jac(th)
            target = J @ th - fun(th)
            proposal = bounded_lsq(J, target, lower, upper)
            step = proposal - th
            improved = False
            for _half in range(12):
                cand = th + step
                c = float(np.sum(fun(cand) ** 2))
                if c < cost:
                    improved = True
                    break
                step *= 0.5
            if not improved:
                break
            rel = (cost - c) / max(cost, 1e-300)
            th, cost = cand, c
            if rel < 1e-9:
                break
        t1, sig, t2 = unpack(th)
        return t1, DeadZoneOutput(beta, sig), t2

    def predict(self, theta1: FloatArray, S: DeadZoneOutput, theta2: FloatArray) -> FloatArray:
        """S(H1) + H2 + offset on every row (µm)."""
        h = self.G1 @ theta1
        return np.asarray(S.basis(h) @ S.slopes + self.G2 @ theta2)


def _h1_from_theta(
    theta1: FloatArray,
    kind: ModelKind,
    r1: FloatArray,
    center: float,
    tau: float,
    ud: tuple[float, float],
) -> RateDependentPI:
    """H1 from the solved cumulative weights: W at one knot (pi) or at −R, 0, R (P, M, Q)."""
    n = r1.size
    if kind == "pi":
        W = theta1
        b = np.r_[W[0], np.diff(W)]
        return RateDependentPI(r1, b, np.zeros(n), center, tau, ud)
    P, M, Q = theta1[:n], theta1[n : 2 * n], theta1[2 * n :]
    R = ud[1]
    # W(ρ) = M + (Q − P)/(2R)·ρ + ((P + Q)/2 − M)/R·|ρ|: equal to P, M, Q at −R, 0, R
    Bc, Kc, Qc = M, (Q - P) / (2.0 * R), (0.5 * (P + Q) - M) / R

    def diff(c: FloatArray) -> FloatArray:
        return np.r_[c[0], np.diff(c)]

    return RateDependentPI(r1, diff(Bc), diff(Kc), center, tau, ud, diff(Qc))


def _prepare(
    traces: list[Trace], window: Window | None, opts: FitOptions, kind: ModelKind, masks: Masks = None
) -> tuple[
    list[_Design], FloatArray, float, FloatArray | None, float, tuple[float, float], tuple[float, float]
]:
    u0 = float(traces[0].u_v[0])
    all_u = np.concatenate([tr.u_v for tr in traces])
    r1 = thresholds(all_u, opts.n_operators, u0)
    r2: FloatArray | None = None
    f0 = 0.0
    if kind == "crpi":
        f0 = float(traces[0].load()[0])
        r2 = thresholds(np.concatenate([tr.load() for tr in traces]), opts.n_load_operators, f0)
    designs: list[_Design] = []
    rates_u, rates_f = [], []
    delay = opts.input_delay_s or 0.0
    if delay > 0.0:
        traces = [_delayed_trace(tr, delay) for tr in traces]
    for i, tr in enumerate(traces):
        rows = np.flatnonzero(rows_mask(tr, i, window, masks)).astype(np.int64)
        ru = _lagged(tr.t_s, tr.u_v, opts.rate_tau_s)
        rates_u.append(ru)
        d = _Design(
            tr,
            rows,
            np.ascontiguousarray(tr.u_v - u0),
            ru[rows],
            tr.u_v[rows],
            tr.load()[rows],
            tr.x_um[rows],
        )
        if kind == "crpi":
            rf = _lagged(tr.t_s, tr.load(), opts.rate_tau_s)
            rates_f.append(rf)
            d.fv, d.rate_f = np.ascontiguousarray(tr.load() - f0), rf[rows]
        turns = opts.initial_turns_v[i] if opts.initial_turns_v is not None else None
        if turns is not None:
            d.y0 = K.play_memory(r1, turns[0] - u0, turns[1] - u0)
        designs.append(d)
    ud = _rate_range(rates_u)
    fd = _rate_range(rates_f) if rates_f else (0.0, 0.0)
    return designs, r1, u0, r2, f0, ud, fd


def _delayed_trace(tr: Trace, delay_s: float) -> Trace:
    from rtloop.hysteresis.model import delayed

    f = None if tr.f_n is None else delayed(tr.t_s, tr.f_n, delay_s)
    return Trace(tr.t_s, delayed(tr.t_s, tr.u_v, delay_s), tr.x_um, f, tr.source, tr.extra)


def search_delay(
    traces: list[Trace],
    window: Window | None,
    opts: FitOptions,
    kind: ModelKind,
    step: Callable[[str], None] | None = None,
) -> float:
    """The input delay d (s, up to ``max_delay_s``) that minimises the fit error of the weights'
    least-squares stage: a one-dimensional alignment of x against u (and F). Whole samples first, then a
    bounded scalar search within a sample of the best (the inputs interpolated linearly), because at
    100 Hz half a sample at 10 kHz is already 3 % of the amplitude."""
    from scipy.optimize import minimize_scalar

    dt = min(tr.dt_s for tr in traces)
    steps = max(0, round(opts.max_delay_s / dt))

    def mse(delay: float) -> float:
        o = FitOptions(**{**opts.__dict__, "input_delay_s": max(delay, 0.0), "deadzones": 0, "hidden": 0})
        designs, r1, _, r2, _, ud, fd = _prepare(traces, window, o, kind)
        prob = _Problem(designs, kind, r1, r2, ud, fd)
        th1, th2 = prob.linear(prob.min_slope(opts.min_slope_fraction), prob.x)
        if step is not None:
            step("input delay")
        return float(np.mean((prob.predict(th1, DeadZoneOutput.identity(), th2) - prob.x) ** 2))

    errs = [mse(j * dt) for j in range(steps + 1)]
    j = int(np.argmin(errs))
    lo, hi = max(0.0, (j - 1) * dt), min(opts.max_delay_s, (j + 1) * dt)
    if hi <= lo:
        return j * dt
    res = minimize_scalar(mse, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3 * dt, "maxiter": 20})
    return float(res.x) if float(res.fun) < errs[j] else j * dt


def _fit_kind(
    traces: list[Trace],
    window: Window | None,
    opts: FitOptions,
    kind: ModelKind,
    stages: dict[str, float],
    masks: Masks = None,
) -> HysteresisModel:
    t0 = time.perf_counter()
    designs, r1, u0, r2, f0, ud, fd = _prepare(traces, window, opts, kind, masks)
    prob = _Problem(designs, kind, r1, r2, ud, fd)
    stages["operators_s"] = time.perf_counter() - t0
    eps = prob.min_slope(opts.min_slope_fraction)
    # With a coupling network the fit alternates: the linear part and S on x − Λ, then Λ on the residual
    # (block coordinate descent on the joint objective), because H2's load operators and Λ can each
    # explain part of the same cross-coupled motion.
    rounds = 3 if (kind == "crpi" and opts.hidden > 0) else 1
    target = prob.x
    net: CouplingNetwork | None = None
    S = DeadZoneOutput.identity()
    for _round in range(rounds):
        t0 = time.perf_counter()
        theta1, theta2 = prob.linear(eps, target)
        stages["least_squares_s"] = stages.get("least_squares_s", 0.0) + time.perf_counter() - t0
        S = DeadZoneOutput.identity()
        if opts.deadzones > 0:
            t0 = time.perf_counter()
            theta1, S, theta2 = prob.refine(theta1, theta2, opts.deadzones, eps, opts.max_refine_rows, target)
            stages["output_operator_s"] = stages.get("output_operator_s", 0.0) + time.perf_counter() - t0
        if rounds == 1:
            break
        t0 = time.perf_counter()
        resid = prob.x - prob.predict(theta1, S, theta2)
        rows = _decimate(resid.size, opts.max_network_rows)
        net = train_coupling(
            prob.u[rows],
            prob.f[rows],
            resid[rows],
            opts.hidden,
            opts.network_method,
            opts.seed,
            opts.network_iterations,
            init=net,
        )
        target = prob.x - net(prob.u, prob.f)
        stages["network_s"] = stages.get("network_s", 0.0) + time.perf_counter() - t0
    h1 = _h1_from_theta(theta1, kind, r1, u0, opts.rate_tau_s, ud)
    offset = float(theta2[0])
    h2: RateDependentPI | None = None
    if kind == "crpi":
        assert r2 is not None
        n2 = r2.size
        c = theta2[1 : 1 + n2]
        m = theta2[1 + n2 : 1 + 2 * n2] / prob.fd_scale
        q = theta2[1 + 2 * n2 : 1 + 3 * n2] / prob.fd_scale
        h2 = RateDependentPI(r2, c, m, f0, opts.rate_tau_s, fd, q)
    model = HysteresisModel(kind, h1, S, h2, net, offset, input_delay_s=opts.input_delay_s or 0.0)
    model.check_invertible()
    return model


def score(
    model: HysteresisModel,
    traces: list[Trace],
    window: Window | None,
    masks: Masks = None,
    initial_turns_v: Sequence[tuple[float, float] | None] | None = None,
) -> ErrorFigures:
    """The model simulated over each trace from its start (virgin, or from the memory
    ``initial_turns_v[i]``), scored on the window samples (pooled), within ``masks`` when given."""
    pred, meas = [], []
    for i, tr in enumerate(traces):
        mask = rows_mask(tr, i, window, masks)
        turns = initial_turns_v[i] if initial_turns_v is not None else None
        z = model.simulate(tr.t_s, tr.u_v, tr.f_n, turns)
        pred.append(z[mask])
        meas.append(tr.x_um[mask])
    return error_figures(np.concatenate(pred), np.concatenate(meas))


def _split_window(traces: list[Trace], window: Window | None) -> tuple[Window, Window]:
    t0 = window[0] if window else min(float(tr.t_s[0]) for tr in traces)
    t1 = window[1] if window else max(float(tr.t_s[-1]) for tr in traces) + 1e-12
    cut = t0 + 0.7 * (t1 - t0)
    return (t0, cut), (cut, t1)


def identify(
    traces: list[Trace],
    window: Window | None = None,
    options: FitOptions | None = None,
    masks: Masks = None,
    progress: Progress | None = None,
) -> FitResult:
    """Identify a CRPI-family model from ``traces`` on ``window`` (t0, t1) in s (None: everything; an open
    end ±inf: to the data's end), using only the samples of ``masks`` (one boolean array per trace) when
    given; ``progress`` is told each step.

    With ``options.kind`` None the model is chosen: ``crpi`` when a trace carries a load, else the
    better of ``pi`` and ``rdpi`` on the last 30 % of the window after fitting both on the first 70 %
    (``rdpi`` must be at least 2 % better to earn its extra parameters). With ``options.input_delay_s``
    None the input delay is searched first (:func:`search_delay`); the default 0 fits the data as it is.
    A window too short for the fit's unknowns, or without excitation, is bad input (:func:`check_excitation`).
    """
    opts = options or FitOptions()
    if not traces:
        raise BadInputError("identify", None, "no data given")
    if opts.kind is not None and opts.kind not in MODEL_KINDS:
        raise BadInputError(
            "identify", "--model", f"expected one of {', '.join(MODEL_KINDS)}, got {opts.kind!r}"
        )
    check_options(opts)
    if masks is not None and len(masks) != len(traces):
        raise ValueError("masks: one per trace")
    if opts.initial_state not in ("off", "auto"):
        raise BadInputError(
            "identify", "--initial-state", f"expected off or auto, got {opts.initial_state!r}"
        )
    if opts.initial_turns_v is not None and len(opts.initial_turns_v) != len(traces):
        raise ValueError("initial_turns_v: one per trace")
    window = resolve_window(traces, window)
    for i, tr in enumerate(traces):
        rows_mask(tr, i, window, masks)  # an empty window is bad input, named with its file
    has_load = any(tr.has_load for tr in traces)
    kind = opts.kind
    if kind == "crpi" and not has_load:
        raise BadInputError(
            traces[0].source, "f_n", "the crpi model needs a load column (f_n) with a non-zero load"
        )
    check_excitation(traces, window, opts, kind or ("crpi" if has_load else "rdpi"), masks)
    start = time.perf_counter()
    selection: dict[str, Any] | None = None
    choose = kind is None and not has_load
    n_delay = 0
    if opts.input_delay_s is None:
        dt = min(tr.dt_s for tr in traces)
        n_delay = max(0, round(opts.max_delay_s / dt)) + 1 + 20  # whole samples, then the bounded search
    memory = opts.initial_state == "auto"
    steps = Steps(progress, n_delay + (4 if choose else 0) + 2 + (1 if memory else 0))
    search_kind: ModelKind = kind or ("crpi" if has_load else "rdpi")
    if opts.input_delay_s is None:
        delay = search_delay(traces, window, opts, search_kind, steps)
        opts = FitOptions(**{**opts.__dict__, "input_delay_s": delay})
        steps.to("input delay", n_delay)  # the bounded search may stop early: the stage is done
    memory_s = 0.0
    if memory:
        t_mem = time.perf_counter()
        from rtloop.identify.memory import search_initial_state

        turns = search_initial_state(traces, window, opts, search_kind, masks)
        opts = FitOptions(**{**opts.__dict__, "initial_turns_v": turns})
        memory_s = time.perf_counter() - t_mem
        steps("initial state")
    if kind is None:
        if has_load:
            kind = "crpi"
            selection = {"chosen": "crpi", "reason": "the data carries a load column"}
        else:
            fit_w, val_w = _split_window(traces, window)
            scores: dict[str, float] = {}
            for cand in ("pi", "rdpi"):
                m = _fit_kind(traces, fit_w, opts, cand, {}, masks)
                steps(f"choosing: fit {cand}")
                scores[cand] = score(m, traces, val_w, masks, opts.initial_turns_v)["rmse_um"]
                steps(f"choosing: score {cand}")
            kind = "rdpi" if scores["rdpi"] < 0.98 * scores["pi"] else "pi"
            selection = {
                "chosen": kind,
                "reason": "held-out RMSE on the last 30 % of the window after fitting on the first 70 %",
                "heldout_rmse_um": scores,
            }
    stages: dict[str, float] = {"initial_state_s": memory_s} if memory else {}
    model = _fit_kind(traces, window, opts, kind, stages, masks)
    steps(f"fit {kind}")
    metrics = score(model, traces, window, masks, opts.initial_turns_v)
    steps("score")
    data = []
    for i, tr in enumerate(traces):
        mask = rows_mask(tr, i, window, masks)
        data.append(
            {
                "path": tr.source,
                "sha256": tr.digest(),
                "window_s": [float(tr.t_s[mask][0]), float(tr.t_s[mask][-1])],
                "n_samples": int(mask.sum()),
            }
        )
    return FitResult(model, metrics, data, opts, time.perf_counter() - start, selection, stages, window)
