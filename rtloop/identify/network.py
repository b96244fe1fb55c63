"""Training the coupling network Λ[u, F] (9) on the residual of H1 + H2.

Two trainers, both seeded and reproducible (same seed, same data → the same weights to the bit):

- ``"sdbp"``: steepest-descent back-propagation, as the paper does (full-batch gradient descent with a
  fixed learning rate on the mean squared error; the gradient by back-propagation through (9));
- ``"lbfgs"`` (default): the same objective and gradient minimised by scipy's L-BFGS-B, a quasi-Newton
  method that reaches a lower error in far fewer passes over the data.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from rtloop.hysteresis.coupling import CouplingNetwork
from rtloop.identify import TRAIN_METHODS

FloatArray = NDArray[np.float64]
TrainMethod = Literal["lbfgs", "sdbp"]
assert set(TRAIN_METHODS) == {"lbfgs", "sdbp"}  # the one list, in rtloop.identify, must name TrainMethod


def initial_network(
    u: FloatArray, f: FloatArray, target: FloatArray, hidden: int, seed: int
) -> CouplingNetwork:
    """A randomly initialised network (seeded) with input/output scales taken from the data."""
    rng = np.random.default_rng(seed)
    u_c, u_s = float(np.mean(u)), float(np.std(u)) or 1.0
    f_c, f_s = float(np.mean(f)), float(np.std(f)) or 1.0
    lam = 4.0 * float(np.max(np.abs(target))) or 1.0
    return CouplingNetwork(
        w1=rng.normal(0.0, 1.0, hidden),
        w2=rng.normal(0.0, 1.0, hidden),
        bh=rng.normal(0.0, 0.5, hidden),
        wo=rng.normal(0.0, 1.0 / np.sqrt(hidden), hidden),
        bo=0.0,
        u_center=u_c,
        u_scale=u_s,
        f_center=f_c,
        f_scale=f_s,
        out_scale_um=lam,
    )


def _objective(net: CouplingNetwork, u: FloatArray, f: FloatArray, target: FloatArray, l2: float):  # type: ignore[no-untyped-def]
    def fun(theta: FloatArray) -> tuple[float, FloatArray]:
        cand = net.with_theta(theta)
        lam, grad = cand.forward_and_gradient(u, f, want_gradient=True)
        assert grad is not None
        err = (lam - target) / net.out_scale_um  # normalised so the learning rate has a natural scale
        n = err.size
        loss = 0.5 * float(err @ err) / n + 0.5 * l2 * float(theta @ theta)
        g = (grad.T @ err) / (n * net.out_scale_um) + l2 * theta
        return loss, g

    return fun


def train_coupling(
    u: FloatArray,
    f: FloatArray,
    target: FloatArray,
    hidden: int = 8,
    method: TrainMethod = "lbfgs",
    seed: int = 0,
    max_iter: int = 400,
    learning_rate: float = 10.0,
    l2: float = 1e-7,
    init: CouplingNetwork | None = None,
) -> CouplingNetwork:
    """Λ fitted to ``target`` (µm) as a function of u (V) and F (N).

    ``max_iter``: L-BFGS iterations, or SDBP epochs × 10 (steepest descent needs many more passes).
    ``init``: a network to start from (warm start, keeping its scales) instead of a seeded random one.
    """
    u = np.asarray(u, dtype=float)
    f = np.asarray(f, dtype=float)
    target = np.asarray(target, dtype=float)
    net = init if init is not None else initial_network(u, f, target, hidden, seed)
    fun = _objective(net, u, f, target, l2)
    theta = net.theta()
    if method == "lbfgs":
        res = minimize(fun, theta, jac=True, method="L-BFGS-B", options={"maxiter": max_iter, "gtol": 1e-10})
        theta = np.asarray(res.x, dtype=float)
    elif method == "sdbp":
        for _ in range(10 * max_iter):
            _, g = fun(theta)
            theta = theta - learning_rate * g
    else:
        raise ValueError(f"unknown training method {method!r}; expected one of {', '.join(TRAIN_METHODS)}")
    return net.with_theta(theta)
